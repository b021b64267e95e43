"""Deterministic evaluation episodes, shared by PPO, SAC and the RMA deployment.

`evaluate_episodes(env, act, key, num_envs, rand_beta, carry)` resets `num_envs`
fresh envs at randomisation `rand_beta` and runs one episode each (a `lax.scan`
of `env.episode_length` steps, so it lives inside one jit). `act(env_state,
carry, t) -> (action, carry)` is the policy; `carry` is whatever it keeps
between steps (the deployment's z_hat, refreshed every k steps), or None.
Each env's statistics are latched at its first `done`, so the auto-reset that
follows never overwrites them.

`env_layout` lays the evaluation envs out as the trainer lays out its training envs
(`data_parallel_envs` for the data-parallel PPO and SAC trainers): split over the
devices, and, what matters on one device too, typed alike, so that the env's jitted
`reset` and `step` reuse the training iteration's trace instead of tracing MJX again
(about 10 s per program on a small CPU).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

from jax_kernels.envs import batched_reset, batched_step


def data_parallel_envs(tree):
    """Per-env arrays (leading env axis) in the data-parallel layout of the trainers'
    env states (`runtime.data_shardings`); unchanged when the env count does not split
    evenly over the devices."""
    from jax_kernels.runtime import env_batch_shardings

    leaves = jax.tree.leaves(tree)
    if not leaves or leaves[0].shape[0] % jax.device_count():
        return tree
    return jax.lax.with_sharding_constraint(tree, env_batch_shardings(tree))


def evaluate_episodes(
    env,
    act: Callable[[Any, Any, jax.Array], tuple[jax.Array, Any]],
    key: jax.Array,
    num_envs: int,
    rand_beta=0.0,
    init_carry: Callable[[Any], Any] | None = None,
    env_layout: Callable[[Any], Any] | None = None,
) -> dict[str, jax.Array]:
    """Per-env arrays success_once, success_at_end, episode_return, episode_length and
    stage_reached (the highest stage of the task's staged reward in the episode).

    `init_carry(env_state)` builds the policy's carry from the reset states (None: no carry).
    `env_layout(per_env_tree)` places the envs (None: as XLA likes).
    """
    layout = env_layout or (lambda tree: tree)
    v_step = batched_step(env)
    # One beta per env, as the auto-reset inside `step` passes it.
    keys, betas = jax.random.split(key, num_envs), jnp.full(num_envs, rand_beta, jnp.float32)
    env_state = layout(batched_reset(env)(*layout((keys, betas))))
    policy_carry = None if init_carry is None else init_carry(env_state)

    def one_step(carry, t):
        env_state, policy_carry, finished, once, at_end, ret, length, stage = carry
        action, policy_carry = act(env_state, policy_carry, t)
        nxt = v_step(env_state, action)
        stage = jnp.where(finished, stage, jnp.maximum(stage, nxt.stage))
        first_done = nxt.done & ~finished
        once = jnp.where(first_done, nxt.success_once, once)
        at_end = jnp.where(first_done, nxt.success, at_end)
        ret = jnp.where(first_done, nxt.episode_return, ret)
        length = jnp.where(first_done, nxt.step_count, length)
        return (nxt, policy_carry, finished | nxt.done, once, at_end, ret, length, stage), None

    zeros_b = jnp.zeros(num_envs, bool)
    carry = (
        env_state,
        policy_carry,
        zeros_b,
        zeros_b,
        zeros_b,
        jnp.zeros(num_envs),
        jnp.zeros(num_envs, jnp.int32),
        jnp.zeros(num_envs, jnp.int32),
    )
    steps = jnp.arange(env.episode_length, dtype=jnp.int32)
    (_, _, _, once, at_end, ret, length, stage), _ = jax.lax.scan(one_step, carry, steps)
    return dict(
        success_once=once, success_at_end=at_end, episode_return=ret, episode_length=length, stage_reached=stage
    )
