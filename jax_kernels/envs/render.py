"""Third-person RGB images by ray casting, in JAX: the same code on CPU and GPU, no OpenGL.

Preference queries (report 5.3) need images of chosen states, on the GPU machine
(no display, no EGL guaranteed) and on CPU-only CI alike. A pinhole camera casts
one ray per pixel through `RayCaster` (every primitive, cylinders included),
colours the hit with its geom's (or material's) RGBA, shades it with one
directional light (Lambert from normals of the hit-point grid, plus ambient),
casts a shadow ray towards the light, adds a checker pattern on planes so the
table gives depth cues, and fills misses with a sky gradient. Rays are processed
a block of rows at a time, so memory stays bounded at 512 x 512.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from jax_kernels.envs.raycast import RayCaster

LIGHT_DIR = np.array([0.35, 0.25, 1.0]) / np.linalg.norm([0.35, 0.25, 1.0])
AMBIENT = 0.35
SHADOW = 0.3  # fraction of the direct light left in shadow
SKY_TOP = np.array([0.55, 0.65, 0.8])
SKY_BOTTOM = np.array([0.85, 0.88, 0.92])
CHECKER = 0.1  # m per plane tile
_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)


class SceneCamera:
    """A fixed pinhole camera; `render(m, d)` -> (H, W, 3) uint8, pure and jittable."""

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        width: int = 512,
        height: int = 512,
        pos=(0.9, 0.0, 0.55),
        lookat=(-0.05, 0.0, 0.08),
        fovy_deg: float = 55.0,
        shadows: bool = True,
        rows_per_block: int = 16,
    ):
        if width < 1 or height < 1:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        self.width, self.height, self.shadows = width, height, shadows
        self.rows_per_block = max(1, min(rows_per_block, height))
        self.caster = RayCaster(mj_model)
        self.pos = np.asarray(pos, np.float64)
        forward = np.asarray(lookat, np.float64) - self.pos
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        self.basis = np.stack([right, up, forward])  # rows: camera x, y, z in world
        self.tan_half = np.tan(np.deg2rad(fovy_deg) / 2)
        aspect = width / height
        xs = ((np.arange(width) + 0.5) / width * 2 - 1) * self.tan_half * aspect
        ys = (1 - (np.arange(height) + 0.5) / height * 2) * self.tan_half
        gx, gy = np.meshgrid(xs, ys, indexing="xy")
        dirs = gx[..., None] * right + gy[..., None] * up + forward
        self.dirs = jnp.asarray(dirs / np.linalg.norm(dirs, axis=-1, keepdims=True), jnp.float32)
        self.geom_type = np.asarray(mj_model.geom_type)
        rgba = np.array(mj_model.geom_rgba)
        has_mat = mj_model.geom_matid >= 0
        rgba[has_mat] = mj_model.mat_rgba[mj_model.geom_matid[has_mat]]
        self.geom_color = jnp.asarray(rgba[:, :3], jnp.float32)

    def project(self, point) -> tuple[int, int]:
        """(row, col) of the pixel that sees a world point (for tests and overlays)."""
        cam = self.basis @ (np.asarray(point, np.float64) - self.pos)
        aspect = self.width / self.height
        x = cam[0] / cam[2] / (self.tan_half * aspect)
        y = cam[1] / cam[2] / self.tan_half
        col = int(np.floor((x + 1) / 2 * self.width))
        row = int(np.floor((1 - y) / 2 * self.height))
        return row, col

    def cast(self, m: mjx.Model, d: mjx.Data):
        """(H, W) hit distances (-1: sky) and geom ids (-1: sky)."""
        origin = jnp.asarray(self.pos, jnp.float32)

        def row_block(dirs):  # (W, 3)
            return jax.vmap(lambda v: self.caster.cast(m, d, origin, v))(dirs)

        dist, geom = jax.lax.map(row_block, self.dirs, batch_size=self.rows_per_block)
        return dist, geom

    def render_with_ids(self, m: mjx.Model, d: mjx.Data):
        dist, geom = self.cast(m, d)
        hit = geom >= 0
        points = jnp.asarray(self.pos, jnp.float32) + dist[..., None] * self.dirs
        normal = _grid_normals(points, hit, self.dirs)
        light = jnp.asarray(LIGHT_DIR, jnp.float32)
        lambert = jnp.clip(normal @ light, 0.0, 1.0)
        if self.shadows:
            starts = (points + 2e-3 * normal).reshape(-1, 3)

            def occluded(p):  # lax.map vmaps this over blocks of points
                return self.caster.cast(m, d, p, light)[1] >= 0

            blocked = jax.lax.map(occluded, starts, batch_size=self.rows_per_block * self.width)
            lambert = lambert * jnp.where(blocked.reshape(hit.shape), SHADOW, 1.0)
        color = self.geom_color[jnp.maximum(geom, 0)]
        is_plane = jnp.asarray(self.geom_type == _PLANE)[jnp.maximum(geom, 0)]
        tiles = jnp.floor(points[..., 0] / CHECKER) + jnp.floor(points[..., 1] / CHECKER)
        checker = jnp.where(is_plane & (jnp.mod(tiles, 2) == 1), 0.85, 1.0)
        lit = color * checker[..., None] * (AMBIENT + (1 - AMBIENT) * lambert[..., None])
        t = jnp.linspace(0.0, 1.0, self.height)[:, None, None]
        sky = jnp.asarray(SKY_TOP) * (1 - t) + jnp.asarray(SKY_BOTTOM) * t
        image = jnp.where(hit[..., None], lit, sky)
        return jnp.clip(jnp.round(image * 255), 0, 255).astype(jnp.uint8), geom

    def render(self, m: mjx.Model, d: mjx.Data) -> jax.Array:
        return self.render_with_ids(m, d)[0]


def _grid_normals(points: jax.Array, hit: jax.Array, dirs: jax.Array) -> jax.Array:
    """Surface normals from neighbouring hit points; at edges, the closer neighbour is used."""

    def diff(axis):
        fwd = jnp.roll(points, -1, axis) - points
        bwd = points - jnp.roll(points, 1, axis)
        use_fwd = jnp.linalg.norm(fwd, axis=-1) < jnp.linalg.norm(bwd, axis=-1)
        return jnp.where(use_fwd[..., None], fwd, bwd)

    n = jnp.cross(diff(1), diff(0))
    n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    # Face the camera.
    n = jnp.where(jnp.sum(n * dirs, axis=-1, keepdims=True) > 0, -n, n)
    return jnp.where(hit[..., None], n, 0.0)


@struct.dataclass
class RenderSnapshot:
    """What re-rendering one env's state needs: joint positions, mocap poses (goal
    markers) and the per-env task parameters (object identity and size). A few hundred
    bytes per state, so a replay buffer can keep one per transition and images are
    rendered only for the states a preference query picks."""

    qpos: jax.Array
    mocap_pos: jax.Array
    mocap_quat: jax.Array
    task: object


class SnapshotRendering:
    """Mixin for envs with `mjx_model_for(task)`, `_data_template`, `scene_camera`, a task
    with a `goal` and `object_qpos_index` (where the manipulated object's position starts)."""

    def render_snapshot(self, state) -> RenderSnapshot:
        d = state.data
        return RenderSnapshot(qpos=d.qpos, mocap_pos=d.mocap_pos, mocap_quat=d.mocap_quat, task=state.task)

    def snapshot_facts(self, snap: RenderSnapshot) -> jax.Array:
        """[height of the object's centre above the table, its distance to the goal] in m:
        the simulator facts a VLM's privileged hint states (report 6.2)."""
        i = self.object_qpos_index
        pos = snap.qpos[i : i + 3]
        return jnp.stack([pos[2], jnp.linalg.norm(pos - snap.task.goal)])

    def render_from_snapshot(self, camera: SceneCamera, snap: RenderSnapshot) -> jax.Array:
        """(H, W, 3) uint8 image of a snapshot (vmap for a batch); forward kinematics only."""
        model = self.mjx_model_for(snap.task)
        data = self._data_template.replace(qpos=snap.qpos, mocap_pos=snap.mocap_pos, mocap_quat=snap.mocap_quat)
        return camera.render(model, mjx.kinematics(model, data))
