"""GAE and the PPO loss against plain numpy references on random inputs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jax_kernels.agents.networks import Critic, GaussianActor
from jax_kernels.agents.ppo import PpoConfig, action_bound_loss, compute_gae, gaussian_log_prob, ppo_loss


def numpy_gae(rewards, values, next_values, dones, terminated, gamma, lam):
    T, N = rewards.shape
    adv = np.zeros((T, N))
    last = np.zeros(N)
    for t in reversed(range(T)):
        delta = rewards[t] + gamma * (1 - terminated[t]) * next_values[t] - values[t]
        last = delta + gamma * lam * (1 - dones[t]) * last
        adv[t] = last
    return adv, adv + values


def test_gae_matches_numpy():
    rng = np.random.default_rng(0)
    T, N = 17, 5
    rewards, values, next_values = (rng.normal(size=(T, N)) for _ in range(3))
    dones = (rng.random((T, N)) < 0.2).astype(np.float32)
    terminated = dones * (rng.random((T, N)) < 0.5)
    adv, ret = compute_gae(*(jnp.asarray(x) for x in (rewards, values, next_values, dones, terminated)), 0.8, 0.9)
    ref_adv, ref_ret = numpy_gae(rewards, values, next_values, dones, terminated, 0.8, 0.9)
    np.testing.assert_allclose(np.asarray(adv), ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ret), ref_ret, rtol=1e-5, atol=1e-5)


def numpy_finite_horizon_gae(rewards, values, next_values, dones, terminated, gamma, lam):
    """From the definition: at each step, the lam^(n-1)-weighted mean of the n-step returns
    that end by its episode's or the rollout's end, minus V."""
    T, N = rewards.shape
    adv = np.zeros((T, N))
    for i in range(N):
        for t in range(T):
            end = t
            while end < T - 1 and not dones[end, i]:
                end += 1
            weighted, weights = 0.0, 0.0
            for n in range(1, end - t + 2):
                last = t + n - 1
                g = sum(gamma**k * rewards[t + k, i] for k in range(n))
                g += gamma**n * (1 - terminated[last, i]) * next_values[last, i]
                weighted += lam ** (n - 1) * g
                weights += lam ** (n - 1)
            adv[t, i] = weighted / weights - values[t, i]
    return adv, adv + values


def test_finite_horizon_gae_matches_its_definition_and_standard_gae_far_from_the_end():
    rng = np.random.default_rng(2)
    T, N = 23, 4
    rewards, values, next_values = (rng.normal(size=(T, N)) for _ in range(3))
    dones = (rng.random((T, N)) < 0.15).astype(np.float32)
    terminated = dones * (rng.random((T, N)) < 0.5)
    args = tuple(jnp.asarray(x) for x in (rewards, values, next_values, dones, terminated))
    adv, ret = compute_gae(*args, 0.8, 0.9, finite_horizon=True)
    ref_adv, ref_ret = numpy_finite_horizon_gae(rewards, values, next_values, dones, terminated, 0.8, 0.9)
    np.testing.assert_allclose(np.asarray(adv), ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ret), ref_ret, rtol=1e-5, atol=1e-5)
    # It differs from standard GAE where a segment is short...
    std_adv, _ = compute_gae(*args, 0.8, 0.9)
    assert np.max(np.abs(np.asarray(adv) - np.asarray(std_adv))) > 1e-2
    # ...and agrees with it far from every segment's end (lam^180 ~ 6e-9), on a rollout
    # where, as in a real one, V of the state reached at t is the value at t + 1.
    rewards, values = rng.normal(size=(2, 200, 2)).astype(np.float32)
    next_values = np.concatenate([values[1:], rng.normal(size=(1, 2)).astype(np.float32)])
    no_done = np.zeros((200, 2), np.float32)
    long = tuple(jnp.asarray(x) for x in (rewards, values, next_values, no_done, no_done))
    fin, _ = compute_gae(*long, 0.8, 0.9, finite_horizon=True)
    std, _ = compute_gae(*long, 0.8, 0.9)
    np.testing.assert_allclose(np.asarray(fin[:20]), np.asarray(std[:20]), rtol=1e-4, atol=1e-4)
    assert np.max(np.abs(np.asarray(fin[-5:]) - np.asarray(std[-5:]))) > 1e-2


def test_the_config_key_reaches_the_trainers_ppo_settings():
    """`ppo.finite_horizon_gae` goes from the Rust-resolved config into the PpoConfig whose
    `finite_horizon_gae` the update passes to compute_gae; off unless set."""
    from pathlib import Path

    from bigrasp import resolve_config
    from jax_kernels.api import _ppo_config

    smoke = Path(__file__).resolve().parents[1] / "pipelines" / "smoke.toml"
    assert _ppo_config(resolve_config(smoke, [])).finite_horizon_gae is False
    assert _ppo_config(resolve_config(smoke, ["ppo.finite_horizon_gae=true"])).finite_horizon_gae is True


def test_truncation_bootstraps_and_termination_does_not():
    # One step, done: truncated keeps gamma * V(final), terminated drops it.
    r, v, nv = jnp.array([[1.0]]), jnp.array([[0.0]]), jnp.array([[10.0]])
    done = jnp.array([[1.0]])
    adv_trunc, _ = compute_gae(r, v, nv, done, jnp.array([[0.0]]), 0.5, 0.9)
    adv_term, _ = compute_gae(r, v, nv, done, jnp.array([[1.0]]), 0.5, 0.9)
    assert float(adv_trunc[0, 0]) == 6.0
    assert float(adv_term[0, 0]) == 1.0


def numpy_mlp(params, x, final_tanh=False):
    layers = sorted(params, key=lambda k: int(k.split("_")[1]))
    for i, name in enumerate(layers):
        x = x @ np.asarray(params[name]["kernel"]) + np.asarray(params[name]["bias"])
        if i < len(layers) - 1:
            x = np.tanh(x)
    return x


def test_ppo_loss_matches_numpy():
    rng = np.random.default_rng(1)
    B, obs_dim, act_dim = 64, 7, 3
    cfg = PpoConfig(hidden_sizes=(16, 16), clip_coef=0.2, vf_coef=0.5, ent_coef=0.01, action_bound_coef=0.3)
    actor, critic = GaussianActor(cfg.hidden_sizes, act_dim, -0.5), Critic(cfg.hidden_sizes)
    obs = rng.normal(size=(B, obs_dim)).astype(np.float32)
    a_params = actor.init(jax.random.PRNGKey(0), obs)
    c_params = critic.init(jax.random.PRNGKey(1), obs)
    # Perturb the log-std so the ratio moves away from 1 (clipping active on some samples).
    a_params = jax.tree.map(lambda x: x, a_params)
    a_params["params"]["log_std"] = jnp.asarray(rng.normal(scale=0.3, size=act_dim) - 0.5, jnp.float32)
    # Scale the output layer so that some means leave the [-1, 1] action box (bound term active).
    mlp = a_params["params"]["MLP_0"]
    last = max(mlp, key=lambda k: int(k.split("_")[1]))
    mlp[last]["kernel"] = mlp[last]["kernel"] * 100.0
    action = rng.normal(size=(B, act_dim)).astype(np.float32)
    old_log_prob = rng.normal(scale=0.5, size=B).astype(np.float32) - 4.0
    old_value = rng.normal(size=B).astype(np.float32)
    adv = rng.normal(size=B).astype(np.float32)
    returns = rng.normal(size=B).astype(np.float32)
    batch = tuple(jnp.asarray(x) for x in (obs, action, old_log_prob, old_value, adv, returns, obs))
    total, aux = ppo_loss(a_params, c_params, actor.apply, critic.apply, batch, cfg)

    p = jax.tree.map(np.asarray, a_params["params"])
    mean = numpy_mlp(p["MLP_0"], obs)
    log_std = p["log_std"]
    logp = np.sum(-0.5 * ((action - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi), axis=-1)
    ratio = np.exp(logp - old_log_prob)
    a = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg = np.maximum(-a * ratio, -a * np.clip(ratio, 0.8, 1.2)).mean()
    value = numpy_mlp(jax.tree.map(np.asarray, c_params["params"])["MLP_0"], obs)[:, 0]
    clipped = old_value + np.clip(value - old_value, -0.2, 0.2)
    v_loss = 0.5 * np.maximum((value - returns) ** 2, (clipped - returns) ** 2).mean()
    entropy = np.sum(log_std + 0.5 * (1 + np.log(2 * np.pi)))
    bound = np.sum(np.maximum(np.abs(mean) - 1.0, 0.0) ** 2, axis=-1).mean()
    ref_total = pg - 0.01 * entropy + 0.5 * v_loss + 0.3 * bound
    assert bound > 0, "test inputs should put some means outside the action box"
    assert 0 < float(aux["clip_frac"]) < 1, "test inputs should exercise clipping"
    np.testing.assert_allclose(float(aux["pg_loss"]), pg, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(float(aux["v_loss"]), v_loss, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(float(aux["entropy"]), entropy, rtol=1e-5)
    np.testing.assert_allclose(float(total), ref_total, rtol=1e-4, atol=1e-5)


def test_gaussian_log_prob_matches_numpy():
    rng = np.random.default_rng(2)
    mean, x = rng.normal(size=(2, 10, 4))
    log_std = rng.normal(size=(10, 4)) * 0.3
    ref = np.sum(-0.5 * ((x - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi), axis=-1)
    np.testing.assert_allclose(np.asarray(gaussian_log_prob(mean, log_std, x)), ref, rtol=1e-5)


def test_action_bound_loss_is_zero_inside_the_box_and_pulls_outside_means_back():
    mean = jnp.array([[0.3, -0.99, 1.0], [1.5, -2.0, 0.0]])
    # Only 1.5 and -2.0 are outside: (0.5^2 + 1.0^2) / 2 rows.
    np.testing.assert_allclose(float(action_bound_loss(mean)), (0.25 + 1.0) / 2, rtol=1e-6)
    grad = np.asarray(jax.grad(action_bound_loss)(mean))
    assert np.all(grad[0] == 0) and grad[1, 2] == 0
    # Gradient descent moves the outside means towards the box.
    assert grad[1, 0] > 0 and grad[1, 1] < 0


def test_gripper_actions_start_with_their_own_log_std(pick_cube_env):
    import pytest

    from jax_kernels.agents.ppo import initial_log_std
    from jax_kernels.envs.base import TaskSpec
    from jax_kernels.rma.policy import RmaActor

    spec = pick_cube_env.spec
    assert spec.gripper_actions == (7, 15)
    assert initial_log_std(spec, PpoConfig()) == -0.5
    per_action = initial_log_std(spec, PpoConfig(gripper_init_log_std=0.25))
    expected = np.full(16, -0.5, np.float32)
    expected[[7, 15]] = 0.25
    obs = jnp.zeros((3, spec.observation_size))
    actor = GaussianActor((8,), 16, per_action)
    _, log_std = actor.apply(actor.init(jax.random.PRNGKey(0), obs), obs)
    np.testing.assert_array_equal(np.asarray(log_std), np.broadcast_to(expected, (3, 16)))
    # The RMA actor passes it on to its policy head.
    rma = RmaActor(obs_size=spec.observation_size, hidden=(8,), action_size=16, init_log_std=per_action, has_ids=False)
    inputs = jnp.zeros((3, spec.observation_size + 4))
    params = rma.init(jax.random.PRNGKey(1), inputs)
    np.testing.assert_array_equal(np.asarray(rma.apply(params, inputs)[1][0]), expected)
    no_grippers = TaskSpec("stick_task", "", 16, 10, 4, 0.05, 0.01)
    with pytest.raises(ValueError, match="has no gripper actions"):
        initial_log_std(no_grippers, PpoConfig(gripper_init_log_std=0.0))


def _update_once(cfg, start_lr=None):
    """One PPO update of a tiny actor-critic on a rollout sampled from the actor itself (so the
    first minibatch's KL is 0): returns the stats and the optimiser state after it."""
    from jax_kernels.agents.ppo import Transition, make_optimiser, make_ppo_update, with_learning_rate

    T, N, obs_dim, act_dim = 4, cfg.num_envs, 5, 2
    actor, critic = GaussianActor(cfg.hidden_sizes, act_dim, -0.5), Critic(cfg.hidden_sizes)
    k = jax.random.split(jax.random.PRNGKey(3), 5)
    obs = jax.random.normal(k[0], (T, N, obs_dim))
    a_params, c_params = actor.init(k[1], obs[0]), critic.init(k[2], obs[0])
    mean, log_std = actor.apply(a_params, obs)
    action = mean + jnp.exp(log_std) * jax.random.normal(k[3], mean.shape)
    zeros = jnp.zeros((T, N))
    traj = Transition(
        obs=obs, action=action, log_prob=gaussian_log_prob(mean, log_std, action), value=critic.apply(c_params, obs),
        reward=jax.random.normal(k[4], (T, N)), done=zeros, terminated=zeros, final_obs=obs[-1],
        success_once=zeros, success=zeros, episode_return=zeros, stage=zeros,
    )
    optimiser = make_optimiser(cfg)
    opt_state = optimiser.init((a_params, c_params))
    if start_lr is not None:
        opt_state = with_learning_rate(opt_state, jnp.float32(start_lr))
    update = jax.jit(make_ppo_update(actor.apply, critic.apply, optimiser, cfg))
    _, opt_state, stats = update(a_params, c_params, opt_state, traj, jax.random.PRNGKey(4))
    return stats, opt_state


def _adaptive(**kw):
    base = dict(num_envs=16, rollout_steps=4, num_minibatches=4, update_epochs=2, hidden_sizes=(16, 16),
                lr_schedule="adaptive_kl", desired_kl=0.01)
    return PpoConfig(**{**base, **kw})


def test_adaptive_learning_rate_falls_when_steps_overshoot_the_kl():
    from jax_kernels.agents.ppo import ADAPTIVE_LR_FLOOR, learning_rate_of

    cfg = _adaptive(learning_rate=0.5, target_kl=1e9)  # huge Adam steps, no early stop
    stats, opt_state = _update_once(cfg)
    lr = float(learning_rate_of(opt_state))
    assert ADAPTIVE_LR_FLOOR * 0.5 <= lr < 0.5 / 1.5, lr
    assert float(stats["approx_kl"]) > 2 * cfg.desired_kl and float(stats["minibatches_applied"]) == 8
    assert float(stats["learning_rate"]) == lr


def test_adaptive_learning_rate_rises_by_its_step_when_the_kl_is_small_up_to_learning_rate():
    from jax_kernels.agents.ppo import learning_rate_of

    # From 2e-4 the steps barely move the policy: every minibatch after the update's first
    # (which compares the rollout policy with itself) multiplies the rate by 1.5.
    stats, opt_state = _update_once(_adaptive(learning_rate=1e-2), start_lr=2e-4)
    assert float(stats["approx_kl"]) < 0.005
    np.testing.assert_allclose(float(learning_rate_of(opt_state)), 2e-4 * 1.5**7, rtol=1e-5)
    # A rate under the floor (1% of learning_rate) is brought up to it, then adapts from there.
    _, opt_state = _update_once(_adaptive(learning_rate=1e-2), start_lr=1e-6)
    np.testing.assert_allclose(float(learning_rate_of(opt_state)), 1e-4 * 1.5**7, rtol=1e-5)
    # A rate above `learning_rate` (restored from before a rollback lowered it) is brought under it.
    _, opt_state = _update_once(_adaptive(learning_rate=1e-6), start_lr=2e-6)
    assert float(learning_rate_of(opt_state)) == np.float32(1e-6)


def test_adaptive_learning_rate_stops_moving_with_the_kl_early_stop():
    from jax_kernels.agents.ppo import learning_rate_of

    # The second minibatch sees the first's big step (KL > target_kl): it still steps, at the
    # rate divided once, and stops the update; the skipped minibatches leave the rate alone.
    stats, opt_state = _update_once(_adaptive(learning_rate=0.5, target_kl=0.05))
    assert float(stats["minibatches_applied"]) == 2
    np.testing.assert_allclose(float(learning_rate_of(opt_state)), 0.5 / 1.5, rtol=1e-6)


def test_fixed_learning_rate_keeps_the_plain_adam_state_and_reports_its_rate():
    import pytest

    from jax_kernels.agents.ppo import make_optimiser

    cfg = _adaptive(learning_rate=3e-4, lr_schedule="fixed")
    stats, opt_state = _update_once(cfg)
    assert not hasattr(opt_state[1], "hyperparams"), "the fixed schedule's checkpoints keep their layout"
    assert float(stats["learning_rate"]) == np.float32(3e-4)
    with pytest.raises(ValueError, match="ppo.lr_schedule 'cosine' is not one of fixed, adaptive_kl"):
        make_optimiser(_adaptive(lr_schedule="cosine"))
