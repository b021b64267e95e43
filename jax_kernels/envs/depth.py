"""Wrist depth cameras by ray casting (`mjx.ray`) inside the jitted step.

Each Panda carries a camera on its hand, 6 cm off the hand's axis and 3 cm down
it, looking along the hand's z axis (towards the fingertips) with a square field
of view. A D x D image is D^2 rays; depth is the distance along the optical axis
(z-depth), clipped to `max_depth` and divided by it, so 1 means "nothing within
range". The casting arm's hand is excluded (the rays start inside its palm
capsule); the fingers stay visible, as on a real wrist camera. Rays go through
`RayCaster`, which adds the cylinders that `mjx.ray` skips.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from jax_kernels.envs.raycast import RayCaster

CAMERA_OFFSET = np.array([0.06, 0.0, 0.03])  # in the hand frame


class WristDepth:
    def __init__(self, model, size: int = 32, fov_deg: float = 90.0, max_depth: float = 1.0):
        self.size, self.max_depth = size, max_depth
        m = model.mj_model
        self.caster = RayCaster(m)
        self.hand_bodies = [int(m.site_bodyid[arm.tcp_site]) for arm in model.arms]
        half = np.tan(np.deg2rad(fov_deg) / 2)
        u = np.linspace(-half, half, size)
        # Camera-frame directions (x right, y down the image, z forward), unit z component.
        grid = np.stack(np.meshgrid(u, u, indexing="xy"), axis=-1).reshape(-1, 2)
        self.dirs = jnp.asarray(np.concatenate([grid, np.ones((len(grid), 1))], axis=1), jnp.float32)

    def camera_pose(self, data: mjx.Data, arm_index: int):
        body = self.hand_bodies[arm_index]
        rot = data.xmat[body].reshape(3, 3)
        return data.xpos[body] + rot @ jnp.asarray(CAMERA_OFFSET, jnp.float32), rot

    def render(self, mjx_model: mjx.Model, data: mjx.Data) -> jax.Array:
        """(2, D, D) normalised depth images, left arm first."""
        images = []
        for k, body in enumerate(self.hand_bodies):
            origin, rot = self.camera_pose(data, k)
            world = self.dirs @ rot.T
            unit = world / jnp.linalg.norm(world, axis=1, keepdims=True)
            dist, _ = jax.vmap(lambda v: self.caster.cast(mjx_model, data, origin, v, bodyexclude=body))(unit)
            # Distance along the ray -> depth along the optical axis.
            z = dist * (unit @ rot[:, 2])
            z = jnp.where(dist < 0, self.max_depth, jnp.minimum(z, self.max_depth))
            images.append((z / self.max_depth).reshape(self.size, self.size))
        return jnp.stack(images)
