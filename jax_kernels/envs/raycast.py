"""Ray casting against every primitive geom of a scene, cylinders included.

`mjx.ray` intersects planes, spheres, capsules, ellipsoids, boxes and meshes but
not cylinders (cans, cups and bowls in the YCB catalog). `cast` adds an exact
finite-cylinder intersection (side and both caps) and returns the nearest hit of
both, so depth cameras and the RGB camera see every object.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
# Half-size (m) that infinite planes (size 0, the table) get for casting: far past any
# camera's range, so hits and misses are the plane's. With size 0, `mjx.ray`'s
# in-rectangle test is true at compile time, and for a batch of rays from a constant pose
# (a reset's start posture) XLA then constant-folds the test's reduction over the whole
# batch: over 16 s a fold at 8,192 envs x 1,024 rays in the GPU machine's compiles, and it
# tripled a CPU compile of the batched reset with depth at 2,048 envs (docs/benchmarks.md).
_INFINITE_PLANE_HALF_SIZE = 1.0e4


def ray_cylinder(size: jax.Array, pnt: jax.Array, vec: jax.Array) -> jax.Array:
    """Distance along vec (local frame) to a cylinder of radius size[0] and half-height size[1]; inf if missed."""
    r, h = size[0], size[1]
    inf = jnp.inf
    # Side: |p_xy + t v_xy| = r.
    a = vec[0] ** 2 + vec[1] ** 2
    b = 2.0 * (pnt[0] * vec[0] + pnt[1] * vec[1])
    c = pnt[0] ** 2 + pnt[1] ** 2 - r**2
    disc = b * b - 4.0 * a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    safe_a = jnp.where(a > 1e-12, a, 1.0)
    sides = jnp.stack([(-b - sq) / (2 * safe_a), (-b + sq) / (2 * safe_a)])
    z_side = pnt[2] + sides * vec[2]
    side_ok = (disc >= 0) & (a > 1e-12) & (sides >= 0) & (jnp.abs(z_side) <= h)
    side = jnp.min(jnp.where(side_ok, sides, inf))
    # Caps: z = +-h inside the disc.
    safe_vz = jnp.where(jnp.abs(vec[2]) > 1e-12, vec[2], 1.0)
    caps = jnp.stack([(h - pnt[2]) / safe_vz, (-h - pnt[2]) / safe_vz])
    xy = pnt[:2][None] + caps[:, None] * vec[:2][None]
    cap_ok = (jnp.abs(vec[2]) > 1e-12) & (caps >= 0) & (jnp.sum(xy**2, axis=1) <= r**2)
    cap = jnp.min(jnp.where(cap_ok, caps, inf))
    return jnp.minimum(side, cap)


class RayCaster:
    """Static geom filters of one model; `cast` is pure and vmappable over rays."""

    def __init__(self, mj_model: mujoco.MjModel):
        visible = mj_model.geom_rgba[:, 3] > 0
        self.cylinders = np.nonzero((mj_model.geom_type == _CYLINDER) & visible)[0]
        self.geom_body = np.asarray(mj_model.geom_bodyid)
        half = np.asarray(mj_model.geom_size)[:, :2]
        self.infinite_planes = np.nonzero((mj_model.geom_type == _PLANE) & np.any(half <= 0, axis=1))[0]
        # Only the infinite directions change (a plane may be infinite in one of x, y).
        self.plane_half_sizes = np.where(half <= 0, _INFINITE_PLANE_HALF_SIZE, half)[self.infinite_planes].astype(np.float32)

    def cast(self, m: mjx.Model, d: mjx.Data, pnt: jax.Array, vec: jax.Array, bodyexclude=-1):
        """(distance, geom id) of the nearest hit along unit vec, or (-1, -1)."""
        if self.infinite_planes.size:  # see _INFINITE_PLANE_HALF_SIZE
            m = m.replace(geom_size=m.geom_size.at[self.infinite_planes, :2].set(self.plane_half_sizes))
        dist, geom = mjx.ray(m, d, pnt, vec, bodyexclude=bodyexclude)
        ids = self.cylinders
        if isinstance(bodyexclude, int):
            bodyexclude = [bodyexclude]
        ids = np.array([g for g in ids if self.geom_body[g] not in bodyexclude], dtype=int)
        if ids.size == 0:
            return dist, geom
        rot = d.geom_xmat[ids]
        local_p = jnp.einsum("gji,gj->gi", rot, pnt[None] - d.geom_xpos[ids])
        local_v = jnp.einsum("gji,j->gi", rot, vec)
        cyl = jax.vmap(ray_cylinder)(m.geom_size[ids], local_p, local_v)
        k = jnp.argmin(cyl)
        hit = jnp.isfinite(cyl[k])
        closer = hit & ((dist < 0) | (cyl[k] < dist))
        return jnp.where(closer, cyl[k], dist), jnp.where(closer, jnp.asarray(ids)[k], geom)
