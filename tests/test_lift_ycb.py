"""Two Robot Lift YCB: Algorithm 3's stages in order, enlarged round objects, finite rollouts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_kernels.envs.lift_ycb import APPROACH_MAX, LIFT_DIAMETER, lift_ycb_reward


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


def test_approach_stage_leads_both_tcps_to_the_sides_and_stays_below_under_contact():
    radius = jnp.array(0.09)
    obj = jnp.array([0.0, 0.0, 0.09])
    side = lambda y, z: jnp.array([0.0, y, z])  # noqa: E731
    far = dict(left_tcp=side(-0.4, 0.4), right_tcp=side(0.4, 0.4))
    nearer = dict(left_tcp=side(-0.15, 0.1), right_tcp=side(0.15, 0.1))
    # The approach points: 30 deg below the equator on each arm's side.
    at = dict(left_tcp=obj + radius * jnp.array([0.0, -np.cos(np.pi / 6), -0.5]), right_tcp=obj + radius * jnp.array([0.0, np.cos(np.pi / 6), -0.5]))
    contact = dict(left_contact=jnp.array(True), right_contact=jnp.array(True))
    # Pads touching at the equator: not under the object yet, the approach stage's top.
    equator = dict(contact, left_tcp=side(-0.09, 0.09), right_tcp=side(0.09, 0.09))
    rewards = [_lift(obj_pos=obj, radius=radius, **s)[0] for s in (far, nearer, at, equator)]
    assert 0.0 < rewards[0] < rewards[1] < rewards[2] == pytest.approx(1.0, abs=1e-6)
    assert rewards[2] < rewards[3] < APPROACH_MAX
    # Touching at the approach points is Algorithm 3's under-contact (2 + lift), above every approach value.
    r_under, stage, _ = _lift(obj_pos=obj, radius=radius, **at, **contact)
    assert stage == 1 and r_under == pytest.approx(_lift(obj_pos=obj, **at, **contact)[0]) and r_under > APPROACH_MAX
    # Without a radius the function is Algorithm 3 exactly: nothing before under-contact.
    assert _lift(obj_pos=obj, **equator)[0] == 0.0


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
    # The approach stage pays from the first step (Algorithm 3 alone pays 0 there).
    first = step(state, jnp.zeros((4, 16)))
    assert np.all(np.asarray(first.reward) > 0.0) and np.all(np.asarray(first.reward) < APPROACH_MAX / 12.0)
    assert state.obs.shape == (4, 68)
    np.testing.assert_allclose(np.asarray(state.task.obj.half_height), LIFT_DIAMETER / 2, rtol=1e-5)
    key = jax.random.PRNGKey(1)
    for _ in range(40):
        key, k = jax.random.split(key)
        state = step(state, jax.random.uniform(k, (4, 16), minval=-1, maxval=1))
        assert np.all(np.isfinite(np.asarray(state.obs)))
        assert not np.any(np.asarray(state.success))
