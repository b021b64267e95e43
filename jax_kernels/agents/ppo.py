"""PPO (clipped objective, GAE, value clipping, KL early stop, optionally a KL-adaptive
learning rate) as one jitted iteration.

`make_ppo(env, cfg)` returns pure functions:
  init(key) -> PpoState
  train_iteration(state) -> (state, metrics)   # rollout + update, one XLA program
  evaluate(params, key) -> per-env arrays        # deterministic policy, fresh envs
Hyperparameter defaults follow FACTS section 5; the Rust config owns them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jax_kernels.agents.evaluation import evaluate_episodes
from jax_kernels.agents.metrics import episode_metrics
from jax_kernels.agents.networks import Critic, GaussianActor
from jax_kernels.envs import batched_reset, batched_step
from jax_kernels.rma.policy import network_input, RmaActor, RmaCritic

LOG_2PI = jnp.log(2.0 * jnp.pi)


@dataclass(frozen=True)
class PpoConfig:
    num_envs: int = 1024
    rollout_steps: int = 50
    gamma: float = 0.8
    gae_lambda: float = 0.9
    # ManiSkill's PPO default (its `finite_horizon_gae`): each step's lambda-return weights
    # only the n-step returns that fit before its episode or rollout ends, renormalised, so
    # steps near a rollout's end do not lean on the one bootstrapped return (compute_gae).
    finite_horizon_gae: bool = False
    clip_coef: float = 0.2
    clip_value_loss: bool = True
    learning_rate: float = 3e-4
    adam_eps: float = 1e-5
    update_epochs: int = 4
    num_minibatches: int = 32
    ent_coef: float = 0.0
    # Penalty on the policy mean beyond the [-1, 1] box the env clips actions to: there every
    # sample of a dimension clips to the same action, so nothing stops the mean drifting on
    # and the noise stops exploring the other side (docs/config.md).
    action_bound_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    target_kl: float = 0.1
    # "fixed": Adam at `learning_rate` throughout. "adaptive_kl" (legged_gym / rsl_rl): before
    # each minibatch step the rate is divided by 1.5 where the minibatch's approximate KL from
    # the rollout policy exceeds 2 x desired_kl and multiplied by 1.5 below desired_kl / 2,
    # within [ADAPTIVE_LR_FLOOR x learning_rate, learning_rate]. Why: as the policy's std
    # shrinks, a fixed rate moves the policy further per step (docs/results.md, thirty-fifth
    # session: KL 0.07 and a clip fraction of 0.5 on Lift YCB by 30M steps).
    lr_schedule: str = "fixed"
    desired_kl: float = 0.01
    normalize_advantages: bool = True
    hidden_sizes: tuple = (256, 256, 256)
    init_log_std: float = -0.5
    # Initial log-std of the task's gripper actions (None: init_log_std). A gripper's position
    # target is re-drawn every step, so closing on an object needs the mean itself to move:
    # a wider gripper noise makes the gain of closing stand out of the other actions' noise.
    gripper_init_log_std: float | None = None
    reward_scale: float = 1.0
    # Bimanual RMA base policy (report Eq. 7): actor and critic see z = mu(e, s) from the
    # env's privileged vector through their own encoder; trained jointly by the PPO loss.
    encoder: bool = False
    latent_size: int = 8

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.rollout_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches


@struct.dataclass
class PpoState:
    actor_params: Any
    critic_params: Any
    opt_state: Any
    env_state: Any
    key: jax.Array
    iteration: jax.Array


class Transition(NamedTuple):
    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array
    done: jax.Array
    terminated: jax.Array
    final_obs: jax.Array
    # Episode statistics, meaningful where done.
    success_once: jax.Array
    success: jax.Array
    episode_return: jax.Array
    stage: jax.Array
    # The critic's input where it differs from the actor's (`obs`); None: the same.
    critic_obs: Any = None


def gaussian_log_prob(mean, log_std, x):
    return jnp.sum(-0.5 * ((x - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * LOG_2PI, axis=-1)


def gaussian_entropy(log_std):
    return jnp.sum(log_std + 0.5 * (1.0 + LOG_2PI), axis=-1)


def compute_gae(rewards, values, next_values, dones, terminated, gamma, lam, finite_horizon=False):
    """GAE over a [T, N] rollout.

    `next_values[t]` is V of the observation reached at step t (before any auto-reset),
    so a time-limit truncation bootstraps and only `terminated` cuts the value.
    `dones` cuts the advantage recursion at episode boundaries.

    `finite_horizon`: with G(n) the n-step return from step t (bootstrapped as above) and N
    the steps left before t's episode or the rollout ends, the advantage is
    sum_n lam^(n-1) G(n) / sum_n lam^(n-1) - V(t) over n = 1..N. Standard GAE gives the
    last return the weight lam^(N-1) instead, which dominates near the rollout's end. Both
    agree far from it. Computed backwards as S(t) = c(t) r(t) + gamma V'(t) + gamma lam S(t+1)
    with c(t) = 1 + lam c(t+1), both sums cut at a done.
    """
    bootstrap = (1.0 - terminated) * next_values
    if finite_horizon:

        def backward_finite(carry, x):
            s_next, c_next = carry
            reward, boot, done = x
            keep = 1.0 - done
            c = 1.0 + lam * keep * c_next
            s = c * reward + gamma * boot + gamma * lam * keep * s_next
            return (s, c), s / c

        zeros = jnp.zeros_like(rewards[0])
        _, lam_returns = jax.lax.scan(backward_finite, (zeros, zeros), (rewards, bootstrap, dones), reverse=True)
        return lam_returns - values, lam_returns

    deltas = rewards + gamma * bootstrap - values

    def backward(adv_next, x):
        delta, done = x
        adv = delta + gamma * lam * (1.0 - done) * adv_next
        return adv, adv

    _, advantages = jax.lax.scan(backward, jnp.zeros_like(deltas[0]), (deltas, dones), reverse=True)
    return advantages, advantages + values


def action_bound_loss(mean):
    """Mean over the batch of sum_j max(|mean_j| - 1, 0)^2: zero inside the action box."""
    return jnp.sum(jnp.square(jnp.maximum(jnp.abs(mean) - 1.0, 0.0)), axis=-1).mean()


def ppo_loss(actor_params, critic_params, policy, value_fn, batch, cfg: PpoConfig):
    """Clipped PPO loss; returns (total, aux dict).

    `policy(params, actor_input) -> (mean, log_std)` and `value_fn(params, critic_input)`:
    the two networks' inputs may differ (the fine-tuning phase's actor sees the adapter's
    z_hat, its critic the privileged vector). `batch`: (actor_input, action, old_log_prob,
    old_value, advantages, returns, critic_input).
    """
    obs, action, old_log_prob, old_value, advantages, returns, critic_obs = batch
    mean, log_std = policy(actor_params, obs)
    log_prob = gaussian_log_prob(mean, log_std, action)
    log_ratio = log_prob - old_log_prob
    ratio = jnp.exp(log_ratio)
    if cfg.normalize_advantages:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    pg_loss = jnp.maximum(-advantages * ratio, -advantages * jnp.clip(ratio, 1 - cfg.clip_coef, 1 + cfg.clip_coef)).mean()
    value = value_fn(critic_params, critic_obs)
    if cfg.clip_value_loss:
        clipped = old_value + jnp.clip(value - old_value, -cfg.clip_coef, cfg.clip_coef)
        v_loss = 0.5 * jnp.maximum((value - returns) ** 2, (clipped - returns) ** 2).mean()
    else:
        v_loss = 0.5 * ((value - returns) ** 2).mean()
    entropy = gaussian_entropy(log_std).mean()
    total = pg_loss - cfg.ent_coef * entropy + cfg.vf_coef * v_loss
    if cfg.action_bound_coef > 0:
        total = total + cfg.action_bound_coef * action_bound_loss(mean)
    approx_kl = ((ratio - 1.0) - log_ratio).mean()
    clip_frac = (jnp.abs(ratio - 1.0) > cfg.clip_coef).mean()
    return total, dict(pg_loss=pg_loss, v_loss=v_loss, entropy=entropy, approx_kl=approx_kl, clip_frac=clip_frac)


LR_SCHEDULES = ("fixed", "adaptive_kl")
# The adaptive rate's lower bound, as a fraction of `learning_rate` (its upper bound).
ADAPTIVE_LR_FLOOR = 0.01
# Factor of one adaptive step (legged_gym / rsl_rl).
ADAPTIVE_LR_STEP = 1.5


def make_optimiser(cfg: PpoConfig):
    if cfg.lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"ppo.lr_schedule {cfg.lr_schedule!r} is not one of {', '.join(LR_SCHEDULES)}")
    if cfg.lr_schedule == "adaptive_kl":
        # The rate lives in the optimiser state, so the update changes it inside `jit` and a
        # checkpoint keeps it.
        adam = optax.inject_hyperparams(optax.adam)(learning_rate=cfg.learning_rate, eps=cfg.adam_eps)
    else:
        adam = optax.adam(cfg.learning_rate, eps=cfg.adam_eps)
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), adam)


def learning_rate_of(opt_state) -> jax.Array:
    """The adaptive schedule's current rate in `make_optimiser`'s state."""
    return opt_state[1].hyperparams["learning_rate"]


def with_learning_rate(opt_state, lr):
    """`opt_state` with the adaptive schedule's rate replaced by `lr`."""
    adam = opt_state[1]
    return (opt_state[0], adam._replace(hyperparams={**adam.hyperparams, "learning_rate": lr}))


def adapt_learning_rate(lr, approx_kl, cfg: PpoConfig):
    """One step of the adaptive schedule: the rate for the next minibatch given the KL of the
    current parameters from the rollout policy, clipped to the schedule's bounds."""
    lr = jnp.where(
        approx_kl > 2.0 * cfg.desired_kl,
        lr / ADAPTIVE_LR_STEP,
        jnp.where(approx_kl < 0.5 * cfg.desired_kl, lr * ADAPTIVE_LR_STEP, lr),
    )
    return jnp.clip(lr, ADAPTIVE_LR_FLOOR * cfg.learning_rate, cfg.learning_rate)


def make_ppo_update(policy, value_fn, optimiser, cfg: PpoConfig):
    """`update(actor_params, critic_params, opt_state, traj, key) -> ((actor_params,
    critic_params), opt_state, stats)`: GAE, then `update_epochs` passes of shuffled
    minibatches with the KL early stop (and, with `lr_schedule` "adaptive_kl", the rate adapted
    before each minibatch step). `traj.critic_obs` None: the critic sees `traj.obs`."""

    adaptive = cfg.lr_schedule == "adaptive_kl"

    def update(actor_params, critic_params, opt_state, traj: Transition, key):
        critic_obs = traj.obs if traj.critic_obs is None else traj.critic_obs
        next_values = value_fn(critic_params, traj.final_obs)
        advantages, returns = compute_gae(
            traj.reward,
            traj.value,
            next_values,
            traj.done,
            traj.terminated,
            cfg.gamma,
            cfg.gae_lambda,
            finite_horizon=cfg.finite_horizon_gae,
        )
        flat = jax.tree.map(
            lambda x: x.reshape((cfg.batch_size,) + x.shape[2:]),
            (traj.obs, traj.action, traj.log_prob, traj.value, advantages, returns, critic_obs),
        )

        def minibatch_step(carry, batch):
            params, opt_state, stop, first = carry
            grad_fn = jax.value_and_grad(
                lambda p: ppo_loss(p[0], p[1], policy, value_fn, batch, cfg), has_aux=True
            )
            (loss, aux), grads = grad_fn(params)
            if adaptive:
                # The update's first minibatch compares the rollout policy with itself (KL 0):
                # it says nothing about the step size. After the early stop the parameters no
                # longer move, so their KL no longer steers the rate. The clip brings a rate
                # restored from before a rollback under the lowered `learning_rate` (a rate
                # already within bounds, as after the first minibatch, it leaves alone).
                lr = learning_rate_of(opt_state)
                bounded = jnp.clip(lr, ADAPTIVE_LR_FLOOR * cfg.learning_rate, cfg.learning_rate)
                lr = jnp.where(first | stop, bounded, adapt_learning_rate(lr, aux["approx_kl"], cfg))
                opt_state = with_learning_rate(opt_state, lr)
            updates, new_opt_state = optimiser.update(grads, opt_state, params)
            new_params = optax.apply_updates(params, updates)
            # KL early stop: once a minibatch exceeds target_kl, skip the rest of the update.
            params, opt_state = jax.tree.map(
                lambda new, old: jnp.where(stop, old, new), (new_params, new_opt_state), (params, opt_state)
            )
            applied = ~stop
            stop = stop | (aux["approx_kl"] > cfg.target_kl)
            aux = dict(aux, loss=loss, applied=applied.astype(jnp.float32))
            return (params, opt_state, stop, jnp.zeros((), bool)), aux

        def epoch(carry, k):
            perm = jax.random.permutation(k, cfg.batch_size)
            batches = jax.tree.map(
                lambda x: x[perm].reshape((cfg.num_minibatches, cfg.minibatch_size) + x.shape[1:]), flat
            )
            return jax.lax.scan(minibatch_step, carry, batches)

        params = (actor_params, critic_params)
        (params, opt_state, _, _), aux = jax.lax.scan(
            epoch, (params, opt_state, jnp.zeros((), bool), jnp.ones((), bool)), jax.random.split(key, cfg.update_epochs)
        )
        applied = aux.pop("applied")
        n_applied = jnp.maximum(applied.sum(), 1.0)
        stats = {k: (v * applied).sum() / n_applied for k, v in aux.items()}
        stats["minibatches_applied"] = applied.sum()
        stats["learning_rate"] = learning_rate_of(opt_state) if adaptive else jnp.float32(cfg.learning_rate)
        var_returns = returns.var()
        stats["explained_variance"] = jnp.where(
            var_returns > 0, 1.0 - (returns - traj.value).var() / var_returns, 0.0
        )
        return params, opt_state, stats

    return update


def rollout_metrics(traj: Transition, log_std, spec) -> dict:
    """Per-iteration statistics of a rollout: episodes that ended in it, rewards, stages and
    the policy's current noise (`log_std`)."""
    metrics = dict(
        episode_metrics(traj),
        reward_mean=traj.reward.mean(),
        action_std=jnp.exp(log_std).mean(),
    )
    if spec.gripper_actions:
        # Whether the grippers' noise can still reach "close" (the mean is over all actions).
        metrics["gripper_action_std"] = jnp.exp(log_std[..., list(spec.gripper_actions)]).mean()
    return metrics


def initial_log_std(spec, cfg: PpoConfig) -> float | tuple[float, ...]:
    """The actor's initial log-std: one value, or one per action when the grippers differ."""
    if cfg.gripper_init_log_std is None:
        return cfg.init_log_std
    if not spec.gripper_actions:
        raise ValueError(f"ppo.gripper_init_log_std is set but task {spec.name} has no gripper actions")
    return tuple(
        float(cfg.gripper_init_log_std if i in spec.gripper_actions else cfg.init_log_std)
        for i in range(spec.action_size)
    )


def make_ppo(env, cfg: PpoConfig, env_layout: Callable | None = None, eval_env=None):
    """`env_layout`: how the caller lays out per-env arrays (`evaluation.evaluate_episodes`).
    `eval_env`: the env `evaluate` runs (default `env`), where training resets differ
    (a curriculum such as Pick Cube's `pushed_start_fraction`) but evaluation must not."""
    eval_env = env if eval_env is None else eval_env
    if eval_env.spec != env.spec:
        raise ValueError(f"eval_env's spec {eval_env.spec} differs from the training env's {env.spec}")
    obs_size = env.spec.observation_size
    init_log_std = initial_log_std(env.spec, cfg)
    if cfg.encoder:
        if not env.spec.privileged_size:
            raise ValueError(f"task {env.spec.name} has no privileged vector for an environment encoder")
        enc = dict(obs_size=obs_size, latent_size=cfg.latent_size, has_ids=env.spec.privileged_has_ids)
        actor = RmaActor(hidden=cfg.hidden_sizes, action_size=env.spec.action_size, init_log_std=init_log_std, **enc)
        critic = RmaCritic(hidden=cfg.hidden_sizes, **enc)
        input_size = obs_size + env.spec.privileged_size
    else:
        actor = GaussianActor(cfg.hidden_sizes, env.spec.action_size, init_log_std)
        critic = Critic(cfg.hidden_sizes)
        input_size = obs_size

    def policy_input(env_state):
        return network_input(env_state, cfg.encoder)

    def final_input(env_state):
        return network_input(env_state, cfg.encoder, final=True)

    optimiser = make_optimiser(cfg)
    update = make_ppo_update(actor.apply, critic.apply, optimiser, cfg)
    v_reset = batched_reset(env)
    v_step = batched_step(env)
    if cfg.batch_size % cfg.num_minibatches:
        raise ValueError(
            f"num_envs * rollout_steps = {cfg.batch_size} is not divisible by num_minibatches = {cfg.num_minibatches}"
        )

    def init(key):
        k_actor, k_critic, k_env, key = jax.random.split(key, 4)
        dummy = jnp.zeros((1, input_size))
        actor_params = actor.init(k_actor, dummy)
        critic_params = critic.init(k_critic, dummy)
        opt_state = optimiser.init((actor_params, critic_params))
        env_state = v_reset(jax.random.split(k_env, cfg.num_envs))
        return PpoState(actor_params, critic_params, opt_state, env_state, key, jnp.zeros((), jnp.int32))

    def rollout(state: PpoState):
        # Algorithm 1: the ramp factor of this iteration's global step, read by resets and pushes.
        beta = env.rand.beta(state.iteration * cfg.batch_size)
        start = state.env_state.replace(rand_beta=jnp.full_like(state.env_state.rand_beta, beta))

        def one_step(carry, _):
            env_state, key = carry
            key, k_act = jax.random.split(key)
            obs = policy_input(env_state)
            mean, log_std = actor.apply(state.actor_params, obs)
            action = mean + jnp.exp(log_std) * jax.random.normal(k_act, mean.shape)
            log_prob = gaussian_log_prob(mean, log_std, action)
            value = critic.apply(state.critic_params, obs)
            nxt = v_step(env_state, action)
            tr = Transition(
                obs=obs,
                action=action,
                log_prob=log_prob,
                value=value,
                reward=nxt.reward * cfg.reward_scale,
                done=nxt.done.astype(jnp.float32),
                terminated=nxt.terminated.astype(jnp.float32),
                final_obs=final_input(nxt),
                success_once=nxt.success_once,
                success=nxt.success,
                episode_return=nxt.episode_return,
                stage=nxt.stage,
            )
            return (nxt, key), tr

        (env_state, key), traj = jax.lax.scan(one_step, (start, state.key), None, length=cfg.rollout_steps)
        return env_state, key, traj

    def train_iteration(state: PpoState):
        env_state, key, traj = rollout(state)
        key, k_update = jax.random.split(key)
        (actor_params, critic_params), opt_state, stats = update(
            state.actor_params, state.critic_params, state.opt_state, traj, k_update
        )
        _, log_std = actor.apply(actor_params, traj.obs[0, :1])
        metrics = dict(
            stats,
            **rollout_metrics(traj, log_std, env.spec),
            rand_beta=env.rand.beta(state.iteration * cfg.batch_size),
        )
        new_state = PpoState(actor_params, critic_params, opt_state, env_state, key, state.iteration + 1)
        return new_state, metrics

    def evaluate(actor_params, key, num_envs: int, rand_beta=0.0):
        """One episode per env with the deterministic (mean) policy, randomised at `rand_beta`."""

        def act(env_state, carry, t):
            mean, _ = actor.apply(actor_params, policy_input(env_state))
            return mean, carry

        return evaluate_episodes(eval_env, act, key, num_envs, rand_beta, env_layout=env_layout)

    return actor, critic, init, train_iteration, evaluate
