"""Two Robot Lift YCB onto Drawer: instruction, reward stages in order, finite rollouts, cabinet collision."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_kernels.envs.lift_ycb import APPROACH_MAX
from jax_kernels.envs.lift_drawer import CLEARANCE, INSTRUCTION, MAX_REWARD, lift_drawer_reward
from mjx_scenes.drawer import BY_COLOUR, TOP_Z

N = 4


@pytest.fixture(scope="module")
def drawer_env():
    from jax_kernels.envs import make_env

    return make_env("two_robot_lift_ycb_drawer")


@pytest.fixture(scope="module")
def drawer_batched(drawer_env):
    """jit(vmap(reset)) and jit(vmap(step)) for N envs, compiled once for the module."""
    return jax.jit(jax.vmap(drawer_env.reset)), jax.jit(jax.vmap(drawer_env.step))


def test_instruction_is_exposed(drawer_env):
    from jax_kernels.envs import _REGISTRY

    assert INSTRUCTION == "lift the round object and place it on top of the white drawer"
    assert drawer_env.instruction == INSTRUCTION
    assert INSTRUCTION in drawer_env.spec.description
    assert INSTRUCTION in _REGISTRY["two_robot_lift_ycb_drawer"][0]
    assert drawer_env.spec.name == "two_robot_lift_ycb_drawer"


def _score(**overrides):
    half = 0.09
    target = jnp.array([*BY_COLOUR["white"].top[:2], TOP_Z + half])
    base = dict(
        obj_pos=jnp.array([0.0, 0.0, half]),
        obj_vel=jnp.zeros(3),
        target=target,
        left_tcp=jnp.array([0.0, -0.1, 0.2]),
        right_tcp=jnp.array([0.0, 0.1, 0.2]),
        left_contact=jnp.array(False),
        right_contact=jnp.array(False),
    )
    base.update(overrides)
    r, stage, success = lift_drawer_reward(**base)
    return float(r) * MAX_REWARD, int(stage), bool(success)


def test_reward_stages_increase_along_a_scripted_sequence():
    half = 0.09
    tx, ty, _ = BY_COLOUR["white"].top
    carry = TOP_Z + half + CLEARANCE
    held = dict(left_contact=jnp.array(True), right_contact=jnp.array(True))

    def under_at(x, y, z):  # both grippers touching, both TCPs 4 cm below the centre
        tcps = dict(left_tcp=jnp.array([x, y - 0.07, z - 0.04]), right_tcp=jnp.array([x, y + 0.07, z - 0.04]))
        return dict(held, obj_pos=jnp.array([x, y, z]), **tcps)

    scripted = [
        dict(),  # start: object on the table, untouched
        under_at(0.0, 0.0, half),  # both arms under the object
        under_at(0.0, 0.0, carry),  # lifted to the carry height
        under_at(tx, ty, carry),  # carried over the white drawer
        dict(under_at(tx, ty, TOP_Z + half), obj_vel=jnp.array([0.3, 0.0, 0.0])),  # on it, still moving
        under_at(tx, ty, TOP_Z + half),  # resting on the white drawer, held
    ]
    results = [_score(**s) for s in scripted]
    assert [r[1] for r in results] == [0, 1, 2, 3, 4, 5], results
    rewards = [r[0] for r in results]
    assert all(a < b for a, b in zip(rewards, rewards[1:])), rewards
    assert rewards[0] == 0.0 and rewards[-1] == MAX_REWARD
    assert [r[2] for r in results] == [False] * 5 + [True]
    # Placed and released also succeeds; resting on the red drawer, or above the white one, does not.
    assert _score(obj_pos=jnp.array([tx, ty, TOP_Z + half]))[2]
    red = BY_COLOUR["red"].top
    assert not _score(obj_pos=jnp.array([red[0], red[1], TOP_Z + half]))[2]
    assert not _score(obj_pos=jnp.array([tx, ty, TOP_Z + half + 0.03]))[2]


def test_reset_and_random_rollout(drawer_env, drawer_batched):
    reset, step = drawer_batched
    state = reset(jax.random.split(jax.random.PRNGKey(0), N))
    assert state.obs.shape == (N, drawer_env.spec.observation_size) == (N, 68)
    half = np.asarray(state.task.obj.half_height)
    expected_goal = np.stack([np.full(N, BY_COLOUR["white"].top[0]), np.zeros(N), TOP_Z + half], axis=1)
    np.testing.assert_allclose(np.asarray(state.task.goal), expected_goal, atol=1e-6)
    np.testing.assert_allclose(np.asarray(state.obs[:, 56:59]), expected_goal, atol=1e-6)
    # The start state is not a success (one still step, arms holding their pose).
    first = step(state, jnp.zeros((N, 16)))
    # Its reward is the approach stage's only: positive, below under-contact's 2.
    assert not np.any(np.asarray(first.success))
    assert np.all(np.asarray(first.reward) > 0.0) and np.all(np.asarray(first.reward) < APPROACH_MAX / MAX_REWARD)
    key = jax.random.PRNGKey(1)
    state, finite, dones = first, True, 0
    for _ in range(100):  # crosses the 100-step episode end (auto-reset)
        key, k = jax.random.split(key)
        state = step(state, jax.random.uniform(k, (N, 16), minval=-1, maxval=1))
        finite &= bool(jnp.all(jnp.isfinite(state.obs)) & jnp.all(jnp.isfinite(state.reward)))
        dones += int(jnp.sum(state.done))
    assert finite
    assert dones == N and not np.any(np.asarray(state.terminated))


def test_object_dropped_on_a_drawer_rests_on_it(drawer_env, drawer_batched):
    reset, step = drawer_batched
    state = reset(jax.random.split(jax.random.PRNGKey(2), N))
    half = np.asarray(state.task.obj.half_height)
    # Envs 0 and 1: onto the white drawer (1 at a 1.5 cm offset); 2: red; 3: blue. 3 cm above.
    tops = [BY_COLOUR[c].top for c in ("white", "white", "red", "blue")]
    xy = np.array([t[:2] for t in tops]) + np.array([[0.0, 0.0], [0.01, -0.015], [0.0, 0.0], [0.0, 0.0]])
    c = drawer_env.cube_qpos
    qpos = np.array(state.data.qpos)
    qpos[:, c : c + 2] = xy
    qpos[:, c + 2] = TOP_Z + half + 0.03
    state = state.replace(data=state.data.replace(qpos=jnp.asarray(qpos), qvel=jnp.zeros_like(state.data.qvel)))
    for _ in range(20):  # 1 s
        state = step(state, jnp.zeros((N, 16)))
    pos = np.asarray(state.data.qpos[:, c : c + 3])
    np.testing.assert_allclose(pos[:, 2], TOP_Z + half, atol=3e-3)
    np.testing.assert_allclose(pos[:, :2], xy, atol=5e-3)
    assert np.asarray(state.success).tolist() == [True, True, False, False]
    # Env 0's placed state through the env's own reward (stage 5), Lift YCB's reward and the privileged vector.
    data0, task0 = jax.tree.map(lambda x: x[0], (state.data, state.task))
    assert int(drawer_env.reward(data0, task0)[1]) == 5
    lift_r, lift_stage, _ = drawer_env.lift_reward(data0, task0)
    assert np.isfinite(float(lift_r)) and int(lift_stage) == 0  # released: no gripper contact
    assert drawer_env.privileged(data0, task0).shape == (11,)
