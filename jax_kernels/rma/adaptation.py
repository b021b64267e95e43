"""RMA adaptation phase and deployment (report Algorithm 2, 4.1.3-4.1.5), one jitted iteration each.

The base policy pi and encoder mu are frozen. The adapter phi(omega(history),
psi(depth)) predicts z_hat from what a real robot has: the last H (x, a) pairs
and, optionally, both wrist depth images. Rollouts act with pi(x, z_hat, g), the
student's own prediction (on-policy, so the adapter learns on the states its own
errors lead to); the loss is MSE(z_hat, mu(e, s)) over the rollout.

Deployment evaluation runs pi with z_hat only: the privileged vector never
reaches the policy. The asynchronous variant (report 4.1.5) refreshes z_hat every
`refresh_every` steps while the policy acts every step. The privileged variant acts
with the encoder's z on the same envs: the base policy the deployment is compared to.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jax_kernels.agents.evaluation import evaluate_episodes
from jax_kernels.envs import batched_reset_at, batched_step
from jax_kernels.rma.networks import Adapter
from jax_kernels.rma.policy import z_hat_refresh_due


@dataclass(frozen=True)
class AdaptConfig:
    num_envs: int = 1024
    rollout_steps: int = 50
    learning_rate: float = 3e-4
    num_minibatches: int = 4
    update_epochs: int = 1
    use_depth: bool = False
    max_grad_norm: float = 1.0
    # Global env step of the first adaptation step on the randomisation ramp: the base
    # policy's last (`adaptation.ramp = "continue"`) or 0 (`"restart"`).
    ramp_start_step: int = 0

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.rollout_steps


@struct.dataclass
class AdaptState:
    adapter_vars: Any  # params and batch_stats
    opt_state: Any
    policy_params: Any  # frozen RmaActor params (encoder and policy)
    env_state: Any
    key: jax.Array
    iteration: jax.Array


def make_adaptation(env, actor, latent_size: int, cfg: AdaptConfig, env_layout: Callable | None = None):
    """Returns (adapter, init(key, policy_params), train_iteration(state), evaluate(...)).
    `env_layout`: how the caller lays out per-env arrays (`evaluation.evaluate_episodes`).

    `actor` is the frozen base policy's module, PPO's `RmaActor` or SAC's `RmaTanhActor`:
    anything with `encode(privileged)` and `deterministic_action(obs, z)` methods.
    """
    if not env.history_length:
        raise ValueError("adaptation needs a proprioception history: build the env with history_length > 0 (e.g. 50)")
    if cfg.use_depth and env.depth is None:
        raise ValueError("adaptation with depth needs the task's wrist depth cameras (task.depth_cameras = true)")
    if cfg.batch_size % cfg.num_minibatches:
        raise ValueError(f"num_envs * rollout_steps = {cfg.batch_size} is not divisible by num_minibatches")
    adapter = Adapter(latent_size=latent_size, use_depth=cfg.use_depth)
    optimiser = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.learning_rate))
    v_step = batched_step(env)

    def predict(adapter_vars, env_state):
        depth = env_state.depth if cfg.use_depth else None
        return adapter.apply(adapter_vars, env_state.history, depth)

    def act(policy_params, env_state, z_hat):
        return actor.apply(policy_params, env_state.obs, z_hat, method=actor.deterministic_action)

    def init(key, policy_params):
        k_adapter, k_env, key = jax.random.split(key, 3)
        # Drawn where the ramp starts, as every later reset is. At the defaults (beta 0),
        # the first rollout of a phase that continues a full ramp ran on unrandomised envs:
        # the forty-third session's Lift adapter succeeded in 0.90-0.96 of them, 0.58-0.79
        # of the randomised ones.
        env_state = batched_reset_at(env, jax.random.split(k_env, cfg.num_envs), env.rand.beta(cfg.ramp_start_step))
        depth = env_state.depth[:1] if cfg.use_depth else None
        adapter_vars = adapter.init(k_adapter, env_state.history[:1], depth)
        opt_state = optimiser.init(adapter_vars["params"])
        return AdaptState(adapter_vars, opt_state, policy_params, env_state, key, jnp.zeros((), jnp.int32))

    def train_iteration(state: AdaptState):
        beta = env.rand.beta(cfg.ramp_start_step + state.iteration * cfg.batch_size)
        start = state.env_state.replace(rand_beta=jnp.full_like(state.env_state.rand_beta, beta))

        def one_step(env_state, _):
            z_hat = predict(state.adapter_vars, env_state)
            nxt = v_step(env_state, act(state.policy_params, env_state, z_hat))
            sample = (env_state.history, env_state.depth, env_state.privileged)
            stats = (nxt.done, nxt.success_once, nxt.episode_return)
            return nxt, (sample, stats)

        env_state, (samples, stats) = jax.lax.scan(one_step, start, None, length=cfg.rollout_steps)
        history, depth, privileged = jax.tree.map(lambda x: x.reshape((cfg.batch_size,) + x.shape[2:]), samples)
        target = actor.apply(state.policy_params, privileged, method=actor.encode)
        target = jax.lax.stop_gradient(target)

        def loss_fn(params, batch_stats, hist, dep, tgt):
            variables = {"params": params, **({"batch_stats": batch_stats} if batch_stats is not None else {})}
            if cfg.use_depth:
                z_hat, updates = adapter.apply(variables, hist, dep, train=True, mutable=["batch_stats"])
                new_stats = updates["batch_stats"]
            else:
                z_hat, new_stats = adapter.apply(variables, hist), batch_stats
            return jnp.mean(jnp.sum((z_hat - tgt) ** 2, axis=-1)), new_stats

        def minibatch(carry, indices):
            params, batch_stats, opt_state = carry
            # Gathered here, one minibatch at a time: a permuted copy of the whole rollout's
            # histories and depth images would double the phase's largest buffers.
            batch = jax.tree.map(lambda x: x[indices], (history, depth, target))
            (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch_stats, *batch)
            updates, opt_state = optimiser.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), batch_stats, opt_state), loss

        def epoch(carry, k):
            perm = jax.random.permutation(k, cfg.batch_size)
            mb = cfg.batch_size // cfg.num_minibatches
            return jax.lax.scan(minibatch, carry, perm.reshape((cfg.num_minibatches, mb)))

        key, k_update = jax.random.split(state.key)
        carry = (state.adapter_vars["params"], state.adapter_vars.get("batch_stats"), state.opt_state)
        (params, batch_stats, opt_state), losses = jax.lax.scan(
            epoch, carry, jax.random.split(k_update, cfg.update_epochs)
        )
        adapter_vars = {"params": params, **({"batch_stats": batch_stats} if batch_stats is not None else {})}
        done, once, ret = stats
        n_done = done.sum()
        safe = jnp.maximum(n_done, 1)
        metrics = dict(
            adaptation_loss=losses.mean(),
            episodes_done=n_done.astype(jnp.float32),
            success_once=(once * done).sum() / safe,
            episode_return=(ret * done).sum() / safe,
            rand_beta=beta,
        )
        new_state = AdaptState(adapter_vars, opt_state, state.policy_params, env_state, key, state.iteration + 1)
        return new_state, metrics

    def evaluate(adapter_vars, policy_params, key, num_envs: int, rand_beta, refresh_every, privileged):
        """Deployment: one deterministic episode per env with z_hat only (refreshed every
        `refresh_every` steps). `privileged` (a traced bool, so that all variants share one
        program) acts instead with the frozen encoder's z = mu(e, s): the base policy on
        the same envs, what the deployment is measured against. `lax.cond` runs only the
        chosen branch: with `privileged` false the privileged vector is never read.
        """

        def act_with_adapter(env_state, z_hat, t):
            # `t` is the episode step: every env plays one episode from t = 0.
            z_hat = jnp.where(z_hat_refresh_due(t, refresh_every), predict(adapter_vars, env_state), z_hat)
            z = jax.lax.cond(
                privileged,
                lambda: actor.apply(policy_params, env_state.privileged, method=actor.encode),
                lambda: z_hat,
            )
            return act(policy_params, env_state, z), z_hat

        return evaluate_episodes(
            env,
            act_with_adapter,
            key,
            num_envs,
            rand_beta,
            init_carry=lambda s: predict(adapter_vars, s),
            env_layout=env_layout,
        )

    return adapter, init, train_iteration, evaluate
