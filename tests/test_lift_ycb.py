"""Two Robot Lift YCB: Algorithm 3's stages in order, enlarged round objects, finite rollouts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_kernels.envs.lift_ycb import LIFT_DIAMETER, lift_ycb_reward


@pytest.fixture(scope="module")
def lift_env():
    from jax_kernels.envs import make_env

    return make_env("two_robot_lift_ycb")


def _lift(**overrides):
    base = dict(
        obj_pos=jnp.array([0.0, 0.0, 0.09]),
        goal=jnp.array([0.0, 0.0, 0.2]),
        left_tcp=jnp.array([0.0, -0.1, 0.17]),
        right_tcp=jnp.array([0.0, 0.1, 0.17]),
        left_contact=jnp.array(False),
        right_contact=jnp.array(False),
        left_qvel=jnp.zeros(9),
        right_qvel=jnp.zeros(9),
    )
    base.update(overrides)
    r, stage, success = lift_ycb_reward(**base)
    return float(r) * 12.0, int(stage), bool(success)


def test_algorithm_3_stages_in_order():
    held = dict(left_contact=jnp.array(True), right_contact=jnp.array(True))
    under = dict(held, left_tcp=jnp.array([0.0, -0.1, 0.05]), right_tcp=jnp.array([0.0, 0.1, 0.05]))
    moving = jnp.full(9, 0.5)
    scripted = [
        dict(),  # nothing touched
        dict(left_contact=jnp.array(True)),  # one arm only: still nothing
        under,  # both under and in contact, object on the table
        dict(under, obj_pos=jnp.array([0.0, 0.0, 0.15]), left_tcp=jnp.array([0.0, -0.1, 0.1]), right_tcp=jnp.array([0.0, 0.1, 0.1])),
        dict(under, obj_pos=jnp.array([0.0, 0.0, 0.21]), left_tcp=jnp.array([0.0, -0.1, 0.16]), right_tcp=jnp.array([0.0, 0.1, 0.16]), left_qvel=moving),
        dict(under, obj_pos=jnp.array([0.0, 0.0, 0.21]), left_tcp=jnp.array([0.0, -0.1, 0.16]), right_tcp=jnp.array([0.0, 0.1, 0.16])),
    ]
    results = [_lift(**s) for s in scripted]
    assert [r[1] for r in results] == [0, 0, 1, 1, 2, 3], results
    rewards = [r[0] for r in results]
    assert rewards[0] == rewards[1] == 0.0
    assert all(a < b for a, b in zip(rewards[1:], rewards[2:])), rewards
    # Exact values of Algorithm 3: contact 2 + lift 3 (1 - tanh(5 d)) + static + success 5 + static.
    d = 0.01
    expected_success = 2 + 3 * (1 - np.tanh(5 * d)) + 1 + 5 + 1
    assert rewards[-1] == pytest.approx(expected_success, rel=1e-5)
    assert [r[2] for r in results] == [False] * 5 + [True]


def test_lift_objects_are_enlarged_round_objects_and_rollout_is_finite(lift_env):
    reset = jax.jit(jax.vmap(lift_env.reset))
    step = jax.jit(jax.vmap(lift_env.step))
    state = reset(jax.random.split(jax.random.PRNGKey(0), 4))
    assert state.obs.shape == (4, 68)
    np.testing.assert_allclose(np.asarray(state.task.obj.half_height), LIFT_DIAMETER / 2, rtol=1e-5)
    key = jax.random.PRNGKey(1)
    for _ in range(40):
        key, k = jax.random.split(key)
        state = step(state, jax.random.uniform(k, (4, 16), minval=-1, maxval=1))
        assert np.all(np.isfinite(np.asarray(state.obs)))
        assert not np.any(np.asarray(state.success))
