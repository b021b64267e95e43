"""Query sampling for the preference teacher: which segment pairs of the replay buffer to ask
about (report 5.1.3). Returns slot indices, not data, so the caller can gather states,
ground-truth rewards (a scripted teacher) or render images (a VLM teacher) from them.

A segment is `L` consecutive steps of one env. SAC appends each iteration's
[steps, num_envs] transitions flattened step-major, so one env's successive steps sit
`stride = num_envs` slots apart in write order; this stays true across the ring's
wrap-around whatever the capacity, because a slot's successor in time is the slot
`stride` writes later: `(slot + stride) % capacity`, valid while that write happened.
Starts are therefore drawn by age (0 = newest write): a start of age `a >= (L-1) stride`
has its whole segment stored. With `done` given, a segment whose first L-1 steps end an
episode would straddle a reset and is rejected: `oversample` candidate starts are drawn
per segment and the first acceptable one kept (uniform over acceptable segments);
`valid` is False where none was. L = 1 gives single states (RL-VLM-F).

  uniform_queries        both segments of each pair uniform over the stored segments
  disagreement_queries   `candidate_factor` x as many uniform pairs, keep those whose
                         ensemble-predicted P[b > a] has the largest std over members
                         (BPref's disagreement; `score="return_diff"` ranks by the std of
                         R_b - R_a instead, which also counts pairs the ensemble agrees
                         are lopsided)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp


class Queries(NamedTuple):
    idx_a: jax.Array  # [M, L] int32 buffer slots of the first segment
    idx_b: jax.Array  # [M, L] int32 buffer slots of the second segment
    valid: jax.Array  # [M] bool: both segments are stored and inside one episode


def segment_slots(starts: jax.Array, length: int, stride: int, capacity: int) -> jax.Array:
    """[..., L] slots of the segments starting at `starts`."""
    steps = jnp.arange(length, dtype=jnp.int32) * stride
    return ((jnp.asarray(starts, jnp.int32)[..., None] + steps) % capacity).astype(jnp.int32)


def sample_segments(
    key: jax.Array,
    size: jax.Array,
    insert_pos: jax.Array,
    capacity: int,
    num: int,
    length: int = 1,
    stride: int = 1,
    done: jax.Array | None = None,
    oversample: int = 4,
    max_age: int | jax.Array | None = None,
):
    """`num` segments uniform over the stored ones (of the newest `max_age` writes if
    given): (slots [num, L] int32, valid [num] bool)."""
    if length < 1 or stride < 1 or oversample < 1:
        raise ValueError(f"length, stride and oversample must be >= 1, got {length}, {stride}, {oversample}")
    span = (length - 1) * stride
    avail = jnp.asarray(size, jnp.int32)
    if max_age is not None:
        avail = jnp.minimum(avail, jnp.asarray(max_age, jnp.int32))
    n_starts = avail - span  # ages span .. avail - 1
    age = span + jax.random.randint(key, (num, oversample), 0, jnp.maximum(n_starts, 1))
    start = (jnp.asarray(insert_pos, jnp.int32) - 1 - age) % capacity
    slots = segment_slots(start, length, stride, capacity)  # [num, O, L]
    ok = jnp.broadcast_to(n_starts > 0, (num, oversample))
    if done is not None and length > 1:
        ok = ok & ~jnp.any(done[slots[..., :-1]] > 0.5, axis=-1)
    choice = jnp.argmax(ok, axis=1)  # first acceptable candidate (0 when none)
    slots = jnp.take_along_axis(slots, choice[:, None, None], axis=1)[:, 0]
    return slots, jnp.any(ok, axis=1)


def uniform_queries(
    key: jax.Array,
    buffer,
    num_queries: int,
    length: int = 1,
    stride: int = 1,
    within_episode: bool = True,
    oversample: int = 4,
    max_age: int | jax.Array | None = None,
) -> Queries:
    """Uniform pairs from a `replay.ReplayBuffer` (its size, insert_pos, capacity and,
    with `within_episode`, `data.done`). Jit with the ints and flags static."""
    done = buffer.data.done if within_episode else None
    k_a, k_b = jax.random.split(key)
    geo = (buffer.size, buffer.insert_pos, buffer.capacity, num_queries, length, stride, done, oversample, max_age)
    idx_a, ok_a = sample_segments(k_a, *geo)
    idx_b, ok_b = sample_segments(k_b, *geo)
    return Queries(idx_a, idx_b, ok_a & ok_b)


def disagreement_scores(returns_a: jax.Array, returns_b: jax.Array, score: str = "probability") -> jax.Array:
    """[C] disagreement of member returns [M, C]: std over members of sigmoid(R_b - R_a)
    ("probability") or of R_b - R_a ("return_diff")."""
    diff = returns_b - returns_a
    if score == "probability":
        return jnp.std(jax.nn.sigmoid(diff), axis=0)
    if score == "return_diff":
        return jnp.std(diff, axis=0)
    raise ValueError(f"unknown disagreement score {score!r}")


def disagreement_queries(
    key: jax.Array,
    buffer,
    points: jax.Array,
    member_returns: Callable,
    num_queries: int,
    length: int = 1,
    stride: int = 1,
    candidate_factor: int = 10,
    score: str = "probability",
    within_episode: bool = True,
    oversample: int = 4,
    max_age: int | jax.Array | None = None,
):
    """The `num_queries` most disputed of `candidate_factor * num_queries` uniform pairs.

    `points` [capacity, D] are the states the reward model scores (the field `reward_fn`
    reads, e.g. `buffer.data.next_obs`); `member_returns(seg [C, L, D]) -> [M, C]`, e.g.
    `lambda s: model.segment_returns(params, s)`. The candidates are exactly
    `uniform_queries(key, buffer, candidate_factor * num_queries, ...)`. Invalid
    candidates rank last. Returns (Queries, their scores [num_queries], descending).
    """
    cand = uniform_queries(
        key, buffer, candidate_factor * num_queries, length, stride, within_episode, oversample, max_age
    )
    scores = disagreement_scores(member_returns(points[cand.idx_a]), member_returns(points[cand.idx_b]), score)
    scores = jnp.where(cand.valid, scores, -jnp.inf)
    top, pick = jax.lax.top_k(scores, num_queries)
    return Queries(cand.idx_a[pick], cand.idx_b[pick], cand.valid[pick]), top


def gather_segments(points: jax.Array, idx: jax.Array) -> jax.Array:
    """[M, L, ...] data of the slots `idx` [M, L] (states, rewards, images)."""
    return points[idx]
