"""Per-iteration statistics of training rollouts, shared by PPO, SAC and RMA fine-tuning."""

from __future__ import annotations

import jax.numpy as jnp


def episode_metrics(traj) -> dict:
    """Statistics of the episodes that ended in a rollout and of its reward stages.

    `traj` holds per-step arrays `done`, `episode_return`, `success_once`, `success`,
    `terminated` and `stage` (PPO's `Transition`, SAC's `StepRecord`); the episode
    statistics are read at the steps where an episode ended, and are 0 when none did."""
    done = traj.done
    n_done = done.sum()
    safe = jnp.maximum(n_done, 1.0)
    return dict(
        episodes_done=n_done,
        episode_return=(traj.episode_return * done).sum() / safe,
        success_once=(traj.success_once * done).sum() / safe,
        success_at_end=(traj.success * done).sum() / safe,
        nonfinite_resets=traj.terminated.sum(),
        stage_mean=traj.stage.mean(),
        stage_max=traj.stage.max().astype(jnp.float32),
    )
