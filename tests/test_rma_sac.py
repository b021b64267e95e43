"""bi-RMA SAC (report 5.1.5): SAC's actor and critics condition on z = mu(e, s).
(The adapter over the SAC actor runs end to end in test_bigrasp_e2e.)"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jax_kernels.agents.sac import SacConfig, make_sac


def _max_change(before, after) -> float:
    return max(jax.tree.leaves(jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), before, after)))


def test_sac_with_encoder_trains_both_encoders_and_stores_joint_inputs(pick_ycb_env):
    env = pick_ycb_env
    obs_size, priv_size = env.spec.observation_size, env.spec.privileged_size
    cfg = SacConfig(
        num_envs=4,
        steps_per_iteration=2,
        buffer_size=64,
        batch_size=8,
        learning_starts=8,
        updates_per_iteration=2,
        hidden_sizes=(32, 32),
        encoder=True,
        latent_size=8,
    )
    actor, critic, init, train_iteration, _ = make_sac(env, cfg)
    step = jax.jit(train_iteration)
    state = jax.jit(init)(jax.random.PRNGKey(0))
    start = state
    for _ in range(2):
        state, metrics = step(state)
    assert float(metrics["updates_applied"]) == 2.0
    assert all(np.isfinite(float(v)) for v in metrics.values()), metrics
    # The buffer stores the joint input [x, g | e, s]; its privileged part is the env's.
    assert state.buffer.data.obs.shape[-1] == obs_size + priv_size
    stored = np.asarray(state.buffer.data.obs[: int(state.buffer.size)])
    assert np.all(stored[:, obs_size] == np.round(stored[:, obs_size])), "entry 0 of e is the object id"
    assert _max_change(start.actor_params["params"]["encoder"], state.actor_params["params"]["encoder"]) > 0
    assert _max_change(start.critic_params["params"]["encoder"], state.critic_params["params"]["encoder"]) > 0

    # The deterministic deployment action is tanh(mean) of pi(x, z, g).
    obs, priv = state.env_state.obs[:2], state.env_state.privileged[:2]
    mean, _ = actor.apply(state.actor_params, jnp.concatenate([obs, priv], axis=-1))
    z = actor.apply(state.actor_params, priv, method=actor.encode)
    action = actor.apply(state.actor_params, obs, z, method=actor.deterministic_action)
    np.testing.assert_allclose(np.asarray(action), np.tanh(np.asarray(mean)), rtol=1e-5, atol=1e-6)
