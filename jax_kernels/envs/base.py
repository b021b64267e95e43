"""Env interface shared by the tasks: pure `reset(key)` and `step(state, action)`.

Each function works on one env; the trainers `vmap` them. `step` resets an env
in place when its episode ends (time limit or diverged physics), so a
rollout is one `lax.scan` with no host round trip. The observation of the
state before the reset is kept in `final_obs` for value bootstrapping.

`step` is `advance` (one control step, no reset) followed by `auto_reset`. The
batched step of `make_env` runs the two apart, so that a batch computes its
resets only on the steps where some episode ended (see `envs.batched_step`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx


@struct.dataclass
class EnvState:
    data: mjx.Data
    obs: jax.Array
    reward: jax.Array
    # Episode ended on this step (time limit or diverged physics).
    done: jax.Array
    # Episode ended in a terminal state (no bootstrapping); only diverged physics here
    # (non-finite, or speeds beyond MAX_QVEL).
    terminated: jax.Array
    # Observation reached by this step before any auto-reset.
    final_obs: jax.Array
    step_count: jax.Array
    success: jax.Array
    success_once: jax.Array
    episode_return: jax.Array
    # Stage of the task's staged dense reward reached by this step (1 = the first; 0 before
    # any step): where a policy is stuck, logged as `stage_mean` / `stage_max`.
    stage: jax.Array
    # Task-specific per-episode values (goal, initial joint positions, object draw, ...).
    task: Any
    key: jax.Array
    # Domain-randomisation ramp factor in [0, 1] (report Algorithm 1), set by the trainer.
    rand_beta: jax.Array
    # Per-episode observation noise: 18 arm joint positions, then 3 object position.
    obs_noise: jax.Array
    # External force on the object (world frame, N), decaying between pushes.
    disturbance: jax.Array
    # Wrist depth images (2, D, D) in [0, 1] when the task renders them, else shape (0,).
    depth: jax.Array
    # Proprioception history (H, proprio + action), oldest first: row t is the observation
    # x reached by a step and the action that led to it; zeros before the episode's first
    # steps. Shape (0,) when the task keeps none (history_length 0).
    history: jax.Array
    # Privileged vector (environment parameters e and privileged state s, report 4.1.2) of
    # the current state, and of the state reached before any auto-reset; (0,) without one.
    privileged: jax.Array
    final_privileged: jax.Array


@dataclass(frozen=True)
class TaskSpec:
    """What the registry reports about a task (and what the CLI's `tasks` lists)."""

    name: str
    description: str
    episode_length: int
    observation_size: int
    action_size: int
    control_dt: float
    physics_dt: float
    # Size of `EnvState.privileged` (e and s of report 4.1.2; 0: the task has none), and
    # whether its first two entries are object and category ids (embedded by the encoder).
    privileged_size: int = 0
    privileged_has_ids: bool = False
    # Action indices that drive a gripper (a learner may explore them on their own scale).
    gripper_actions: tuple[int, ...] = ()


class ProprioHistory:
    """The (x, a) proprioception history kept in `EnvState.history` (RMA's adapter input)."""

    # Leading observation entries that form the proprioceptive x (None: all of them).
    proprio_size: int | None = None
    history_length: int = 0

    def _setup_history(self, history_length: int) -> None:
        if history_length < 0:
            raise ValueError(f"history_length must be >= 0, got {history_length}")
        self.history_length = history_length

    def _empty_history(self, obs: jax.Array) -> jax.Array:
        if not self.history_length:
            return jnp.zeros((0,))
        width = (self.proprio_size or obs.shape[-1]) + self.spec.action_size
        return jnp.zeros((self.history_length, width), jnp.float32)

    def _push_history(self, history: jax.Array, obs: jax.Array, action: jax.Array) -> jax.Array:
        if not self.history_length:
            return history
        row = jnp.concatenate([obs[: self.proprio_size or obs.shape[-1]], action]).astype(jnp.float32)
        return jnp.concatenate([history[1:], row[None]], axis=0)


def select_tree(pred: jax.Array, on_true, on_false):
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


# Joint / body speeds (rad/s, m/s) beyond which a step counts as diverged. Nothing in these
# scenes moves at more than a few tens; an exploding but still finite state (qvel 1e20)
# otherwise passes the finite check and its observation overflows the networks.
MAX_QVEL = 1e3


def physics_ok(data: mjx.Data) -> jax.Array:
    """Finite positions and finite velocities no larger than MAX_QVEL."""
    return jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.abs(data.qvel) <= MAX_QVEL)


def privileged_of(env, data: mjx.Data, task) -> jax.Array:
    return env.privileged(data, task) if env.spec.privileged_size else jnp.zeros((0,))


def initial_state(env, data: mjx.Data, task, key, rand_beta, obs_noise) -> EnvState:
    """A fresh episode's state; `env` supplies observe, _noisy, render_depth, _empty_history."""
    obs = env.observe(env._noisy(data, obs_noise), task)
    privileged = privileged_of(env, data, task)
    zero = jnp.zeros(())
    false = jnp.zeros((), dtype=bool)
    return EnvState(
        data=data,
        obs=obs,
        reward=zero,
        done=false,
        terminated=false,
        final_obs=obs,
        step_count=jnp.zeros((), dtype=jnp.int32),
        success=false,
        success_once=false,
        episode_return=zero,
        stage=jnp.zeros((), dtype=jnp.int32),
        task=task,
        key=key,
        rand_beta=rand_beta,
        obs_noise=obs_noise,
        disturbance=jnp.zeros(3),
        depth=env.render_depth(task, data),
        history=env._empty_history(obs),
        privileged=privileged,
        final_privileged=privileged,
    )


def finish_step(env, state: EnvState, data: mjx.Data, action: jax.Array, force: jax.Array) -> EnvState:
    """Everything after physics but the reset: observation, reward, counters, `done`.

    A diverged env keeps its last sound state for this step's outputs (and is done).
    Counters restart on the step after a done (whose state still shows the old
    episode), so the finished episode's statistics stay readable on the done step.
    """
    ok = physics_ok(data)
    data = select_tree(ok, data, state.data)
    obs = env.observe(env._noisy(data, state.obs_noise), state.task)
    reward, stage, success = env.reward(data, state.task)
    stage = jnp.asarray(stage, jnp.int32)
    reward = jnp.where(ok, reward, 0.0)
    privileged = privileged_of(env, data, state.task)
    new_episode = state.done
    step_count = jnp.where(new_episode, 0, state.step_count) + 1
    success_once = jnp.where(new_episode, False, state.success_once) | success
    episode_return = jnp.where(new_episode, 0.0, state.episode_return) + reward
    done = (step_count >= env.episode_length) | ~ok
    return state.replace(
        data=data,
        obs=obs,
        reward=reward,
        done=done,
        terminated=~ok,
        final_obs=obs,
        step_count=step_count,
        success=success,
        success_once=success_once,
        episode_return=episode_return,
        stage=stage,
        disturbance=force,
        depth=env.render_depth(state.task, data),
        history=env._push_history(state.history, obs, action),
        privileged=privileged,
        final_privileged=privileged,
    )


def auto_reset(env, stepped: EnvState) -> EnvState:
    """`stepped` (an `advance` result) with a fresh episode in place where it is done.

    The done step keeps this step's outcome (reward, done, final_obs, success and the
    episode's statistics) over the new episode's state. The fresh episode is drawn from
    the env's key, which `advance` leaves unchanged, so doing this now or later in the
    same step gives the same state.
    """
    fresh = env.reset(stepped.key, stepped.rand_beta)
    reset_state = fresh.replace(
        reward=stepped.reward,
        done=stepped.done,
        terminated=stepped.terminated,
        final_obs=stepped.final_obs,
        final_privileged=stepped.final_privileged,
        success=stepped.success,
        success_once=stepped.success_once,
        episode_return=stepped.episode_return,
        stage=stepped.stage,
        step_count=stepped.step_count,
    )
    out = select_tree(stepped.done, reset_state, stepped)
    return out.replace(key=jnp.where(stepped.done, fresh.key, stepped.key))


class AutoReset:
    """`step(state, action)`: the task's `advance`, then `auto_reset`."""

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        return auto_reset(self, self.advance(state, action))
