"""Two Robot Push Box: spec, finite random rollouts, goal coverage and success, reward order,
end-effector IK, the y-only variant, and one arm turning the box where two push it straight."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_kernels.envs.push_box import (
    BOX_HALF,
    EE_DELTA,
    OBS_SIZE,
    PRIVILEGED_SIZE,
    PushBoxEnv,
    box_yaw,
    goal_coverage,
    push_box_reward,
    push_points,
)
from jax_kernels.envs.two_panda import quat_from_yaw

N = 4


@pytest.fixture(scope="module")
def env():
    from jax_kernels.envs import make_env

    return make_env("two_robot_push_box")


@pytest.fixture(scope="module")
def fns(env):
    return jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


@pytest.fixture(scope="module")
def start(fns):
    return fns[0](jax.random.split(jax.random.PRNGKey(0), N))


@pytest.fixture(scope="module")
def y_env():
    return PushBoxEnv(y_only=True)


@pytest.fixture(scope="module")
def y_fns(y_env):
    return jax.jit(jax.vmap(y_env.reset)), jax.jit(jax.vmap(y_env.step))


def tips(env, state) -> np.ndarray:
    """(N, 2, 3) stick tip positions."""
    return np.stack([np.asarray(state.data.site_xpos[:, arm.tcp_site]) for arm in env.arms], axis=1)


def box_pose(env, state):
    q = np.asarray(state.data.qpos[:, env.box_qpos : env.box_qpos + 7])
    return q[:, :3], q[:, 3:]


def test_spec_observation_and_privileged(env, start):
    spec = env.spec
    assert spec.name == "two_robot_push_box" and spec.episode_length == 16
    assert spec.observation_size == OBS_SIZE == 55 and spec.action_size == 6
    assert spec.control_dt == pytest.approx(0.05) and spec.physics_dt == pytest.approx(0.01)
    assert spec.privileged_size == PRIVILEGED_SIZE and not spec.privileged_has_ids
    assert start.obs.shape == (N, OBS_SIZE)
    priv = jax.jit(jax.vmap(env.privileged))(start.data, start.task)
    assert priv.shape == (N, PRIVILEGED_SIZE)
    np.testing.assert_allclose(np.asarray(priv[:, 0]), env.base_mass, rtol=1e-6)  # beta 0: nominal mass
    assert start.depth.shape == (N, 0)
    with pytest.raises(ValueError, match="depth"):
        PushBoxEnv(depth_size=8)
    # Tips start at push height, 5 cm behind the box, each in line with one end of it.
    t = tips(env, start)
    np.testing.assert_allclose(t[:, :, 2], BOX_HALF[2], atol=2e-3)
    np.testing.assert_allclose(t[:, 0, 0], -0.2, atol=0.012)
    np.testing.assert_allclose(t[:, 1, 0], 0.2, atol=0.012)


def test_random_rollout_stays_finite_and_resets(env, fns, start):
    step = fns[1]
    state = start
    key = jax.random.PRNGKey(1)
    dones = 0
    for i in range(100):
        key, k = jax.random.split(key)
        state = step(state, jax.random.uniform(k, (N, 6), minval=-1.0, maxval=1.0))
        assert np.all(np.isfinite(np.asarray(state.obs))), i
        assert np.all(np.isfinite(np.asarray(state.reward))), i
        assert not np.any(np.asarray(state.terminated)), i
        r = np.asarray(state.reward)
        assert np.all((r >= 0.0) & (r <= 1.0)), r
        dones += int(np.sum(np.asarray(state.done)))
    assert dones == N * (100 // 16)


def test_lazily_resetting_batched_step_is_vmapped_step_bit_for_bit(env, fns, start):
    """`make_env`'s batched step resets only on steps where some env is done (a
    `lax.cond` over the batch); across episodes ending apart and a step where none
    ends, every field equals the plain `vmap(step)`'s exactly."""
    from jax_kernels.envs import batched_step

    lazy = batched_step(env)
    actions = jax.random.uniform(jax.random.PRNGKey(3), (4, N, env.spec.action_size), minval=-1.0, maxval=1.0)
    # The function `make_env`'s persistent program traces (and, through its export, runs).
    assert "cond" in str(jax.make_jaxpr(lazy.fn)(start, actions[0]))
    # Env 0 ends on the first step, env 1 on the third; no env ends on the second or fourth.
    count = start.step_count.at[0].set(env.episode_length - 1).at[1].set(env.episode_length - 3)
    want = got = start.replace(step_count=count)
    dones = []
    for a in actions:
        want, got = fns[1](want, a), lazy(got, a)
        dones.append(np.asarray(got.done).tolist())
        leaves = [jax.tree_util.tree_leaves_with_path(x) for x in (want, got)]
        assert len(leaves[0]) == len(leaves[1]) > 20
        for (path, w), (_, g) in zip(*leaves):
            np.testing.assert_array_equal(np.asarray(g), np.asarray(w), err_msg=jax.tree_util.keystr(path))
    assert dones == [[True, False, False, False], [False] * N, [False, True, False, False], [False] * N]
    assert int(got.step_count[0]) == 3 and int(got.step_count[1]) == 1


def test_goal_coverage_of_poses():
    goal = jnp.array([0.01, 0.02, 0.0])
    z = BOX_HALF[2]

    def cov(dx, dy, yaw):
        return float(goal_coverage(goal + jnp.array([dx, dy, z]), quat_from_yaw(jnp.asarray(yaw)), goal))

    assert cov(0.0, 0.0, 0.0) == 1.0
    assert cov(0.0, 0.0, np.pi) == 1.0  # the box is symmetric
    # 3 cm off in y: the 10 cm deep box still covers 6 of the goal's 8 cm.
    assert cov(0.0, 0.03, 0.0) == pytest.approx(0.75, abs=1e-6)
    # Turned a quarter turn: its 10 cm width covers a quarter of the 40 cm long goal.
    assert cov(0.0, 0.0, np.pi / 2) == pytest.approx(0.25, abs=1 / 40)
    assert cov(0.0, 0.2, 0.0) == 0.0


def test_reward_increases_along_a_scripted_push():
    goal = jnp.array([0.0, 0.03, 0.0])
    z = BOX_HALF[2]
    start_box = jnp.array([0.0, -0.15, z])
    half_box = jnp.array([0.0, -0.06, z])
    goal_box = jnp.array([0.0, 0.03, z])
    quat = quat_from_yaw(jnp.asarray(0.03))

    def reward(box, tip_offset):
        push = push_points(box, quat)
        cov = goal_coverage(box, quat, goal)
        yaw_err = box_yaw(quat)
        back = jnp.array([0.0, -tip_offset, 0.0])
        r, stage, success = push_box_reward(box, goal, yaw_err, cov, push[0] + back, push[1] + back, push[0], push[1])
        return float(r), int(stage), bool(success)

    states = [reward(start_box, 0.05), reward(start_box, 0.0), reward(half_box, 0.0), reward(goal_box, 0.0)]
    rewards = [s[0] for s in states]
    assert all(a < b for a, b in zip(rewards, rewards[1:])), rewards
    assert [s[2] for s in states] == [False, False, False, True]
    assert rewards[-1] == 1.0 and max(rewards[:-1]) <= 6.0 / 8.0
    # Turning the box costs reward.
    turned = quat_from_yaw(jnp.asarray(0.4))
    push = push_points(half_box, turned)
    r_turned, _, _ = push_box_reward(
        half_box, goal, box_yaw(turned), goal_coverage(half_box, turned, goal), push[0], push[1], push[0], push[1]
    )
    assert float(r_turned) < rewards[2]


def test_box_on_goal_succeeds_and_start_does_not(env, fns, start):
    step = fns[1]
    nxt = step(start, jnp.zeros((N, 6)))
    assert not np.any(np.asarray(nxt.success))
    # Env 0: the box resting on the goal; env 1: on it but 3 cm short (75 % covered).
    c = env.box_qpos
    goal = start.task.goal
    qpos = start.data.qpos
    qpos = qpos.at[0, c : c + 3].set(goal[0] + jnp.array([0.0, 0.0, BOX_HALF[2]]))
    qpos = qpos.at[1, c : c + 3].set(goal[1] + jnp.array([0.0, -0.03, BOX_HALF[2]]))
    qpos = qpos.at[:2, c + 3 : c + 7].set(jnp.array([1.0, 0.0, 0.0, 0.0]))
    state = start.replace(data=start.data.replace(qpos=qpos))
    for _ in range(2):
        state = step(state, jnp.zeros((N, 6)))
    assert np.asarray(state.success).tolist() == [True, False, False, False]
    assert float(state.reward[0]) == 1.0 and float(state.reward[1]) < 0.75


def test_end_effector_delta_moves_the_tip_by_the_delta(env, fns, start):
    step = fns[1]
    action = np.zeros((N, 6), np.float32)
    action[0, 0] = 0.5  # left tip +5 cm in x
    action[1, 4:6] = (0.5, 0.3)  # right tip +5 cm in y, +3 cm in z
    action[2, 1] = -0.4  # left tip -4 cm in y
    before = tips(env, start)
    state = step(start, jnp.asarray(action))
    for _ in range(6):  # let the arms settle with zero deltas (the target stays put)
        state = step(state, jnp.zeros((N, 6)))
    moved = tips(env, state) - before
    np.testing.assert_allclose(moved, action.reshape(N, 2, 3) * EE_DELTA, atol=0.005)
    # The stick keeps pointing straight down.
    for arm in env.arms:
        axis = np.asarray(state.data.site_xmat[:, arm.tcp_site]).reshape(N, 3, 3)[:, :, 2]
        assert np.all(axis[:, 2] < -np.cos(np.deg2rad(2.0))), axis


def test_y_only_ignores_x_and_z(y_env, y_fns):
    reset, step = y_fns
    state = reset(jax.random.split(jax.random.PRNGKey(2), N))
    before = tips(y_env, state)
    action = np.zeros((N, 6), np.float32)
    action[0] = (1.0, 0.4, -1.0, -1.0, 0.0, 1.0)
    action[1] = (0.0, -0.3, 1.0, 0.7, 0.3, -0.5)
    state = step(state, jnp.asarray(action))
    for _ in range(6):
        state = step(state, jnp.zeros((N, 6)))
    moved = tips(y_env, state) - before
    expected = action.reshape(N, 2, 3) * EE_DELTA * np.array([0.0, 1.0, 0.0])
    np.testing.assert_allclose(moved, expected, atol=0.004)
    assert y_env.spec.action_size == 6 and "y only" in y_env.spec.description


def test_one_arm_alone_turns_the_box(y_env, y_fns):
    """Pushing near one end turns the box; both sticks together push it straight."""
    reset, step = y_fns
    state = reset(jnp.stack([jax.random.PRNGKey(3)] * N))  # four copies of one start
    pos0, quat0 = box_pose(y_env, state)
    action = np.zeros((N, 6), np.float32)
    action[0, [1, 4]] = 0.2  # both
    action[1, 1] = 0.2  # left only
    action[2, 4] = 0.2  # right only
    for _ in range(10):
        state = step(state, jnp.asarray(action))
    assert not np.any(np.asarray(state.done))
    pos, quat = box_pose(y_env, state)
    dyaw = np.abs(np.asarray(jax.vmap(box_yaw)(jnp.asarray(quat))) - np.asarray(jax.vmap(box_yaw)(jnp.asarray(quat0))))
    assert pos[0, 1] - pos0[0, 1] > 0.1  # both: pushed forward
    assert dyaw[0] < 0.05, dyaw
    assert dyaw[1] > 0.2 and dyaw[2] > 0.2, dyaw
    assert dyaw[3] < 1e-3 and abs(pos[3, 1] - pos0[3, 1]) < 1e-3  # untouched
    # The box stays flat on the table throughout.
    np.testing.assert_allclose(pos[:, 2], BOX_HALF[2], atol=5e-3)
