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
from jax_kernels.envs import batched_step
from jax_kernels.rma.policy import network_input


@struct.dataclass
class FinetuneState:
    actor_params: Any  # RmaActor params: the policy layers train, the encoder stays as loaded
    critic_params: Any  # RmaCritic params (privileged), trained
    opt_state: Any
    adapter_vars: Any  # frozen adapter (params and batch_stats)
    base_actor_params: Any  # the policy before fine-tuning: the privileged reference evaluation
    env_state: Any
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
):
    """Returns (init(key, actor_params, critic_params, adapter_vars), train_iteration(state)).

    `actor`/`critic`: the base PPO phase's `RmaActor`/`RmaCritic`; `adapter`: the
    adaptation phase's `Adapter`. `ramp_start_step`: the global env step of the first
    fine-tuning step on the randomisation ramp (where the earlier phases left it).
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
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, cfg.num_envs))
        opt_state = optimiser.init((actor_params, critic_params))
        return FinetuneState(
            actor_params, critic_params, opt_state, adapter_vars, actor_params, env_state, key, jnp.zeros((), jnp.int32)
        )

    def train_iteration(state: FinetuneState):
        beta = env.rand.beta(ramp_start_step + state.iteration * cfg.batch_size)
        start = state.env_state.replace(rand_beta=jnp.full_like(state.env_state.rand_beta, beta))

        def one_step(carry, _):
            env_state, key = carry
            key, k_act = jax.random.split(key)
            actor_input = jnp.concatenate([env_state.obs, predict(state.adapter_vars, env_state)], axis=-1)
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
            return (nxt, key), tr

        (env_state, key), traj = jax.lax.scan(one_step, (start, state.key), None, length=cfg.rollout_steps)
        key, k_update = jax.random.split(key)
        (actor_params, critic_params), opt_state, stats = update(
            state.actor_params, state.critic_params, state.opt_state, traj, k_update
        )
        _, log_std = policy(actor_params, traj.obs[0, :1])
        metrics = dict(stats, **rollout_metrics(traj, log_std, env.spec), rand_beta=beta)
        new_state = state.replace(
            actor_params=actor_params,
            critic_params=critic_params,
            opt_state=opt_state,
            env_state=env_state,
            key=key,
            iteration=state.iteration + 1,
        )
        return new_state, metrics

    return init, train_iteration

