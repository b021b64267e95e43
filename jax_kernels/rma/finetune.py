"""RMA's optional third phase (report 4.1.5, 6.2): fine-tune the base policy with PPO
while it acts on the frozen adapter's z_hat, one jitted iteration (rollout + update).

After adaptation the policy pi(x, z, g) meets z_hat = phi(omega(history), psi(depth))
instead of the encoder's z; fine-tuning lets pi learn to act well on the adapter's
estimate, errors included. What changes and what stays:
- pi's own layers (and its log-std) are trained by the PPO loss on [x, g, z_hat];
  z_hat enters under `stop_gradient`, so the adapter gets no gradient and stays frozen.
- The actor's encoder mu is not on the actor's path any more: its gradients are zero and
  Adam leaves it exactly as it was (the privileged reference evaluation still uses it).
- The critic keeps the privileged input [x, g, e, s] through its own encoder (an
  asymmetric critic: it exists only in training, so it may see what the robot cannot).
- `refresh_every` > 1 trains for the asynchronous deployment (report 4.1.5): each env's
  z_hat is recomputed only on its episode steps 0, k, 2k, ... and held in between, as
  the `async_` deployment evaluation acts. The held values live in the state
  (`held_z_hat`, per env like `env_state`), so a rollout boundary is no refresh.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jax_kernels.agents.ppo import (
    PpoConfig,
    Transition,
    gaussian_log_prob,
    make_optimiser,
    make_ppo_update,
    rollout_metrics,
)
from jax_kernels.envs import batched_reset_at, batched_step
from jax_kernels.rma.policy import network_input, z_hat_refresh_due


@struct.dataclass
class FinetuneState:
    actor_params: Any  # RmaActor params: the policy layers train, the encoder stays as loaded
    critic_params: Any  # RmaCritic params (privileged), trained
    opt_state: Any
    adapter_vars: Any  # frozen adapter (params and batch_stats)
    base_actor_params: Any  # the policy before fine-tuning: the privileged reference evaluation
    env_state: Any
    held_z_hat: jax.Array  # (num_envs, latent): each env's z_hat since its last refresh
    key: jax.Array
    iteration: jax.Array


def make_finetune(
    env,
    actor,
    critic,
    adapter,
    cfg: PpoConfig,
    use_depth: bool,
    ramp_start_step: int = 0,
    refresh_every: int = 1,
):
    """Returns (init(key, actor_params, critic_params, adapter_vars), train_iteration(state)).

    `actor`/`critic`: the base PPO phase's `RmaActor`/`RmaCritic`; `adapter`: the
    adaptation phase's `Adapter`. `ramp_start_step`: the global env step of the first
    fine-tuning step on the randomisation ramp (where the earlier phases left it).
    `refresh_every`: episode steps between z_hat refreshes (1: every step).
    """
    obs_size = env.spec.observation_size
    optimiser = make_optimiser(cfg)
    v_step = batched_step(env)

    def predict(adapter_vars, env_state):
        depth = env_state.depth if use_depth else None
        return jax.lax.stop_gradient(adapter.apply(adapter_vars, env_state.history, depth))

    def policy(actor_params, actor_input):
        # actor_input = [x, g, z_hat]: the policy layers only, the encoder is bypassed.
        obs, z_hat = actor_input[..., :obs_size], actor_input[..., obs_size:]
        return actor.apply(actor_params, obs, z_hat, method=actor.policy_with_latent)

    update = make_ppo_update(policy, critic.apply, optimiser, cfg)

    def init(key, actor_params, critic_params, adapter_vars):
        k_env, key = jax.random.split(key)
        # Drawn where the ramp starts, as every later reset is (not at the defaults).
        env_state = batched_reset_at(env, jax.random.split(k_env, cfg.num_envs), env.rand.beta(ramp_start_step))
        opt_state = optimiser.init((actor_params, critic_params))
        held = predict(adapter_vars, env_state)
        return FinetuneState(
            actor_params, critic_params, opt_state, adapter_vars, actor_params, env_state, held, key, jnp.zeros((), jnp.int32)
        )

    def current_z_hat(adapter_vars, env_state, held):
        """z_hat for this step and whether it was recomputed (each env on its own clock)."""
        if refresh_every == 1:
            return predict(adapter_vars, env_state), jnp.ones(env_state.step_count.shape, bool)
        # The episode step this state is at: a done state already holds the next
        # episode's first (`step_count` keeps the old count until the next step).
        episode_step = jnp.where(env_state.done, 0, env_state.step_count)
        refresh = z_hat_refresh_due(episode_step, refresh_every)
        return jnp.where(refresh[:, None], predict(adapter_vars, env_state), held), refresh

    def train_iteration(state: FinetuneState):
        beta = env.rand.beta(ramp_start_step + state.iteration * cfg.batch_size)
        start = state.env_state.replace(rand_beta=jnp.full_like(state.env_state.rand_beta, beta))

        def one_step(carry, _):
            env_state, held, key = carry
            key, k_act = jax.random.split(key)
            z_hat, refreshed = current_z_hat(state.adapter_vars, env_state, held)
            actor_input = jnp.concatenate([env_state.obs, z_hat], axis=-1)
            mean, log_std = policy(state.actor_params, actor_input)
            action = mean + jnp.exp(log_std) * jax.random.normal(k_act, mean.shape)
            critic_input = network_input(env_state, True)
            nxt = v_step(env_state, action)
            tr = Transition(
                obs=actor_input,
                action=action,
                log_prob=gaussian_log_prob(mean, log_std, action),
                value=critic.apply(state.critic_params, critic_input),
                reward=nxt.reward * cfg.reward_scale,
                done=nxt.done.astype(jnp.float32),
                terminated=nxt.terminated.astype(jnp.float32),
                final_obs=network_input(nxt, True, final=True),  # the critic bootstraps
                success_once=nxt.success_once,
                success=nxt.success,
                episode_return=nxt.episode_return,
                stage=nxt.stage,
                critic_obs=critic_input,
            )
            return (nxt, z_hat, key), (tr, refreshed.mean())

        (env_state, held, key), (traj, refreshed) = jax.lax.scan(
            one_step, (start, state.held_z_hat, state.key), None, length=cfg.rollout_steps
        )
        key, k_update = jax.random.split(key)
        (actor_params, critic_params), opt_state, stats = update(
            state.actor_params, state.critic_params, state.opt_state, traj, k_update
        )
        _, log_std = policy(actor_params, traj.obs[0, :1])
        metrics = dict(stats, **rollout_metrics(traj, log_std, env.spec), rand_beta=beta)
        metrics["z_hat_refresh_fraction"] = refreshed.mean()
        new_state = state.replace(
            actor_params=actor_params,
            critic_params=critic_params,
            opt_state=opt_state,
            env_state=env_state,
            held_z_hat=held,
            key=key,
            iteration=state.iteration + 1,
        )
        return new_state, metrics

    return init, train_iteration

