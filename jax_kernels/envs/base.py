"""Env interface shared by the tasks: pure `reset(key)` and `step(state, action)`.

Each function works on one env; the trainers `vmap` them. `step` resets an env
in place when its episode ends (time limit or non-finite physics), so a
rollout is one `lax.scan` with no host round trip. The observation of the
state before the reset is kept in `final_obs` for value bootstrapping.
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
    # Episode ended on this step (time limit or non-finite state).
    done: jax.Array
    # Episode ended in a terminal state (no bootstrapping); only non-finite physics here.
    terminated: jax.Array
    # Observation reached by this step before any auto-reset.
    final_obs: jax.Array
    step_count: jax.Array
    success: jax.Array
    success_once: jax.Array
    episode_return: jax.Array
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


def select_tree(pred: jax.Array, on_true, on_false):
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


def is_finite_data(data: mjx.Data) -> jax.Array:
    return jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
