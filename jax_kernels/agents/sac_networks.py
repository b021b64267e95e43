"""flax networks of SAC: a tanh-squashed Gaussian actor and twin Q critics."""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0


class ReluMLP(nn.Module):
    """ReLU MLP (flax's default lecun-normal init), optional LayerNorm after each hidden Dense."""

    hidden: Sequence[int]
    out_size: int
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.Dense(width)(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x)
        return nn.Dense(self.out_size)(x)


class TanhGaussianActor(nn.Module):
    """Returns the pre-squash Gaussian's (mean, log_std); actions are tanh(mean + std * eps).

    log_std is squashed smoothly into [LOG_STD_MIN, LOG_STD_MAX] (a tanh rescale rather
    than a hard clip, so its gradient never vanishes at the bounds).
    """

    hidden: Sequence[int]
    action_size: int
    log_std_min: float = LOG_STD_MIN
    log_std_max: float = LOG_STD_MAX

    @nn.compact
    def __call__(self, obs):
        out = ReluMLP(self.hidden, 2 * self.action_size)(obs)
        mean, raw = jnp.split(out, 2, axis=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (jnp.tanh(raw) + 1.0)
        return mean, log_std


class QNetwork(nn.Module):
    hidden: Sequence[int]
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs, action):
        return ReluMLP(self.hidden, 1, self.layer_norm)(jnp.concatenate([obs, action], axis=-1))[..., 0]


class TwinQ(nn.Module):
    """`num_critics` independent Q networks evaluated in one vmapped call: output [num_critics, ...]."""

    hidden: Sequence[int]
    num_critics: int = 2
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs, action):
        ensemble = nn.vmap(
            QNetwork,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )
        return ensemble(self.hidden, self.layer_norm)(obs, action)
