"""Two Robot Stack Cube: reward stages in order, a stacked goal state succeeds in MJX."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_kernels.envs.stack_cube import stack_cube_reward


@pytest.fixture(scope="module")
def stack_env():
    from jax_kernels.envs import make_env

    return make_env("two_robot_stack_cube")


def _stack(**overrides):
    base = dict(
        cube_a=jnp.array([0.0, -0.15, 0.02]),
        cube_b=jnp.array([0.0, 0.15, 0.02]),
        goal=jnp.array([0.0, 0.0, 0.0]),
        left_tcp=jnp.array([0.0, -0.13, 0.17]),
        right_tcp=jnp.array([0.0, 0.13, 0.17]),
        a_grasped=jnp.array(False),
        b_grasped=jnp.array(False),
        finger_open=jnp.array(0.2),
    )
    base.update(overrides)
    r, stage, success = stack_cube_reward(**base)
    return float(r) * 10.0, int(stage), bool(success)


def test_stack_reward_stages_in_order():
    held = jnp.array(True)
    scripted = [
        dict(),
        dict(a_grasped=held, cube_a=jnp.array([0.0, -0.1, 0.1])),
        dict(a_grasped=held, cube_a=jnp.array([0.0, -0.05, 0.1]), cube_b=jnp.array([0.01, 0.02, 0.02])),
        dict(cube_a=jnp.array([0.01, 0.02, 0.06]), cube_b=jnp.array([0.01, 0.02, 0.02]), a_grasped=held),
        dict(cube_a=jnp.array([0.01, 0.02, 0.06]), cube_b=jnp.array([0.01, 0.02, 0.02])),
    ]
    results = [_stack(**s) for s in scripted]
    assert [r[1] for r in results] == [1, 2, 3, 4, 5], results
    rewards = [r[0] for r in results]
    assert all(a < b for a, b in zip(rewards, rewards[1:])), rewards
    assert rewards[-1] == 10.0 and [r[2] for r in results] == [False] * 4 + [True]


def test_stacked_state_succeeds_and_start_state_does_not(stack_env):
    reset = jax.jit(jax.vmap(stack_env.reset))
    step = jax.jit(jax.vmap(stack_env.step))
    state = reset(jax.random.split(jax.random.PRNGKey(0), 2))
    assert state.obs.shape == (2, 76)
    nxt = step(state, jnp.zeros((2, 16)))
    assert not np.any(np.asarray(nxt.success))
    # Env 0: B on the goal, A resting on B. Env 1: A beside B.
    goal = state.task.goal
    a, b = stack_env.cube_qpos, stack_env.b_qpos
    b_pos = goal + jnp.array([0.0, 0.0, 0.02])
    qpos = state.data.qpos.at[:, b : b + 3].set(b_pos)
    qpos = qpos.at[:, b + 3 : b + 7].set(jnp.array([1.0, 0, 0, 0])).at[:, a + 3 : a + 7].set(jnp.array([1.0, 0, 0, 0]))
    qpos = qpos.at[0, a : a + 3].set(b_pos[0] + jnp.array([0.0, 0.0, 0.04]))
    qpos = qpos.at[1, a : a + 3].set(b_pos[1] + jnp.array([0.06, 0.0, 0.0]))
    state = state.replace(data=state.data.replace(qpos=qpos))
    for _ in range(3):
        state = step(state, jnp.zeros((2, 16)))
        assert np.all(np.isfinite(np.asarray(state.obs)))
    assert np.asarray(state.success).tolist() == [True, False]
    np.testing.assert_allclose(float(state.data.qpos[0, a + 2]), 0.06, atol=2e-3)


def test_each_cube_draws_its_own_mass_and_friction(stack_env):
    reset = jax.jit(jax.vmap(stack_env.reset, in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    # Before the ramp: real masses, friction factor 1, no observation noise.
    calm = reset(keys, 0.0)
    np.testing.assert_allclose(np.asarray(calm.task.density), 1.0)
    np.testing.assert_allclose(np.asarray(calm.task.friction), 1.0)
    assert not np.any(np.asarray(calm.obs_noise))
    full = reset(keys, 1.0)
    density, friction = np.asarray(full.task.density), np.asarray(full.task.friction)
    assert np.all((density >= 0.5) & (density <= 5.0)) and np.all((friction >= 0.5) & (friction <= 1.1))
    assert np.all(density[:, 0] != density[:, 1])
    # Both cubes' observed positions are noisy (24 = 18 joints + 2 x 3).
    assert full.obs_noise.shape == (3, 24) and np.all(np.asarray(full.obs_noise[:, 21:]) != 0)
    env0 = jax.tree.map(lambda x: x[0], full)
    m = stack_env.mjx_model_for(env0.task)
    base = stack_env.model.mj_model
    for k, body in enumerate(stack_env.cube_bodies):
        assert float(m.body_mass[body]) == pytest.approx(base.body_mass[body] * density[0, k], rel=1e-5)
    # Cube-table pairs carry their cube's factor; the A-B pair the geometric mean.
    pairs = [(base.pair_geom1[p], base.pair_geom2[p]) for p in range(base.npair)]
    table = base.geom("table").id
    seen = set()
    for p, (g1, g2) in enumerate(pairs):
        ratio = float(m.pair_friction[p, 0]) / base.pair_friction[p, 0]
        if {g1, g2} == {stack_env.cube_geom, table}:
            assert ratio == pytest.approx(friction[0, 0], rel=1e-5)
            seen.add("A-table")
        if {g1, g2} == {stack_env.b_geom, table}:
            seen.add("B-table")
            assert ratio == pytest.approx(friction[0, 1], rel=1e-5)
        if {g1, g2} == {stack_env.cube_geom, stack_env.b_geom}:
            assert ratio == pytest.approx(np.sqrt(friction[0, 0] * friction[0, 1]), rel=1e-5)
            seen.add("A-B")
    assert seen == {"A-table", "B-table", "A-B"}
    priv = stack_env.privileged(env0.data, env0.task)
    assert priv.shape == (14,)
