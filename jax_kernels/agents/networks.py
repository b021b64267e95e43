"""flax networks shared by the learners."""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp
import numpy as np


class MLP(nn.Module):
    """Tanh MLP with orthogonal init; `out_scale` sets the last layer's init gain."""

    hidden: Sequence[int]
    out_size: int
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.Dense(width, kernel_init=nn.initializers.orthogonal(np.sqrt(2.0)))(x)
            x = jnp.tanh(x)
        return nn.Dense(self.out_size, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


class GaussianActor(nn.Module):
    """Diagonal Gaussian policy: MLP mean, state-independent learned log-std.

    `init_log_std` is one value for every action or a tuple with one per action."""

    hidden: Sequence[int]
    action_size: int
    init_log_std: float | tuple[float, ...] = -0.5

    @nn.compact
    def __call__(self, obs):
        mean = MLP(self.hidden, self.action_size, out_scale=0.01 * np.sqrt(2.0))(obs)
        init = np.asarray(self.init_log_std, np.float32)
        if init.ndim and init.shape != (self.action_size,):
            raise ValueError(f"init_log_std has {init.size} entries for {self.action_size} actions")
        log_std = self.param("log_std", nn.initializers.constant(init), (self.action_size,))
        return mean, jnp.broadcast_to(log_std, mean.shape)


class Critic(nn.Module):
    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs):
        return MLP(self.hidden, 1, out_scale=1.0)(obs)[..., 0]
