"""SAC (tanh-squashed Gaussian actor, twin Q critics with Polyak targets, auto-tuned
temperature) as one jitted iteration over a device-resident replay buffer.

`make_sac(env, cfg, reward_fn=None)` returns pure functions, like `make_ppo`:
  init(key, reward_params=None) -> SacState
  train_iteration(state) -> (state, metrics)
      collect `steps_per_iteration` steps in all `num_envs` vmapped envs (lax.scan;
      uniform random actions until `learning_starts` transitions were collected),
      append them to the ring buffer, then run `num_updates` gradient updates
      (lax.scan over minibatches drawn uniformly from the filled part). One XLA
      program, no host syncs. The returned state has exactly the input's pytree
      structure, shapes and dtypes, so `jax.jit(train_iteration, donate_argnums=0)`
      updates the replay buffer, env states and optimiser states in place (without
      donation every iteration would copy the whole buffer).
  evaluate(actor_params, key, num_envs, rand_beta=0.0) -> per-env arrays
      one episode per env with the deterministic policy tanh(mean); jit it with
      `static_argnums=2`.

bi-RMA SAC (`encoder=True`): actor and critics see [x, g | e, s], the observation
followed by the env's privileged vector, through their own environment encoders
(`rma.policy.RmaTanhActor`, `RmaTwinQ`), trained by the actor and critic losses.
The replay buffer then stores those joint inputs (obs and next_obs each
observation_size + privileged_size wide), so `reward_fn` sees them too.

Per iteration: `num_updates = updates_per_iteration` if set, else
`round(utd_ratio * num_envs * steps_per_iteration)`; updates run only once the
buffer holds `learning_starts` transitions (a `lax.cond`, so iterations before that
cost no update compute). Each update: critic step on the soft Bellman target
`r + gamma (1 - terminated) (min_i Q'_i(s', a') - alpha log pi(a'|s'))`, `a' ~ pi(s')`,
with the target critics; then the actor step against the freshly updated critics;
then the temperature step; then the Polyak target update with `tau`. Time-limit
truncation bootstraps (`next_obs` is the env's `final_obs`, the observation reached
before the auto-reset); only `terminated` (non-finite physics here) cuts it.

`reward_fn(obs, action, next_obs) -> reward` (batched over a leading axis), when
given, replaces the env reward in what is stored (PEBBLE). A learned reward's
parameters can ride in the state: `init(key, reward_params=p)` makes every call
`reward_fn(obs, action, next_obs, state.reward_params)`, so new parameters need
no recompilation (`state.replace(reward_params=...)`, then relabel the buffer with
`replay.relabel`). `reward_scale` applies to the env reward only.

Hyperparameter defaults follow FACTS section 5 (ManiSkill's SAC baseline).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jax_kernels.agents import replay
from jax_kernels.agents.evaluation import evaluate_episodes
from jax_kernels.agents.metrics import episode_metrics
from jax_kernels.agents.replay import ReplayBuffer, Transition
from jax_kernels.agents.sac_networks import LOG_STD_MAX, LOG_STD_MIN, TanhGaussianActor, TwinQ
from jax_kernels.envs import batched_reset, batched_step
from jax_kernels.rma.policy import network_input, RmaTanhActor, RmaTwinQ

LOG_2PI = math.log(2.0 * math.pi)
LOG_2 = math.log(2.0)


@dataclass(frozen=True)
class SacConfig:
    num_envs: int = 256
    # Env steps per env collected each iteration.
    steps_per_iteration: int = 4
    # Replay capacity in transitions (the whole buffer, all envs together).
    buffer_size: int = 1_000_000
    batch_size: int = 1024
    gamma: float = 0.8
    tau: float = 0.01
    # Adam learning rate of the actor, the critics and the temperature.
    learning_rate: float = 3e-4
    # Transitions collected with uniform random actions before the first update.
    learning_starts: int = 4000
    # Gradient updates per env transition collected.
    utd_ratio: float = 0.5
    # Overrides utd_ratio when set: gradient updates per iteration.
    updates_per_iteration: int | None = None
    init_alpha: float = 1.0
    autotune_alpha: bool = True
    # None: -|A|.
    target_entropy: float | None = None
    hidden_sizes: tuple = (256, 256, 256)
    num_critics: int = 2
    critic_layer_norm: bool = False
    log_std_min: float = LOG_STD_MIN
    log_std_max: float = LOG_STD_MAX
    # Global-norm gradient clip of each network's update; None: no clipping.
    max_grad_norm: float | None = None
    reward_scale: float = 1.0
    # Bimanual RMA base policy: actor and critics condition on z = mu(e, s).
    encoder: bool = False
    latent_size: int = 8

    @classmethod
    def from_pipeline(cls, cfg: dict) -> "SacConfig":
        """From the resolved pipeline config (Rust's JSON): `[sac]`, `task.num_envs`, `[encoder]`."""
        sac = dict(cfg["sac"])
        sac["hidden_sizes"] = tuple(sac.pop("hidden_sizes"))
        encoder = cfg.get("encoder") or {}
        return cls(
            num_envs=int(cfg["task"]["num_envs"]),
            encoder=bool(encoder.get("enabled", False)),
            latent_size=int(encoder.get("latent_size", 8)),
            **sac,
        )

    @property
    def transitions_per_iteration(self) -> int:
        return self.num_envs * self.steps_per_iteration

    @property
    def num_updates(self) -> int:
        if self.updates_per_iteration is not None:
            return int(self.updates_per_iteration)
        return int(math.floor(self.utd_ratio * self.transitions_per_iteration + 0.5))

    @property
    def update_threshold(self) -> int:
        """Buffer size from which iterations make gradient updates."""
        return max(min(self.learning_starts, self.buffer_size), 1)


@struct.dataclass
class SacState:
    actor_params: Any
    critic_params: Any
    target_critic_params: Any
    log_alpha: jax.Array
    actor_opt_state: Any
    critic_opt_state: Any
    alpha_opt_state: Any
    buffer: ReplayBuffer
    env_state: Any
    key: jax.Array
    iteration: jax.Array
    # Parameters of a learned reward_fn (None: reward_fn takes none).
    reward_params: Any = None


class StepRecord(NamedTuple):
    obs: jax.Array
    action: jax.Array
    env_reward: jax.Array
    next_obs: jax.Array
    done: jax.Array
    terminated: jax.Array
    success_once: jax.Array
    success: jax.Array
    episode_return: jax.Array
    stage: jax.Array
    extra: Any = None


class SacFunctions(NamedTuple):
    actor: TanhGaussianActor
    critic: TwinQ
    init: Callable
    train_iteration: Callable
    evaluate: Callable


# -- SAC math (pure, tested against numpy) -----------------------------------------------


def tanh_gaussian_log_prob(mean, log_std, pre_tanh):
    """log pi(tanh(u)) for u ~ N(mean, exp(log_std)^2), summed over the last axis.

    Includes the change of variables: - sum log(1 - tanh(u)^2), computed stably as
    2 (log 2 - u - softplus(-2u)).
    """
    z = (pre_tanh - mean) * jnp.exp(-log_std)
    gauss = jnp.sum(-0.5 * z**2 - log_std - 0.5 * LOG_2PI, axis=-1)
    log_det = jnp.sum(2.0 * (LOG_2 - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh)), axis=-1)
    return gauss - log_det


def sample_tanh_gaussian(key, mean, log_std):
    """Reparameterised action in (-1, 1) and its log-probability."""
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return jnp.tanh(u), tanh_gaussian_log_prob(mean, log_std, u)


def critic_target(reward, terminated, next_q, next_log_prob, alpha, gamma):
    """Soft Bellman target r + gamma (1 - terminated) (min_i next_q[i] - alpha next_log_prob).

    `next_q` is [num_critics, B]. A terminated entry drops the bootstrap term with a
    select, so a non-finite value there cannot leak into the target.
    """
    soft_value = jnp.min(next_q, axis=0) - alpha * next_log_prob
    return reward + gamma * jnp.where(terminated > 0.5, 0.0, soft_value)


def critic_loss_fn(critic_params, critic, obs, action, target):
    """Sum over the critics of the mean squared TD error; aux: mean Q."""
    q = critic.apply(critic_params, obs, action)
    return jnp.sum(jnp.mean((q - target[None]) ** 2, axis=-1)), q.mean()


def actor_loss_fn(actor_params, actor, critic, critic_params, obs, alpha, key):
    """E[alpha log pi(a|s) - min_i Q_i(s, a)], a ~ pi(s) reparameterised; aux: log pi."""
    mean, log_std = actor.apply(actor_params, obs)
    action, log_prob = sample_tanh_gaussian(key, mean, log_std)
    q = jnp.min(critic.apply(critic_params, obs, action), axis=0)
    return jnp.mean(alpha * log_prob - q), log_prob


def alpha_loss_fn(log_alpha, log_prob, target_entropy):
    """-log_alpha E[log pi + target_entropy]: its gradient raises alpha while the policy's
    entropy (-E log pi) is below the target and lowers it while above."""
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + target_entropy))


def pearson(x, y):
    """Pearson correlation of two 1-d arrays; 0 where either is constant."""
    xc, yc = x - x.mean(), y - y.mean()
    denom = jnp.sqrt((xc**2).sum() * (yc**2).sum())
    return jnp.where(denom > 0, (xc * yc).sum() / jnp.maximum(denom, 1e-30), 0.0)


def polyak(target, online, tau):
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


# -- the agent -----------------------------------------------------------------------------


def _validate(cfg: SacConfig) -> None:
    for name in ("num_envs", "steps_per_iteration", "buffer_size", "batch_size"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"sac.{name} must be >= 1, got {getattr(cfg, name)}")
    if cfg.num_updates < 0:
        raise ValueError(f"sac updates per iteration must be >= 0, got {cfg.num_updates}")
    if not 0.0 < cfg.tau <= 1.0:
        raise ValueError(f"sac.tau must be in (0, 1], got {cfg.tau}")
    if cfg.learning_starts > cfg.buffer_size:
        raise ValueError(
            f"sac.learning_starts = {cfg.learning_starts} exceeds buffer_size = {cfg.buffer_size}: no update would run"
        )
    if cfg.init_alpha <= 0.0:
        raise ValueError(f"sac.init_alpha must be > 0, got {cfg.init_alpha}")


# Bound on anything stored in the replay buffer: a value that overflows a network's
# LayerNorm (squares beyond float32) turns every later update NaN.
STORE_BOUND = 1e6


def _finite(x):
    return jnp.clip(jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0), -STORE_BOUND, STORE_BOUND)


def make_sac(
    env,
    cfg: SacConfig,
    reward_fn: Callable | None = None,
    transition_extra: Callable | None = None,
    env_layout: Callable | None = None,
) -> SacFunctions:
    """`transition_extra(env_state) -> pytree` (batched over envs), when given, is stored
    with every transition as `Transition.extra` (computed from the state it starts from).
    `env_layout`: how the caller lays out per-env arrays (`evaluation.evaluate_episodes`)."""
    _validate(cfg)
    obs_size, act_size = env.spec.observation_size, env.spec.action_size
    if cfg.encoder:
        if not env.spec.privileged_size:
            raise ValueError(f"task {env.spec.name} has no privileged vector for an environment encoder")
        enc = dict(obs_size=obs_size, latent_size=cfg.latent_size, has_ids=env.spec.privileged_has_ids)
        actor = RmaTanhActor(
            hidden=cfg.hidden_sizes, action_size=act_size, log_std_min=cfg.log_std_min, log_std_max=cfg.log_std_max, **enc
        )
        critic = RmaTwinQ(hidden=cfg.hidden_sizes, num_critics=cfg.num_critics, layer_norm=cfg.critic_layer_norm, **enc)
        input_size = obs_size + env.spec.privileged_size
    else:
        actor = TanhGaussianActor(cfg.hidden_sizes, act_size, cfg.log_std_min, cfg.log_std_max)
        critic = TwinQ(cfg.hidden_sizes, cfg.num_critics, cfg.critic_layer_norm)
        input_size = obs_size

    def policy_input(env_state):
        return network_input(env_state, cfg.encoder)

    def final_input(env_state):
        return network_input(env_state, cfg.encoder, final=True)

    def make_opt():
        adam = optax.adam(cfg.learning_rate)
        return adam if cfg.max_grad_norm is None else optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), adam)

    actor_opt, critic_opt, alpha_opt = make_opt(), make_opt(), optax.adam(cfg.learning_rate)
    target_entropy = float(-act_size if cfg.target_entropy is None else cfg.target_entropy)
    v_reset = batched_reset(env)
    v_step = batched_step(env)
    per_iter = cfg.transitions_per_iteration
    num_updates = cfg.num_updates
    # Updates start once the buffer holds this many transitions (at least one).
    update_threshold = cfg.update_threshold

    def compute_reward(state: SacState, obs, action, next_obs, env_reward):
        if reward_fn is None:
            return env_reward * cfg.reward_scale
        if state.reward_params is None:
            return reward_fn(obs, action, next_obs)
        return reward_fn(obs, action, next_obs, state.reward_params)

    def _unbatched_extra():
        """One transition's `extra`, zeros (the buffer's example row)."""
        one = jax.eval_shape(lambda k: transition_extra(v_reset(jax.random.split(k, 1))), jax.random.PRNGKey(0))
        return jax.tree.map(lambda x: jnp.zeros(x.shape[1:], x.dtype), one)

    def init(key, reward_params=None) -> SacState:
        k_actor, k_critic, k_env, key = jax.random.split(key, 4)
        dummy_obs = jnp.zeros((1, input_size))
        dummy_act = jnp.zeros((1, act_size))
        actor_params = actor.init(k_actor, dummy_obs)
        critic_params = critic.init(k_critic, dummy_obs, dummy_act)
        log_alpha = jnp.asarray(math.log(cfg.init_alpha), jnp.float32)
        example = Transition(
            obs=jnp.zeros(input_size, jnp.float32),
            action=jnp.zeros(act_size, jnp.float32),
            reward=jnp.zeros((), jnp.float32),
            next_obs=jnp.zeros(input_size, jnp.float32),
            done=jnp.zeros((), jnp.float32),
            terminated=jnp.zeros((), jnp.float32),
            env_reward=None if reward_fn is None else jnp.zeros((), jnp.float32),
            extra=None if transition_extra is None else _unbatched_extra(),
        )
        return SacState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=jax.tree.map(jnp.copy, critic_params),
            log_alpha=log_alpha,
            actor_opt_state=actor_opt.init(actor_params),
            critic_opt_state=critic_opt.init(critic_params),
            alpha_opt_state=alpha_opt.init(log_alpha),
            buffer=replay.init(cfg.buffer_size, example),
            env_state=v_reset(jax.random.split(k_env, cfg.num_envs)),
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            reward_params=reward_params,
        )

    def collect(state: SacState, key):
        # Report Algorithm 1: the ramp factor of this iteration's global step.
        beta = env.rand.beta(state.iteration.astype(jnp.float32) * per_iter)
        start = state.env_state.replace(rand_beta=jnp.full_like(state.env_state.rand_beta, beta))
        # Transitions collected before this iteration (clamped: only compared with learning_starts).
        collected = jnp.minimum(state.iteration, cfg.learning_starts // per_iter + 1) * per_iter

        def one_step(carry, t):
            env_state, key = carry
            key, k_policy, k_random = jax.random.split(key, 3)
            obs = policy_input(env_state)
            mean, log_std = actor.apply(state.actor_params, obs)
            policy_action, _ = sample_tanh_gaussian(k_policy, mean, log_std)
            random_action = jax.random.uniform(k_random, policy_action.shape, minval=-1.0, maxval=1.0)
            warmup = collected + t * cfg.num_envs < cfg.learning_starts
            action = jnp.where(warmup, random_action, policy_action)
            nxt = v_step(env_state, action)
            rec = StepRecord(
                obs=obs,
                action=action,
                env_reward=nxt.reward,
                next_obs=final_input(nxt),
                done=nxt.done.astype(jnp.float32),
                terminated=nxt.terminated.astype(jnp.float32),
                success_once=nxt.success_once,
                success=nxt.success,
                episode_return=nxt.episode_return,
                stage=nxt.stage,
                extra=None if transition_extra is None else transition_extra(env_state),
            )
            return (nxt, key), rec

        steps = jnp.arange(cfg.steps_per_iteration, dtype=jnp.int32)
        (env_state, _), traj = jax.lax.scan(one_step, (start, key), steps)
        return env_state, traj, beta

    def sgd_step(buffer: ReplayBuffer, carry, key):
        actor_params, critic_params, target_params, log_alpha, a_opt, c_opt, al_opt = carry
        k_sample, k_next, k_actor = jax.random.split(key, 3)
        batch = replay.sample(buffer, k_sample, cfg.batch_size)
        alpha = jnp.exp(log_alpha)

        next_mean, next_log_std = actor.apply(actor_params, batch.next_obs)
        next_action, next_log_prob = sample_tanh_gaussian(k_next, next_mean, next_log_std)
        next_q = critic.apply(target_params, batch.next_obs, next_action)
        target = jax.lax.stop_gradient(
            critic_target(batch.reward, batch.terminated, next_q, next_log_prob, alpha, cfg.gamma)
        )
        (c_loss, q_mean), c_grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(
            critic_params, critic, batch.obs, batch.action, target
        )
        c_updates, c_opt = critic_opt.update(c_grads, c_opt, critic_params)
        critic_params = optax.apply_updates(critic_params, c_updates)

        (a_loss, log_prob), a_grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(
            actor_params, actor, critic, critic_params, batch.obs, alpha, k_actor
        )
        a_updates, a_opt = actor_opt.update(a_grads, a_opt, actor_params)
        actor_params = optax.apply_updates(actor_params, a_updates)

        al_loss, al_grad = jax.value_and_grad(alpha_loss_fn)(log_alpha, log_prob, target_entropy)
        if cfg.autotune_alpha:
            al_updates, al_opt = alpha_opt.update(al_grad, al_opt, log_alpha)
            log_alpha = optax.apply_updates(log_alpha, al_updates)

        target_params = polyak(target_params, critic_params, cfg.tau)
        stats = dict(
            critic_loss=c_loss,
            actor_loss=a_loss,
            alpha_loss=al_loss,
            entropy=-log_prob.mean(),
            q_mean=q_mean,
        )
        return (actor_params, critic_params, target_params, log_alpha, a_opt, c_opt, al_opt), stats

    stat_names = ("critic_loss", "actor_loss", "alpha_loss", "entropy", "q_mean")

    def update(state: SacState, buffer: ReplayBuffer, key):
        carry = (
            state.actor_params,
            state.critic_params,
            state.target_critic_params,
            state.log_alpha,
            state.actor_opt_state,
            state.critic_opt_state,
            state.alpha_opt_state,
        )
        zeros = {k: jnp.zeros((), jnp.float32) for k in stat_names}
        if num_updates == 0:
            return carry, zeros, jnp.zeros((), jnp.float32)

        def run(carry):
            carry, stats = jax.lax.scan(
                lambda c, k: sgd_step(buffer, c, k), carry, jax.random.split(key, num_updates)
            )
            return carry, {k: v.mean() for k, v in stats.items()}

        def skip(carry):
            return carry, zeros

        ready = buffer.size >= update_threshold
        carry, stats = jax.lax.cond(ready, run, skip, carry)
        return carry, stats, jnp.where(ready, float(num_updates), 0.0)

    def train_iteration(state: SacState):
        key, k_collect, k_update = jax.random.split(state.key, 3)
        env_state, traj, beta = collect(state, k_collect)
        flat = jax.tree.map(lambda x: x.reshape((per_iter,) + x.shape[2:]), traj)
        obs, next_obs = _finite(flat.obs), _finite(flat.next_obs)
        reward = compute_reward(state, obs, flat.action, next_obs, flat.env_reward).astype(jnp.float32)
        buffer = replay.add_batch(
            state.buffer,
            Transition(
                obs=obs,
                action=flat.action,
                reward=_finite(reward),
                next_obs=next_obs,
                done=flat.done,
                terminated=flat.terminated,
                env_reward=None if reward_fn is None else _finite(flat.env_reward),
                extra=flat.extra,
            ),
        )
        (actor_p, critic_p, target_p, log_alpha, a_opt, c_opt, al_opt), stats, applied = update(
            state, buffer, k_update
        )
        metrics = dict(
            stats,
            **episode_metrics(traj),
            alpha=jnp.exp(log_alpha),
            updates_applied=applied,
            buffer_size=buffer.size.astype(jnp.float32),
            reward_mean=reward.mean(),
            rand_beta=beta,
            # Largest |policy input| collected (diagnoses exploding observations).
            obs_absmax=jnp.max(jnp.abs(flat.obs)),
        )
        if reward_fn is not None:
            metrics["env_reward_mean"] = flat.env_reward.mean()
            # How well the stored (learned) reward tracks the env's on this fresh batch.
            metrics["reward_correlation"] = pearson(reward, _finite(flat.env_reward))
        new_state = SacState(
            actor_params=actor_p,
            critic_params=critic_p,
            target_critic_params=target_p,
            log_alpha=log_alpha,
            actor_opt_state=a_opt,
            critic_opt_state=c_opt,
            alpha_opt_state=al_opt,
            buffer=buffer,
            env_state=env_state,
            key=key,
            iteration=state.iteration + 1,
            reward_params=state.reward_params,
        )
        return new_state, metrics

    def evaluate(actor_params, key, num_envs: int, rand_beta=0.0):
        """One episode per env with the deterministic policy tanh(mean), randomised at `rand_beta`."""

        def act(env_state, carry, t):
            mean, _ = actor.apply(actor_params, policy_input(env_state))
            return jnp.tanh(mean), carry

        return evaluate_episodes(env, act, key, num_envs, rand_beta, env_layout=env_layout)

    return SacFunctions(actor, critic, init, train_iteration, evaluate)
