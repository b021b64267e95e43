"""Encoder-conditioned actor and critic of the bimanual RMA base policy (report 4.1.1, Eq. 7).

Both take one input vector [x, g | e, s]: the task observation (obs_size entries)
followed by the privileged vector. The encoder mu maps the privileged part to z;
the policy pi sees [x, g, z]. Deployment swaps z for the adapter's z_hat through
`policy_with_latent`, so no privileged input reaches the policy there.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp

from jax_kernels.agents.networks import Critic, GaussianActor
from jax_kernels.rma.networks import EnvEncoder


class RmaActor(nn.Module):
    obs_size: int
    hidden: Sequence[int]
    action_size: int
    init_log_std: float = -0.5
    latent_size: int = 8
    has_ids: bool = True

    def setup(self):
        self.encoder = EnvEncoder(latent_size=self.latent_size, has_ids=self.has_ids)
        self.policy = GaussianActor(self.hidden, self.action_size, self.init_log_std)

    def __call__(self, inputs):
        obs, privileged = inputs[..., : self.obs_size], inputs[..., self.obs_size :]
        return self.policy_with_latent(obs, self.encode(privileged))

    def encode(self, privileged):
        return self.encoder(privileged)

    def policy_with_latent(self, obs, z):
        return self.policy(jnp.concatenate([obs, z], axis=-1))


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
