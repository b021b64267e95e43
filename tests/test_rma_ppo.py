"""RMA base policy (report Eq. 7): PPO trains the environment encoder with the policy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jax_kernels.agents.ppo import PpoConfig, make_ppo


def test_ppo_with_encoder_updates_the_encoder_and_sees_the_privileged_vector(pick_ycb_env):
    env = pick_ycb_env
    cfg = PpoConfig(num_envs=4, rollout_steps=4, num_minibatches=2, update_epochs=1, encoder=True, latent_size=8)
    actor, _, init, train_iteration, _ = make_ppo(env, cfg)
    state = jax.jit(init)(jax.random.PRNGKey(0))
    assert state.env_state.privileged.shape == (4, env.spec.privileged_size)
    new_state, metrics = jax.jit(train_iteration)(state)
    assert all(np.isfinite(float(v)) for v in metrics.values()), metrics
    before = state.actor_params["params"]["encoder"]
    after = new_state.actor_params["params"]["encoder"]
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), before, after)
    assert max(jax.tree.leaves(moved)) > 0, "PPO's gradient reaches the encoder"
    # The policy depends on the privileged part of its input, through z only.
    params = new_state.actor_params
    obs = new_state.env_state.obs[:1]
    priv = new_state.env_state.privileged[:1]
    mean, _ = actor.apply(params, jnp.concatenate([obs, priv], axis=-1))
    z = actor.apply(params, priv, method=actor.encode)
    mean_z, _ = actor.apply(params, obs, z, method=actor.policy_with_latent)
    np.testing.assert_allclose(np.asarray(mean), np.asarray(mean_z), rtol=1e-5, atol=1e-6)
    other = priv.at[0, 0].set((priv[0, 0] + 1) % 20)  # another object id
    mean_other, _ = actor.apply(params, jnp.concatenate([obs, other], axis=-1))
    assert not np.allclose(np.asarray(mean), np.asarray(mean_other))
