"""Encoder-conditioned actor and critic of the bimanual RMA base policy (report 4.1.1, Eq. 7).

Every network takes one input vector [x, g | e, s]: the task observation (obs_size
entries) followed by the privileged vector. The encoder mu maps the privileged part
to z; the policy pi sees [x, g, z]. Deployment swaps z for the adapter's z_hat
through `deterministic_action(obs, z)`, so no privileged input reaches the policy
there. `RmaActor`/`RmaCritic` serve PPO (Gaussian actor, value critic);
`RmaTanhActor`/`RmaTwinQ` serve the bi-RMA SAC (tanh Gaussian actor, twin Q
critics). Actor and critic each own an encoder, trained by their own loss.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp

from jax_kernels.agents.networks import Critic, GaussianActor
from jax_kernels.agents.sac_networks import LOG_STD_MAX, LOG_STD_MIN, TanhGaussianActor, TwinQ
from jax_kernels.rma.networks import EnvEncoder


def network_input(env_state, with_privileged: bool, final: bool = False):
    """What the base networks see: [x, g], plus the privileged [e, s] when an encoder reads
    it; `final`: of the state an episode ended in (for bootstrapping)."""
    obs = env_state.final_obs if final else env_state.obs
    if not with_privileged:
        return obs
    return jnp.concatenate([obs, env_state.final_privileged if final else env_state.privileged], axis=-1)


def z_hat_refresh_due(episode_step, refresh_every):
    """The asynchronous deployment's clock (report 4.1.5): z_hat is recomputed on episode
    steps 0, k, 2k, ... and held in between. One rule for the deployment evaluation and
    for fine-tuning, so that fine-tuning trains for what the evaluation measures."""
    return episode_step % refresh_every == 0


class _EncodedPolicy:
    """Shared by both RMA actors: split [x, g | e, s], encode z = mu(e, s), act on [x, g, z].

    Subclasses define `encoder` and `policy` in `setup`.
    """

    def __call__(self, inputs):
        obs, privileged = inputs[..., : self.obs_size], inputs[..., self.obs_size :]
        return self.policy_with_latent(obs, self.encode(privileged))

    def encode(self, privileged):
        return self.encoder(privileged)

    def policy_with_latent(self, obs, z):
        return self.policy(jnp.concatenate([obs, z], axis=-1))


class RmaActor(_EncodedPolicy, nn.Module):
    obs_size: int
    hidden: Sequence[int]
    action_size: int
    init_log_std: float | tuple[float, ...] = -0.5
    latent_size: int = 8
    has_ids: bool = True

    def setup(self):
        self.encoder = EnvEncoder(latent_size=self.latent_size, has_ids=self.has_ids)
        self.policy = GaussianActor(self.hidden, self.action_size, self.init_log_std)

    def deterministic_action(self, obs, z):
        return self.policy_with_latent(obs, z)[0]


class RmaCritic(nn.Module):
    obs_size: int
    hidden: Sequence[int]
    latent_size: int = 8
    has_ids: bool = True

    @nn.compact
    def __call__(self, inputs):
        obs, privileged = inputs[..., : self.obs_size], inputs[..., self.obs_size :]
        z = EnvEncoder(latent_size=self.latent_size, has_ids=self.has_ids, name="encoder")(privileged)
        return Critic(self.hidden, name="value")(jnp.concatenate([obs, z], axis=-1))


class RmaTanhActor(_EncodedPolicy, nn.Module):
    """SAC's tanh-squashed Gaussian actor on [x, g, mu(e, s)]: returns (mean, log_std) pre-squash."""

    obs_size: int
    hidden: Sequence[int]
    action_size: int
    latent_size: int = 8
    has_ids: bool = True
    log_std_min: float = LOG_STD_MIN
    log_std_max: float = LOG_STD_MAX

    def setup(self):
        self.encoder = EnvEncoder(latent_size=self.latent_size, has_ids=self.has_ids)
        self.policy = TanhGaussianActor(self.hidden, self.action_size, self.log_std_min, self.log_std_max)

    def deterministic_action(self, obs, z):
        return jnp.tanh(self.policy_with_latent(obs, z)[0])


class RmaTwinQ(nn.Module):
    """Twin Q critics on ([x, g, mu(e, s)], a) with one encoder shared by the critics: [num_critics, ...]."""

    obs_size: int
    hidden: Sequence[int]
    num_critics: int = 2
    layer_norm: bool = False
    latent_size: int = 8
    has_ids: bool = True

    @nn.compact
    def __call__(self, inputs, action):
        obs, privileged = inputs[..., : self.obs_size], inputs[..., self.obs_size :]
        z = EnvEncoder(latent_size=self.latent_size, has_ids=self.has_ids, name="encoder")(privileged)
        q = TwinQ(self.hidden, self.num_critics, self.layer_norm, name="q")
        return q(jnp.concatenate([obs, z], axis=-1), action)
