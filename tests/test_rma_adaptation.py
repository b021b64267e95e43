"""RMA adaptation (report Algorithm 2) and deployment with z_hat only."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_kernels.agents.ppo import PpoConfig, make_ppo
from jax_kernels.rma.adaptation import AdaptConfig, make_adaptation


@pytest.fixture(scope="module")
def adaptation(pick_ycb_env):
    env = pick_ycb_env
    ppo_cfg = PpoConfig(num_envs=4, rollout_steps=2, num_minibatches=1, encoder=True, latent_size=8)
    actor, _, _, _, _ = make_ppo(env, ppo_cfg)
    # A freshly initialised base policy (PPO's init would also compile an env reset).
    dummy = jnp.zeros((1, env.spec.observation_size + env.spec.privileged_size))
    policy_params = jax.jit(actor.init)(jax.random.PRNGKey(0), dummy)
    cfg = AdaptConfig(num_envs=4, rollout_steps=8, learning_rate=3e-3, num_minibatches=2, update_epochs=2)
    adapter, init, train_iteration, evaluate = make_adaptation(env, actor, 8, cfg)
    # A jitted init: an eager one's uncommitted arrays made train_iteration compile twice.
    return policy_params, jax.jit(init), jax.jit(train_iteration), jax.jit(evaluate, static_argnums=3)


def test_adapter_learns_to_predict_the_frozen_encoder(adaptation):
    policy_params, init, train_iteration, _ = adaptation
    state = init(jax.random.PRNGKey(1), policy_params)
    losses = []
    for _ in range(8):
        state, metrics = train_iteration(state)
        losses.append(float(metrics["adaptation_loss"]))
    assert all(np.isfinite(losses))
    assert losses[-1] < 0.5 * losses[0], losses
    # The base policy and encoder stay frozen.
    same = jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), policy_params, state.policy_params)
    assert all(jax.tree.leaves(same))


def test_deployment_never_reads_the_privileged_vector(adaptation, pick_ycb_env):
    policy_params, init, _, evaluate = adaptation
    state = init(jax.random.PRNGKey(2), policy_params)
    # Poison the encoder: any path from the privileged vector to the actions would give NaN.
    poisoned = dict(policy_params)
    poisoned["params"] = dict(policy_params["params"])
    poisoned["params"]["encoder"] = jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), policy_params["params"]["encoder"])
    clean = evaluate(state.adapter_vars, policy_params, jax.random.PRNGKey(3), 4, 0.0, 1)
    deployed = evaluate(state.adapter_vars, poisoned, jax.random.PRNGKey(3), 4, 0.0, 1)
    for k in clean:
        assert np.all(np.isfinite(np.asarray(deployed[k], np.float64))), k
        np.testing.assert_array_equal(np.asarray(clean[k]), np.asarray(deployed[k]))
    # Asynchronous variant: z_hat refreshed every 10 steps; still finite episodes.
    slow = evaluate(state.adapter_vars, poisoned, jax.random.PRNGKey(3), 4, 0.0, 10)
    assert np.all(np.isfinite(np.asarray(slow["episode_return"])))
    assert np.all(np.asarray(slow["episode_length"]) == pick_ycb_env.episode_length)
