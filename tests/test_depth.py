"""Wrist depth: a box at a known distance below the camera shows that depth at the centre pixel."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mujoco import mjx

from jax_kernels.envs.depth import WristDepth


def test_box_below_wrist_camera_gives_its_depth(pick_cube_env, batched):
    reset, _ = batched
    state = jax.tree.map(lambda x: x[0], reset(jax.random.split(jax.random.PRNGKey(0), 4)))
    env = pick_cube_env
    cam = WristDepth(env.model, size=9, fov_deg=60.0, max_depth=1.0)
    data = state.data
    origin, rot = cam.camera_pose(data, 1)
    # The right hand points down at the start pose: the camera looks at the table.
    assert float(rot[2, 2]) < -0.95
    c = env.cube_qpos
    qpos = data.qpos.at[c : c + 3].set(jnp.array([origin[0], origin[1], 0.02])).at[c + 3 : c + 7].set(jnp.array([1.0, 0, 0, 0]))
    data = mjx.kinematics(env.model.mjx_model, data.replace(qpos=qpos))
    depth = jax.jit(cam.render)(env.model.mjx_model, data)
    assert depth.shape == (2, 9, 9)
    expected_cube = (float(origin[2]) - 0.04) / abs(float(rot[2, 2]))
    np.testing.assert_allclose(float(depth[1, 4, 4]), expected_cube, atol=5e-3)
    # A corner pixel misses the 4 cm cube and sees the table, farther away.
    assert float(depth[1, 0, 0]) > expected_cube + 0.02
    assert np.all((np.asarray(depth) >= 0) & (np.asarray(depth) <= 1))



def test_depth_images_ride_in_the_env_state_when_enabled():
    from jax_kernels.envs import make_env

    env = make_env("two_robot_pick_cube", episode_length=4, depth_size=8)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    state = reset(jax.random.split(jax.random.PRNGKey(1), 2))
    assert state.depth.shape == (2, 2, 8, 8)
    state = step(state, jnp.zeros((2, 16)))
    depth = np.asarray(state.depth)
    assert depth.shape == (2, 2, 8, 8)
    assert np.all((depth > 0) & (depth <= 1))
    # Both hands start looking down at the table from about the same height.
    assert abs(depth[:, 0].mean() - depth[:, 1].mean()) < 0.05
