"""SAC: the replay ring buffer, the SAC math against numpy, learning on a toy env, an MJX smoke run."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from jax_kernels.agents import replay
from jax_kernels.agents.replay import Transition
from jax_kernels.agents.sac import (
    SacConfig,
    alpha_loss_fn,
    critic_target,
    make_sac,
    tanh_gaussian_log_prob,
)
from jax_kernels.agents.sac_networks import TanhGaussianActor


# -- a toy env with the task interface ---------------------------------------------------------


@struct.dataclass
class PointState:
    pos: jax.Array
    goal: jax.Array
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    terminated: jax.Array
    final_obs: jax.Array
    step_count: jax.Array
    success: jax.Array
    success_once: jax.Array
    episode_return: jax.Array
    # Reward stage (the task interface's): 1 on the way, 2 at the goal.
    stage: jax.Array
    key: jax.Array
    rand_beta: jax.Array


class PointSpec(NamedTuple):
    observation_size: int = 4
    action_size: int = 2


class NoRandomization:
    def beta(self, global_step):
        return jnp.zeros((), jnp.float32)


class PointEnv:
    """A 2-D point moved by 0.2 x action towards a goal; reward -distance; 20-step episodes."""

    episode_length = 20
    spec = PointSpec()
    rand = NoRandomization()

    def reset(self, key, rand_beta=0.0):
        key, k_pos, k_goal = jax.random.split(key, 3)
        pos = jax.random.uniform(k_pos, (2,), minval=-1.0, maxval=1.0)
        goal = jax.random.uniform(k_goal, (2,), minval=-1.0, maxval=1.0)
        obs = jnp.concatenate([pos, goal])
        f = jnp.zeros(())
        b = jnp.zeros((), bool)
        return PointState(
            pos, goal, obs, f, b, b, obs, jnp.zeros((), jnp.int32), b, b, f, jnp.zeros((), jnp.int32), key,
            jnp.asarray(rand_beta, jnp.float32),
        )

    def step(self, state, action):
        pos = jnp.clip(state.pos + 0.2 * jnp.clip(action, -1.0, 1.0), -1.5, 1.5)
        dist = jnp.linalg.norm(pos - state.goal)
        reward = -dist
        success = dist < 0.1
        new_episode = state.done
        step_count = jnp.where(new_episode, 0, state.step_count) + 1
        success_once = jnp.where(new_episode, False, state.success_once) | success
        episode_return = jnp.where(new_episode, 0.0, state.episode_return) + reward
        done = step_count >= self.episode_length
        obs = jnp.concatenate([pos, state.goal])
        stepped = state.replace(
            pos=pos, obs=obs, reward=reward, done=done, terminated=jnp.zeros((), bool), final_obs=obs,
            step_count=step_count, success=success, success_once=success_once, episode_return=episode_return,
            stage=1 + success.astype(jnp.int32),
        )
        key, k_reset = jax.random.split(state.key)
        fresh = self.reset(k_reset, state.rand_beta)
        reset_state = fresh.replace(
            reward=reward, done=done, final_obs=obs, success=success, success_once=success_once,
            episode_return=episode_return, step_count=step_count,
        )
        out = jax.tree.map(lambda a, b: jnp.where(done, a, b), reset_state, stepped)
        return out.replace(key=jnp.where(done, fresh.key, key))


# -- replay buffer -------------------------------------------------------------------------------


def make_transitions(start, n, obs_size=3, act_size=2):
    ids = np.arange(start, start + n, dtype=np.float32)
    return Transition(
        obs=jnp.asarray(ids[:, None] + np.zeros((n, obs_size), np.float32)),
        action=jnp.asarray(0.5 * ids[:, None] + np.zeros((n, act_size), np.float32)),
        reward=jnp.asarray(-ids),
        next_obs=jnp.asarray(ids[:, None] + 0.25 + np.zeros((n, obs_size), np.float32)),
        done=jnp.zeros(n),
        terminated=jnp.zeros(n),
    )


def empty_buffer(capacity, obs_size=3, act_size=2):
    example = jax.tree.map(lambda x: x[0], make_transitions(0, 1, obs_size, act_size))
    return replay.init(capacity, example)


add_batch = jax.jit(replay.add_batch)


def stored_ids(buffer):
    return np.asarray(buffer.data.obs[:, 0])


def test_add_batch_wraps_and_overwrites_oldest():
    buf = empty_buffer(5)
    buf = add_batch(buf, make_transitions(1, 3))
    np.testing.assert_array_equal(stored_ids(buf), [1, 2, 3, 0, 0])
    assert int(buf.size) == 3 and int(buf.insert_pos) == 3
    buf = add_batch(buf, make_transitions(4, 4))  # ids 4..7 land in slots 3, 4, 0, 1
    np.testing.assert_array_equal(stored_ids(buf), [6, 7, 3, 4, 5])
    assert int(buf.size) == 5 and int(buf.insert_pos) == 2
    # Every field moved together.
    np.testing.assert_array_equal(np.asarray(buf.data.reward), -stored_ids(buf))
    np.testing.assert_array_equal(np.asarray(buf.data.next_obs[:, 0]), stored_ids(buf) + 0.25)


def test_add_batch_larger_than_capacity_matches_sequential_writes():
    big = empty_buffer(5)
    big = add_batch(big, make_transitions(1, 2))
    big = add_batch(big, make_transitions(3, 12))
    seq = empty_buffer(5)
    for i in range(1, 15):
        seq = add_batch(seq, make_transitions(i, 1))
    np.testing.assert_array_equal(stored_ids(big), stored_ids(seq))
    assert set(stored_ids(big)) == set(range(10, 15))
    assert int(big.size) == int(seq.size) == 5
    assert int(big.insert_pos) == int(seq.insert_pos) == 14 % 5


def test_sample_only_returns_filled_entries():
    buf = add_batch(empty_buffer(100), make_transitions(1, 7))
    batch = jax.jit(replay.sample, static_argnums=2)(buf, jax.random.PRNGKey(0), 2000)
    ids = np.asarray(batch.obs[:, 0])
    assert set(ids) == set(range(1, 8))  # all filled slots drawn, none of the empty ones
    np.testing.assert_array_equal(np.asarray(batch.reward), -ids)


def toy_reward(obs, action, next_obs):
    return jnp.sin(obs.sum(-1)) + action[:, 0] ** 2 - 0.1 * next_obs[:, 1]


def numpy_toy_reward(obs, action, next_obs):
    return np.sin(obs.sum(-1)) + action[:, 0] ** 2 - 0.1 * next_obs[:, 1]


@pytest.mark.parametrize("chunk", [3, 4, 10, 64])
def test_relabel_recomputes_every_stored_reward_including_wrapped(chunk):
    buf = empty_buffer(10)
    for start in (1, 5, 9):  # 12 entries into 10 slots: ids 11, 12 wrapped into slots 0, 1
        buf = add_batch(buf, make_transitions(start, 4))
    assert int(buf.size) == 10 and int(buf.insert_pos) == 2
    out = jax.jit(replay.relabel, static_argnums=(1, 2))(buf, toy_reward, chunk)
    d = jax.tree.map(np.asarray, buf.data)
    ref = numpy_toy_reward(d.obs, d.action, d.next_obs)
    np.testing.assert_allclose(np.asarray(out.data.reward), ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(out.data.obs), d.obs)
    assert int(out.size) == 10 and int(out.insert_pos) == 2


def test_relabel_partial_buffer_leaves_empty_slots_alone():
    buf = add_batch(empty_buffer(10), make_transitions(1, 7))
    buf = buf.replace(data=buf.data.replace(reward=buf.data.reward.at[7:].set(123.0)))
    out = jax.jit(replay.relabel, static_argnums=(1, 2))(buf, toy_reward, 3)
    d = jax.tree.map(np.asarray, buf.data)
    ref = numpy_toy_reward(d.obs, d.action, d.next_obs)
    r = np.asarray(out.data.reward)
    np.testing.assert_allclose(r[:7], ref[:7], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(r[7:], 123.0)


# -- SAC math ------------------------------------------------------------------------------------


def test_critic_target_matches_numpy():
    rng = np.random.default_rng(0)
    B = 32
    reward = rng.normal(size=B).astype(np.float32)
    terminated = (rng.random(B) < 0.3).astype(np.float32)
    next_q = rng.normal(size=(2, B)).astype(np.float32)
    next_log_prob = rng.normal(size=B).astype(np.float32)
    alpha, gamma = 0.37, 0.8
    got = critic_target(*(jnp.asarray(x) for x in (reward, terminated, next_q, next_log_prob)), alpha, gamma)
    ref = reward + gamma * (1 - terminated) * (np.minimum(next_q[0], next_q[1]) - alpha * next_log_prob)
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-5, atol=1e-6)
    # A terminal entry with a non-finite bootstrap value still gives a finite target.
    bad = critic_target(jnp.ones(1), jnp.ones(1), jnp.full((2, 1), jnp.nan), jnp.zeros(1), alpha, gamma)
    assert float(bad[0]) == 1.0


def test_tanh_gaussian_log_prob_matches_numpy():
    rng = np.random.default_rng(1)
    B, A = 64, 3
    mean = rng.normal(size=(B, A)).astype(np.float32)
    log_std = rng.uniform(-2, 0.5, size=(B, A)).astype(np.float32)
    u = (mean + np.exp(log_std) * rng.normal(size=(B, A))).astype(np.float32)
    got = tanh_gaussian_log_prob(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(u))
    std = np.exp(log_std.astype(np.float64))
    gauss = -0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    ref = np.sum(gauss - np.log(1.0 - np.tanh(u.astype(np.float64)) ** 2), axis=-1)
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-4, atol=1e-4)
    # Stable far out in the tails, where 1 - tanh^2 underflows in float32.
    far = tanh_gaussian_log_prob(jnp.zeros((1, 1)), jnp.zeros((1, 1)), jnp.full((1, 1), 30.0))
    ref_far = -0.5 * 30.0**2 - 0.5 * np.log(2 * np.pi) - 2 * (np.log(2) - 30.0 - np.log1p(np.exp(-60.0)))
    np.testing.assert_allclose(float(far[0]), ref_far, rtol=1e-5)


def test_alpha_loss_gradient_drives_entropy_to_target():
    target_entropy = -2.0
    grad = jax.grad(alpha_loss_fn)
    # Entropy 0.5 (log pi = -0.5) above the target -2: gradient descent lowers alpha.
    assert float(grad(jnp.asarray(0.0), jnp.full(8, -0.5), target_entropy)) > 0
    # Entropy -4 (log pi = 4) below the target: gradient descent raises alpha.
    assert float(grad(jnp.asarray(0.0), jnp.full(8, 4.0), target_entropy)) < 0
    # At the target the gradient vanishes.
    assert float(grad(jnp.asarray(0.3), jnp.full(8, 2.0), target_entropy)) == 0.0


def test_actor_log_std_bounded():
    actor = TanhGaussianActor((8,), 3)
    obs = jnp.asarray(np.random.default_rng(2).normal(scale=1e4, size=(16, 5)), jnp.float32)
    mean, log_std = actor.apply(actor.init(jax.random.PRNGKey(0), obs), obs)
    assert mean.shape == log_std.shape == (16, 3)
    assert float(log_std.min()) >= -5.0 and float(log_std.max()) <= 2.0


def test_num_updates_from_utd_and_override():
    assert SacConfig(num_envs=16, steps_per_iteration=5).num_updates == 40
    assert SacConfig(num_envs=3, steps_per_iteration=1, utd_ratio=0.5).num_updates == 2
    assert SacConfig(num_envs=16, steps_per_iteration=5, updates_per_iteration=7).num_updates == 7
    with pytest.raises(ValueError):
        make_sac(PointEnv(), SacConfig(buffer_size=100, learning_starts=200))


# -- SAC on the toy env -------------------------------------------------------------------------

TOY_CFG = SacConfig(
    num_envs=16,
    steps_per_iteration=5,
    buffer_size=4000,
    batch_size=256,
    learning_starts=400,
    hidden_sizes=(64, 64),
    learning_rate=1e-3,
)


def test_sac_learns_point_env():
    env = PointEnv()
    _, _, init, train_iteration, evaluate = make_sac(env, TOY_CFG)
    step = jax.jit(train_iteration, donate_argnums=0)
    ev = jax.jit(evaluate, static_argnums=2)
    state = jax.jit(init)(jax.random.PRNGKey(0))
    eval_key = jax.random.PRNGKey(42)
    before = float(ev(state.actor_params, eval_key, 128)["episode_return"].mean())
    history = []
    for _ in range(20):
        state, m = step(state)
        history.append(jax.device_get(m))
    res = jax.device_get(ev(state.actor_params, eval_key, 128))
    after = float(res["episode_return"].mean())
    # Warm-up: 400 transitions = 5 iterations of 80 without updates.
    assert [h["updates_applied"] for h in history[:6]] == [0, 0, 0, 0, 40, 40]
    assert [h["buffer_size"] for h in history[:3]] == [80, 160, 240]
    assert all(np.isfinite(v).all() for h in history for v in h.values())
    assert np.all(res["episode_length"] == 20)
    print(f"eval return {before:.2f} -> {after:.2f}, success_once {res['success_once'].mean():.2f}")
    assert after > before + 0.4 * abs(before), (before, after)


def test_stored_transitions_and_reward_fn():
    """next_obs is the pre-reset observation; a reward_fn (with parameters) replaces the env reward."""
    env = PointEnv()
    cfg = SacConfig(num_envs=4, steps_per_iteration=10, buffer_size=200, batch_size=8, learning_starts=0,
                    hidden_sizes=(8,), updates_per_iteration=2)
    _, _, init, train_iteration, _ = make_sac(env, cfg)
    step = jax.jit(train_iteration)
    state = init(jax.random.PRNGKey(3))
    for _ in range(3):  # 30 steps per env: crosses the 20-step time limit
        state, m = step(state)
    d = jax.tree.map(np.asarray, state.buffer.data)
    n = int(state.buffer.size)
    assert n == 120 and float(m["updates_applied"]) == 2
    assert d.done[:n].sum() == 4 and d.terminated[:n].sum() == 0
    # The env reward is -|pos - goal| of the observation reached: holds on done steps too.
    dist = np.linalg.norm(d.next_obs[:n, :2] - d.next_obs[:n, 2:], axis=-1)
    np.testing.assert_allclose(d.reward[:n], -dist, rtol=1e-5)

    def learned(obs, action, next_obs, params):
        return params["w"] * next_obs[:, 0] + action[:, 1]

    _, _, init2, train2, _ = make_sac(env, cfg, reward_fn=learned)
    state2 = init2(jax.random.PRNGKey(3), reward_params={"w": jnp.asarray(2.0)})
    state2, m2 = jax.jit(train2)(state2)
    d2 = jax.tree.map(np.asarray, state2.buffer.data)
    n2 = int(state2.buffer.size)
    np.testing.assert_allclose(d2.reward[:n2], 2.0 * d2.next_obs[:n2, 0] + d2.action[:n2, 1], rtol=1e-5)
    assert "env_reward_mean" in m2 and np.isfinite(m2["env_reward_mean"])

# The real MJX task through the CLI is tests/test_sac_e2e.py (buffer growth, updates, evaluation).
