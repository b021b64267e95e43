"""State-entropy intrinsic reward for PEBBLE's unsupervised pretraining (report Eq. 13-14).

  r_int(s) = log ||s - s^k||,  s^k the k-th nearest neighbour of s among replay states,
  reward   = r_int / running std(r_int)

Everything runs on the device with static shapes: the reference points are a
capacity-`N` array of which only the first `size` rows (a traced int32, the replay
buffer's filled part `[0, size)`) count, scanned in chunks of `chunk_size` rows while
a running top-k of the smallest squared distances is kept per query. Memory is
O(B * chunk_size), never O(B * N), so a million-state buffer is fine.

Self-exclusion (a query that is itself a buffer entry has a zero distance to itself,
which must not count as a neighbour):
  exclude_self=False                      the k-th smallest distance over all points;
  exclude_self=True, query_indices=None   the (k+1)-th smallest: drops exactly one zero
                                          (PEBBLE's `kthvalue(k + 1)`); only right when
                                          every query really is one of the points;
  exclude_self=True, query_indices=[B]    the point at the query's own index is masked out,
                                          then the k-th smallest: exact even when the
                                          buffer holds duplicates of the query.

How the reward reaches SAC (PEBBLE computes it in the update, on each sampled minibatch
against the whole buffer, normalised by a running std updated with that minibatch):
  * `intrinsic_reward(stats, queries, points, size, ...)` is exactly that, for an SAC
    update that calls it on `batch.next_obs` against `buffer.data.next_obs`
    (`exclude_self=True`: the minibatch is drawn from the buffer).
  * `make_knn_reward_fn(...)` fits SAC's existing collection-time hook
    `reward_fn(obs, action, next_obs, reward_params)`: the reward of a freshly collected
    transition is the log-distance of its `next_obs` to the k-th neighbour among the
    states stored before this iteration (not in the buffer yet, so no self to exclude),
    divided by the std in `KnnRewardParams.stats`. `refresh_knn_params` (jit it, call it
    before each `train_iteration`) snapshots the buffer's states into the params and
    folds the log-distances of a random buffer minibatch (self excluded by index) into
    the running stats, so the normaliser tracks the buffer as in PEBBLE. Stored rewards
    are then those of the buffer at collection time; they are replaced anyway when the
    learned reward relabels the buffer after pretraining.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct

# -- running mean / std -----------------------------------------------------------------------


@struct.dataclass
class RunningStats:
    """Mean and sum of squared deviations (Welford) over everything seen; `count` float32.

    Feature shape is that of `mean`; `update` takes batches with one extra leading axis.
    """

    count: jax.Array
    mean: jax.Array
    m2: jax.Array


def init_stats(shape: tuple = ()) -> RunningStats:
    """Empty stats: `normalize` is the identity until the first `update`."""
    zeros = jnp.zeros(shape, jnp.float32)
    return RunningStats(count=jnp.zeros((), jnp.float32), mean=zeros, m2=zeros)


def update(stats: RunningStats, x: jax.Array, mask: jax.Array | None = None) -> RunningStats:
    """Merge a batch `x` [B, *shape] (rows with mask 0 ignored) into the stats.

    Chan et al.'s parallel merge of (count, mean, M2): exact for any batch sizes and
    stable in float32, unlike accumulating sums of squares.
    """
    x = jnp.asarray(x, jnp.float32)
    w = jnp.ones(x.shape[:1], jnp.float32) if mask is None else jnp.asarray(mask, jnp.float32)
    n_b = jnp.sum(w)
    w = w.reshape(w.shape + (1,) * (x.ndim - 1))
    safe_b = jnp.maximum(n_b, 1.0)
    mean_b = jnp.sum(w * x, axis=0) / safe_b
    m2_b = jnp.sum(w * (x - mean_b) ** 2, axis=0)
    n = stats.count + n_b
    safe = jnp.maximum(n, 1.0)
    delta = mean_b - stats.mean
    mean = stats.mean + delta * (n_b / safe)
    m2 = stats.m2 + m2_b + delta**2 * (stats.count * n_b / safe)
    return RunningStats(count=n, mean=mean, m2=m2)


def variance(stats: RunningStats) -> jax.Array:
    """Population variance (ddof 0); 1 while nothing was seen."""
    return jnp.where(stats.count > 0, stats.m2 / jnp.maximum(stats.count, 1.0), 1.0)


def std(stats: RunningStats, eps: float = 1e-6) -> jax.Array:
    """Population std, floored at `eps` so a constant signal does not divide by zero."""
    return jnp.maximum(jnp.sqrt(variance(stats)), eps)


def normalize(stats: RunningStats, x: jax.Array, center: bool = True, eps: float = 1e-6) -> jax.Array:
    """(x - mean) / std, or x / std with `center=False` (report Eq. 14 scales only)."""
    if center:
        x = x - jnp.where(stats.count > 0, stats.mean, 0.0)
    return x / std(stats, eps)


# -- chunked scans over a partially filled buffer -----------------------------------------------


def scan_chunks(points: jax.Array, size: jax.Array, chunk_size: int, fn: Callable, init):
    """Fold `fn(carry, rows [C, ...], index [C], valid [C]) -> carry` over `points[:size]`.

    Runs `ceil(size / C)` chunks (a traced trip count: an empty buffer costs nothing).
    A last chunk that would overrun the static capacity is shifted back to end at it;
    rows seen by an earlier chunk are then marked invalid, so every filled row is
    visited exactly once and `fn` must only respect `valid`.
    """
    cap = points.shape[0]
    chunk = int(min(chunk_size, cap))
    if chunk < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    size = jnp.asarray(size, jnp.int32)
    n_chunks = (jnp.clip(size, 0, cap) + chunk - 1) // chunk
    offs = jnp.arange(chunk, dtype=jnp.int32)

    def body(i, carry):
        first = i * chunk
        start = jnp.minimum(first, cap - chunk)
        rows = jax.lax.dynamic_slice_in_dim(points, start, chunk, axis=0)
        index = start + offs
        valid = (index >= first) & (index < size)
        return fn(carry, rows, index, valid)

    return jax.lax.fori_loop(0, n_chunks, body, init)


# -- k nearest neighbours ---------------------------------------------------------------------------


def knn_distance(
    queries: jax.Array,
    points: jax.Array,
    size: jax.Array,
    k: int = 5,
    chunk_size: int = 4096,
    exclude_self: bool = False,
    query_indices: jax.Array | None = None,
) -> jax.Array:
    """Euclidean distance [B] from each query [B, D] to its k-th nearest valid point.

    Squared distances are the fused sum of squared differences, not the
    |q|^2 + |p|^2 - 2 q.p matmul form: that one cancels catastrophically in float32
    (and in TF32 on GPUs) for neighbours much closer than the states' norms, which is
    exactly the regime that decides the reward. +inf where fewer than the needed
    neighbours exist (size < k, or < k + 1 when the self is dropped by rank).
    See the module docstring for `exclude_self` / `query_indices`.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if query_indices is not None and not exclude_self:
        raise ValueError("query_indices only make sense with exclude_self=True")
    by_rank = exclude_self and query_indices is None
    keep = k + 1 if by_rank else k
    queries = jnp.asarray(queries, jnp.float32)
    b = queries.shape[0]
    qi = None if query_indices is None else jnp.asarray(query_indices, jnp.int32)

    def fn(best, rows, index, valid):
        d2 = jnp.sum((queries[:, None, :] - rows[None, :, :].astype(jnp.float32)) ** 2, axis=-1)
        ok = valid[None, :]
        if qi is not None:
            ok = ok & (index[None, :] != qi[:, None])
        d2 = jnp.where(ok, d2, jnp.inf)
        # The `keep` smallest of (running best, this chunk); top_k takes the largest.
        neg, _ = jax.lax.top_k(-jnp.concatenate([best, d2], axis=1), keep)
        return -neg

    best = scan_chunks(points, size, chunk_size, fn, jnp.full((b, keep), jnp.inf, jnp.float32))
    return jnp.sqrt(best[:, keep - 1])


def knn_log_distance(
    queries: jax.Array,
    points: jax.Array,
    size: jax.Array,
    k: int = 5,
    chunk_size: int = 4096,
    exclude_self: bool = False,
    query_indices: jax.Array | None = None,
    eps: float = 1e-6,
) -> jax.Array:
    """Report Eq. 14 before normalisation: log(d_k + eps) [B]; +inf where d_k is.

    `eps` keeps exact duplicates (identical reset states) at a finite, very negative
    reward instead of -inf.
    """
    d = knn_distance(queries, points, size, k, chunk_size, exclude_self, query_indices)
    return jnp.log(d + eps)


def intrinsic_reward(
    stats: RunningStats,
    queries: jax.Array,
    points: jax.Array,
    size: jax.Array,
    k: int = 5,
    chunk_size: int = 4096,
    exclude_self: bool = True,
    query_indices: jax.Array | None = None,
):
    """PEBBLE's minibatch form: (r_int / running std, updated stats, raw r_int).

    The stats are updated with this batch first, then used (as PEBBLE does). Non-finite
    log-distances (too few points yet) are left out of the stats and give reward 0.
    """
    raw = knn_log_distance(queries, points, size, k, chunk_size, exclude_self, query_indices)
    finite = jnp.isfinite(raw)
    stats = update(stats, jnp.where(finite, raw, 0.0), finite)
    reward = jnp.where(finite, normalize(stats, jnp.where(finite, raw, 0.0), center=False), 0.0)
    return reward, stats, raw


# -- SAC's reward_fn hook ---------------------------------------------------------------------------


@struct.dataclass
class KnnRewardParams:
    """`reward_params` of the collection-time kNN reward: a snapshot of the buffer's
    states (capacity static, `size` traced) and the running stats of r_int."""

    points: jax.Array
    size: jax.Array
    stats: RunningStats


def init_knn_params(capacity: int, obs_size: int) -> KnnRewardParams:
    """Empty snapshot; `capacity` must be the replay buffer's, so refreshing keeps SacState's shapes."""
    return KnnRewardParams(
        points=jnp.zeros((capacity, obs_size), jnp.float32), size=jnp.zeros((), jnp.int32), stats=init_stats()
    )


def refresh_knn_params(
    key: jax.Array,
    params: KnnRewardParams,
    points: jax.Array,
    size: jax.Array,
    k: int = 5,
    chunk_size: int = 4096,
    sample_size: int = 1024,
) -> KnnRewardParams:
    """Snapshot `points` (copied: the params must not alias the donated replay buffer)
    and fold the log-distances of `sample_size` uniformly drawn stored states (self
    excluded by index) into the stats. Jit with k, chunk_size, sample_size static."""
    size = jnp.asarray(size, jnp.int32)
    idx = jax.random.randint(key, (sample_size,), 0, jnp.maximum(size, 1))
    raw = knn_log_distance(points[idx], points, size, k, chunk_size, exclude_self=True, query_indices=idx)
    finite = jnp.isfinite(raw) & (size > 0)
    stats = update(params.stats, jnp.where(finite, raw, 0.0), finite)
    return KnnRewardParams(points=jnp.copy(points).astype(params.points.dtype), size=size, stats=stats)


def make_knn_reward_fn(k: int = 5, chunk_size: int = 4096) -> Callable:
    """reward_fn(obs, action, next_obs, params: KnnRewardParams) -> [B] for `make_sac`.

    Scores `next_obs` (the state the transition reached) against the snapshot, which
    does not contain it: k-th neighbour, nothing excluded. 0 while the snapshot holds
    fewer than k states.
    """

    def reward_fn(obs, action, next_obs, params: KnnRewardParams):
        raw = knn_log_distance(next_obs, params.points, params.size, k, chunk_size)
        finite = jnp.isfinite(raw)
        return jnp.where(finite, normalize(params.stats, jnp.where(finite, raw, 0.0), center=False), 0.0)

    return reward_fn
