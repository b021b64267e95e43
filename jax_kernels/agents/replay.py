"""Device-resident ring replay buffer with static shapes (jit- and donation-friendly).

The buffer is a flax struct of arrays: `data` is any pytree whose leaves carry a
leading `capacity` axis (SAC stores a `Transition`; a later feature adds fields to
its own transition class and nothing here changes). `insert_pos` is the next
write slot and `size` the number of filled slots (capped at `capacity`). Slots are
written in order from 0, so the filled part is always `[0, size)`; once full, a
write overwrites the oldest entries.

  init(capacity, example_transition) -> ReplayBuffer   # example: one transition, no batch axis
  add_batch(buffer, transitions) -> ReplayBuffer       # leading batch axis, wraps around
  sample(buffer, key, batch_size) -> transitions       # uniform over the filled part
  relabel(buffer, reward_fn, chunk_size) -> ReplayBuffer  # recompute every stored reward

All are pure and trace under `jit`; none syncs with the host.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """One stored step. `next_obs` is the observation the step reached before any
    auto-reset (the env's `final_obs`); `terminated` cuts bootstrapping, `done`
    (time limit or terminal) only marks an episode boundary."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    done: jax.Array
    terminated: jax.Array
    # The env's own reward when `reward` is a learned one (None otherwise): the ground
    # truth a scripted teacher judges and learned-vs-true reward metrics compare with.
    env_reward: Any = None
    # Whatever the learner keeps per transition besides (a render snapshot of the state
    # the transition starts from, for preference queries that show images); None: nothing.
    extra: Any = None


@struct.dataclass
class ReplayBuffer:
    data: Any
    insert_pos: jax.Array  # int32 scalar: next slot written
    size: jax.Array  # int32 scalar: filled slots, <= capacity
    capacity: int = struct.field(pytree_node=False)


def init(capacity: int, example_transition) -> ReplayBuffer:
    """Zero-filled buffer of `capacity` slots shaped like `example_transition` (no batch axis)."""
    if capacity < 1:
        raise ValueError(f"replay capacity must be >= 1, got {capacity}")
    data = jax.tree.map(
        lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example_transition
    )
    return ReplayBuffer(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), capacity)


def _batch_size(tree) -> int:
    sizes = {x.shape[0] for x in jax.tree.leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"transition leaves disagree on the batch size: {sorted(sizes)}")
    return sizes.pop()


def add_batch(buffer: ReplayBuffer, transitions) -> ReplayBuffer:
    """Append a batch (leading axis n) as if written one by one in order.

    Slots `(insert_pos + i) % capacity`; a batch larger than the buffer keeps only its
    last `capacity` entries (the ones sequential writes would leave), so the scatter
    indices are always unique.
    """
    cap = buffer.capacity
    n = _batch_size(transitions)
    start = buffer.insert_pos
    if n > cap:
        skip = n - cap
        transitions = jax.tree.map(lambda x: x[skip:], transitions)
        start = (start + skip) % cap
        n_write = cap
    else:
        n_write = n
    idx = (start + jnp.arange(n_write, dtype=jnp.int32)) % cap
    data = jax.tree.map(
        lambda buf, x: buf.at[idx].set(x.astype(buf.dtype), unique_indices=True), buffer.data, transitions
    )
    insert_pos = ((buffer.insert_pos + n) % cap).astype(jnp.int32)
    size = jnp.minimum(buffer.size + n, cap).astype(jnp.int32)
    return buffer.replace(data=data, insert_pos=insert_pos, size=size)


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int):
    """`batch_size` entries drawn uniformly (with replacement) from the filled slots.

    On an empty buffer it returns slot 0 (zeros); callers gate updates on `size`.
    """
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda x: x[idx], buffer.data)


def relabel(buffer: ReplayBuffer, reward_fn: Callable, chunk_size: int) -> ReplayBuffer:
    """Recompute `reward` of every stored entry: `reward_fn(obs, action, next_obs) -> [n]`.

    Covers all `size` filled slots (wrapped ones included: the filled part is `[0, size)`
    whatever `insert_pos` is), in chunks of `chunk_size` rows so the memory reward_fn
    needs stays bounded; the number of chunks run is `ceil(size / chunk_size)`. The last
    chunk is shifted back to end at the buffer end when it would overrun (recomputing a
    few rows twice, same values); unfilled slots keep their reward. `reward_fn` must work
    on batched arrays with a leading axis. Call it under `jit` (a closure made inside the
    jitted function may capture the reward model's parameters as traced arguments).
    """
    cap = buffer.capacity
    chunk = int(min(chunk_size, cap))
    if chunk < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    data = buffer.data
    n_chunks = (buffer.size + chunk - 1) // chunk
    rows = jnp.arange(chunk, dtype=jnp.int32)

    def body(i, reward):
        start = jnp.minimum(i * chunk, cap - chunk)
        take = lambda x: jax.lax.dynamic_slice_in_dim(x, start, chunk, axis=0)
        new = reward_fn(take(data.obs), take(data.action), take(data.next_obs)).astype(reward.dtype)
        old = jax.lax.dynamic_slice_in_dim(reward, start, chunk, axis=0)
        new = jnp.where(start + rows < buffer.size, jnp.reshape(new, old.shape), old)
        return jax.lax.dynamic_update_slice_in_dim(reward, new, start, axis=0)

    reward = jax.lax.fori_loop(0, n_chunks, body, data.reward)
    return buffer.replace(data=data.replace(reward=reward))
