"""Bimanual RMA networks (report 4.3.5, FACTS section 5), flax.

- `EnvEncoder` mu(e, s): learned object and category embeddings (32 each) joined
  with the physical parameters and privileged state, a 3-layer 128 MLP with ELU and
  LayerNorm, then a linear map to z.
- `ProprioCNN` omega: a per-step 2-layer MLP (LayerNorm, ReLU) shared over the 50
  (x, a) history steps, then 1-D convolutions with kernels 9, 7, 5, 3 and strides
  2, 2, 1, 1 (VALID padding: 50 -> 21 -> 8 -> 4 -> 2 steps), flattened.
- `DepthCNN` psi: 3 conv layers (32, 64, 128) with BatchNorm, ReLU and 2x max-pool,
  then 2 FC layers; both wrist images go through it stacked along the batch axis.
- `Adapter` phi: merges omega's and (optionally) psi's features with a 2-layer ReLU
  MLP into z_hat.

The privileged vector layout the encoder reads is the tasks' `privileged`: entry 0
object id, entry 1 category id (ids as floats), the rest continuous.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp

from mjx_scenes.ycb import CATALOG, CATEGORIES

NUM_OBJECT_IDS = max(o.object_id for o in CATALOG) + 1
NUM_CATEGORY_IDS = max(CATEGORIES.values()) + 1


class EnvEncoder(nn.Module):
    latent_size: int = 8
    hidden: Sequence[int] = (128, 128, 128)
    embed_size: int = 32
    # False for tasks whose privileged vector has no object / category ids (all continuous).
    has_ids: bool = True

    @nn.compact
    def __call__(self, privileged):
        if self.has_ids:
            obj = privileged[..., 0].astype(jnp.int32)
            cat = privileged[..., 1].astype(jnp.int32)
            parts = [
                nn.Embed(NUM_OBJECT_IDS, self.embed_size, name="object_embedding")(obj),
                nn.Embed(NUM_CATEGORY_IDS, self.embed_size, name="category_embedding")(cat),
                privileged[..., 2:],
            ]
            x = jnp.concatenate(parts, axis=-1)
        else:
            x = privileged
        for width in self.hidden:
            x = nn.LayerNorm()(nn.elu(nn.Dense(width)(x)))
        return nn.Dense(self.latent_size)(x)


class ProprioCNN(nn.Module):
    """(..., T, x + a) history -> features; T = 50 gives 2 steps x channels after the convs."""

    step_hidden: Sequence[int] = (128, 64)
    channels: Sequence[int] = (64, 64, 64, 64)
    kernels: Sequence[int] = (9, 7, 5, 3)
    strides: Sequence[int] = (2, 2, 1, 1)

    @nn.compact
    def __call__(self, history):
        x = history
        for width in self.step_hidden:
            x = nn.relu(nn.LayerNorm()(nn.Dense(width)(x)))
        for c, k, s in zip(self.channels, self.kernels, self.strides):
            x = nn.relu(nn.Conv(c, (k,), strides=(s,), padding="VALID")(x))
        return x.reshape(x.shape[:-2] + (-1,))


class DepthCNN(nn.Module):
    """(B, D, D) depth images in [0, 1] -> (B, features)."""

    channels: Sequence[int] = (32, 64, 128)
    fc: Sequence[int] = (256, 64)

    @nn.compact
    def __call__(self, depth, train: bool = False):
        x = depth[..., None]
        for c in self.channels:
            x = nn.Conv(c, (3, 3), padding="SAME")(x)
            x = nn.BatchNorm(use_running_average=not train)(x)
            x = nn.max_pool(nn.relu(x), (2, 2), strides=(2, 2))
        x = x.reshape(x.shape[0], -1)
        x = nn.relu(nn.Dense(self.fc[0])(x))
        return nn.Dense(self.fc[1])(x)


class Adapter(nn.Module):
    """phi(omega(history), psi(depth)) -> z_hat. `depth` None: proprioception only."""

    latent_size: int = 8
    hidden: int = 256
    use_depth: bool = False

    @nn.compact
    def __call__(self, history, depth=None, train: bool = False):
        feats = [ProprioCNN(name="proprio")(history)]
        if self.use_depth:
            # (B, 2, D, D): both wrist cameras share psi, stacked along the batch axis.
            b = depth.shape[0]
            per_camera = DepthCNN(name="depth")(depth.reshape((-1,) + depth.shape[-2:]), train=train)
            feats.append(per_camera.reshape(b, -1))
        x = jnp.concatenate(feats, axis=-1)
        x = nn.relu(nn.Dense(self.hidden)(x))
        return nn.Dense(self.latent_size)(x)
