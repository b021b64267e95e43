"""Algorithm 1's ramp, per-episode observation noise and the disturbance force."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_kernels.envs.randomization import Randomization, disturbance_step, sample_obs_noise


def test_ramp_factor_is_exact_linear_schedule():
    rand = Randomization(enabled=True, start_step=1000, end_step=3000)
    assert float(rand.beta(0)) == 0.0
    assert float(rand.beta(1000)) == 0.0  # not start / end (the earlier reference code's bug)
    assert float(rand.beta(2000)) == pytest.approx(0.5)
    assert float(rand.beta(3000)) == 1.0
    assert float(rand.beta(10**9)) == 1.0
    assert float(Randomization(enabled=False).beta(10**9)) == 0.0


def test_observation_noise_scales_with_beta():
    keys = jax.random.split(jax.random.PRNGKey(0), 500)
    for beta in (0.0, 0.5, 1.0):
        noise = np.asarray(jax.vmap(lambda k: sample_obs_noise(k, beta, 18, 0.005))(keys))
        assert np.abs(noise).max() <= 0.005 * beta + 1e-9
        if beta:
            assert np.abs(noise).max() > 0.9 * 0.005 * beta


def test_disturbance_decays_pushes_and_stops_when_not_grasped():
    rand = Randomization(enabled=True, disturbance_probability=0.0)
    force = jnp.array([1.0, -2.0, 0.5])
    decayed = disturbance_step(jax.random.PRNGKey(0), force, 1.0, 0.3, jnp.array(True), rand)
    np.testing.assert_allclose(np.asarray(decayed), np.asarray(force) * 0.8, rtol=1e-6)
    off = disturbance_step(jax.random.PRNGKey(0), force, 1.0, 0.3, jnp.array(False), rand)
    assert np.all(np.asarray(off) == 0.0)
    always = Randomization(enabled=True, disturbance_probability=1.0, disturbance_force=2.0)
    keys = jax.random.split(jax.random.PRNGKey(1), 500)
    pushes = jax.vmap(lambda k: disturbance_step(k, jnp.zeros(3), 0.5, 0.3, jnp.array(True), always))(keys)
    norms = np.linalg.norm(np.asarray(pushes), axis=1)
    assert norms.max() <= 0.3 * 0.5 * 2.0 + 1e-6 and norms.max() > 0.25


def test_env_observes_noisy_positions_only_when_ramped(pick_ycb_env):
    from jax_kernels.envs import make_env

    env = make_env("two_robot_pick_ycb", randomization=dict(enabled=True))
    for beta, expect_noise in ((0.0, False), (1.0, True)):
        state = env.reset(jax.random.PRNGKey(3), beta)
        clean = env.observe(state.data, state.task)
        diff = np.abs(np.asarray(state.obs - clean))
        assert (diff.max() > 0) == expect_noise
        # Joint positions and object-minus-TCP vectors move by at most the noise bound per
        # component, the goal in the object frame by at most its norm; nothing else moves.
        assert diff[:18].max() <= 0.005 + 1e-6 and diff[50:56].max() <= 0.005 + 1e-6
        assert np.linalg.norm(diff[65:68]) <= np.sqrt(3) * 0.005 + 1e-6
        assert np.all(diff[18:50] == 0) and np.all(diff[56:65] == 0)
    # Full ramp: object parameters drawn from the full ranges.
    draws = jax.vmap(lambda k: env.reset(k, 1.0).task.obj)(jax.random.split(jax.random.PRNGKey(4), 200))
    assert float(draws.density.max()) > 3.0 and float(draws.scale.min()) < 0.8
