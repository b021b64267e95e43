"""PEBBLE's learned reward: an ensemble of state-reward MLPs fitted to preferences with the
Bradley-Terry model (report Eq. 10-11), and a device-resident preference buffer.

  P[sigma_b > sigma_a] = sigmoid(R_b - R_a),  R = sum_t r_psi(x_t) over the segment
  loss = sum over members of the mean cross-entropy to the target
         t = 0 (label 0: first preferred), 1 (label 1: second preferred),
             0.5 (label -1: scripted "equal", BPref's soft target)

Dropped queries (BPref's skips, a VLM's unusable or "no preference" answers) never enter
the buffer: `add_preferences(..., keep=mask)` writes only rows with keep set, so the
caller decides what -1 means: keep it for a scripted equal label (0.5 target) or mask it
out for a VLM's -1 (RL-VLM-F discards those). `bradley_terry_loss` also takes a mask.

Each member draws its own minibatches (`train_step`: independent uniform draws with
replacement; `train_epoch`: an independent permutation of the stored pairs per member,
as BPref), so the members differ by data order and initialisation.

The reward SAC sees is the ensemble mean of per-member standardised rewards (report
5.1.1). The per-member mean/std are fitted by `fit_norm` over the states in the replay
buffer after each reward update, right before relabelling, and then kept fixed until
the next update: relabelled and freshly collected transitions share one scale, which
running statistics over recent predictions would not give (they drift between relabels).
Each standardised member reward is clipped to +-REWARD_CLIP: the MLP is unbounded, and
states SAC reaches beyond the buffer can score hundreds of buffer stds. Unclipped, a
GPU Push Box run's learned reward mean went 0 -> 17 -> 2136 in three iterations and the
critics diverged to NaN (a reward-hacking loop).

`make_reward_model(obs_size, cfg)` returns pure functions; the networks see the
observation only (RL-VLM-F labels single states, L = 1), so segments are
[batch, L, obs_size].
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from jax_kernels.preference.knn import (
    RunningStats,
    init_stats,
    normalize,
    scan_chunks,
    std,
    update,
)


# Bound of each member's standardised reward (in buffer stds).
REWARD_CLIP = 5.0


@dataclass(frozen=True)
class RewardModelConfig:
    num_members: int = 3
    hidden_sizes: tuple = (128, 128, 128)
    learning_rate: float = 3e-4
    batch_size: int = 40
    # PEBBLE bounds r_psi with a tanh output; off by default (report: "3-layer 128 tanh MLP").
    tanh_output: bool = False
    # SAC transitions are scored on next_obs (the state they reached), else on obs.
    score_next_obs: bool = True


# -- networks ------------------------------------------------------------------------------------


class RewardNet(nn.Module):
    """r_psi(x): tanh MLP, one scalar per observation (any leading axes)."""

    hidden: Sequence[int]
    tanh_output: bool = False

    @nn.compact
    def __call__(self, obs):
        x = obs
        for width in self.hidden:
            x = jnp.tanh(nn.Dense(width)(x))
        r = nn.Dense(1)(x)[..., 0]
        return jnp.tanh(r) if self.tanh_output else r


class RewardEnsemble(nn.Module):
    """`num_members` RewardNets in one vmapped call: output [num_members, ...].

    `shared_input=True`: every member sees the same obs [..., D]; False: obs is
    [num_members, ..., D], one slice per member (its own training batch). The member
    module is named explicitly, so both variants share one parameter tree.
    """

    hidden: Sequence[int]
    num_members: int = 3
    tanh_output: bool = False
    shared_input: bool = True

    @nn.compact
    def __call__(self, obs):
        ensemble = nn.vmap(
            RewardNet,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None if self.shared_input else 0,
            out_axes=0,
            axis_size=self.num_members,
        )
        return ensemble(self.hidden, self.tanh_output, name="members")(obs)


# -- Bradley-Terry ---------------------------------------------------------------------------------


def preference_targets(labels: jax.Array) -> jax.Array:
    """P(second segment preferred) implied by a label: 0 -> 0, 1 -> 1, -1 -> 0.5."""
    labels = jnp.asarray(labels)
    return jnp.where(labels == 1, 1.0, jnp.where(labels == 0, 0.0, 0.5)).astype(jnp.float32)


def valid_labels(labels: jax.Array) -> jax.Array:
    return (labels == 0) | (labels == 1) | (labels == -1)


def preference_probability(returns_a: jax.Array, returns_b: jax.Array) -> jax.Array:
    """Eq. 10: P[sigma_b > sigma_a] = exp R_b / (exp R_a + exp R_b)."""
    return jax.nn.sigmoid(returns_b - returns_a)


def bradley_terry_loss(returns_a, returns_b, labels, mask=None) -> jax.Array:
    """Eq. 11 with soft targets: sum over members of the masked mean cross-entropy.

    `returns_*` are [M, B] (or [B]); labels and mask broadcast to them. With logit
    z = R_b - R_a the two-way cross-entropy is softplus(z) - t z (stable for any z).
    Rows with mask 0 or a label outside {-1, 0, 1} do not count.
    """
    z = returns_b - returns_a
    t = preference_targets(labels)
    w = valid_labels(labels).astype(jnp.float32)
    if mask is not None:
        w = w * jnp.asarray(mask, jnp.float32)
    w = jnp.broadcast_to(w, z.shape)
    ce = jax.nn.softplus(z) - t * z
    per_member = jnp.sum(w * ce, axis=-1) / jnp.maximum(jnp.sum(w, axis=-1), 1.0)
    return jnp.sum(per_member)


def _correct(diff, labels, mask=None):
    """(correct count, counted) over hard labels only; `diff` = R_b - R_a, ties wrong."""
    hard = (labels == 0) | (labels == 1)
    w = hard if mask is None else hard & (jnp.asarray(mask) > 0)
    w = jnp.broadcast_to(w, diff.shape).astype(jnp.float32)
    pred = (diff > 0).astype(jnp.int32)
    right = (pred == labels).astype(jnp.float32)
    return jnp.sum(w * right, axis=-1), jnp.sum(w, axis=-1)


# -- preference buffer -------------------------------------------------------------------------------


@struct.dataclass
class PreferenceBuffer:
    """Ring buffer of labelled segment pairs; the filled part is `[0, count)`."""

    seg_a: jax.Array  # [capacity, L, D]
    seg_b: jax.Array  # [capacity, L, D]
    label: jax.Array  # [capacity] int32 in {-1, 0, 1}
    insert_pos: jax.Array
    count: jax.Array
    capacity: int = struct.field(pytree_node=False)


def init_preferences(capacity: int, segment_length: int, obs_size: int) -> PreferenceBuffer:
    if capacity < 1:
        raise ValueError(f"preference capacity must be >= 1, got {capacity}")
    seg = jnp.zeros((capacity, segment_length, obs_size), jnp.float32)
    zero = jnp.zeros((), jnp.int32)
    return PreferenceBuffer(seg, seg, jnp.zeros((capacity,), jnp.int32), zero, zero, capacity)


def add_preferences(pbuf: PreferenceBuffer, seg_a, seg_b, labels, keep=None) -> PreferenceBuffer:
    """Append the rows with `keep` set (and a label in {-1, 0, 1}) in order; the others
    are dropped, not stored. Kept rows are compacted by a prefix sum and the rest
    scattered out of range (mode='drop'), so shapes stay static. Overwrites the oldest
    pairs once full; a batch bigger than the buffer keeps its last `capacity` kept rows.
    """
    cap = pbuf.capacity
    labels = jnp.asarray(labels, jnp.int32)
    ok = valid_labels(labels)
    if keep is not None:
        ok = ok & (jnp.asarray(keep) > 0)
    rank = jnp.cumsum(ok.astype(jnp.int32)) - 1
    n_new = jnp.sum(ok.astype(jnp.int32))
    # Of more than `cap` kept rows only the last `cap` survive sequential writes.
    ok = ok & (rank >= n_new - cap)
    slot = jnp.where(ok, (pbuf.insert_pos + rank) % cap, cap)

    def put(buf, x):
        return buf.at[slot].set(jnp.asarray(x, buf.dtype), mode="drop")

    return pbuf.replace(
        seg_a=put(pbuf.seg_a, seg_a),
        seg_b=put(pbuf.seg_b, seg_b),
        label=put(pbuf.label, labels),
        insert_pos=((pbuf.insert_pos + n_new) % cap).astype(jnp.int32),
        count=jnp.minimum(pbuf.count + n_new, cap).astype(jnp.int32),
    )


class StepDiagnostics(NamedTuple):
    """One reward-model Adam step, for telling where a fit went non-finite: in the
    inputs (stored segments), the forward pass (segment returns), the gradient or the
    parameters it started from."""

    loss: jax.Array
    grad_norm: jax.Array
    input_absmax: jax.Array
    returns_absmax: jax.Array
    params_absmax: jax.Array


def absmax(x) -> jax.Array:
    """Largest |x|, inf if any entry is NaN or inf (an XLA max reduction need not
    propagate NaN)."""
    return jnp.where(jnp.isfinite(x).all(), jnp.abs(x).max(), jnp.inf)


def tree_absmax(tree) -> jax.Array:
    """Largest |x| over every leaf, inf if any entry is not finite."""
    return jnp.max(jnp.stack([absmax(x) for x in jax.tree.leaves(tree)]))


def tree_finite(tree) -> jax.Array:
    """True when every leaf is finite."""
    return jnp.all(jnp.stack([jnp.isfinite(x).all() for x in jax.tree.leaves(tree)]))


# -- the model -----------------------------------------------------------------------------------------


@struct.dataclass
class RewardModelState:
    params: Any
    opt_state: Any


@struct.dataclass
class RewardParams:
    """SAC's `reward_params` for the learned reward: network parameters and the
    per-member normalisation (RunningStats with feature shape [num_members])."""

    params: Any
    norm: RunningStats


class RewardModel(NamedTuple):
    network: RewardEnsemble
    init: Callable
    member_rewards: Callable
    segment_returns: Callable
    reward: Callable
    loss: Callable
    train_step: Callable
    train_epoch: Callable
    train_epochs: Callable
    accuracy: Callable
    member_accuracy: Callable
    fit_norm: Callable
    init_reward_params: Callable
    sac_reward_fn: Callable


def make_reward_model(obs_size: int, cfg: RewardModelConfig = RewardModelConfig()) -> RewardModel:
    """Pure functions of the reward ensemble (see the module docstring); jit them, with
    `chunk_size` static for `fit_norm`."""
    if cfg.num_members < 1 or cfg.batch_size < 1:
        raise ValueError(f"num_members and batch_size must be >= 1, got {cfg.num_members}, {cfg.batch_size}")
    m, bs = cfg.num_members, cfg.batch_size
    kw = {"hidden": tuple(cfg.hidden_sizes), "num_members": m, "tanh_output": cfg.tanh_output}
    shared = RewardEnsemble(shared_input=True, **kw)
    per_member = RewardEnsemble(shared_input=False, **kw)
    opt = optax.adam(cfg.learning_rate)

    def init(key) -> RewardModelState:
        params = shared.init(key, jnp.zeros((1, obs_size), jnp.float32))
        return RewardModelState(params=params, opt_state=opt.init(params))

    def member_rewards(params, obs):
        """Raw r_m(x): [M, ...] for obs [..., D]."""
        return shared.apply(params, obs)

    def segment_returns(params, seg):
        """R_m = sum_t r_m(x_t): [M, B] for seg [B, L, D]."""
        return member_rewards(params, seg).sum(axis=-1)

    def reward(params, norm: RunningStats, obs):
        """Ensemble mean of per-member standardised rewards, each clipped to +-REWARD_CLIP:
        [...] for obs [..., D]."""
        r = jnp.moveaxis(member_rewards(params, obs), 0, -1)  # [..., M]
        return jnp.clip(normalize(norm, r), -REWARD_CLIP, REWARD_CLIP).mean(axis=-1)

    def loss(params, seg_a, seg_b, labels, mask):
        """BT loss of member-wise batches: seg_* [M, B, L, D], labels/mask [M, B]."""
        ra = per_member.apply(params, seg_a).sum(axis=-1)
        rb = per_member.apply(params, seg_b).sum(axis=-1)
        right, counted = _correct(rb - ra, labels, mask)
        returns_absmax = jnp.maximum(absmax(ra), absmax(rb))
        return bradley_terry_loss(ra, rb, labels, mask), (right.sum(), counted.sum(), returns_absmax)

    grad_fn = jax.value_and_grad(loss, has_aux=True)

    def apply_batch(state: RewardModelState, pbuf: PreferenceBuffer, idx, mask):
        """One Adam step on member-wise rows `idx` [M, bs] of the buffer. Also returns the
        step's diagnostics (StepDiagnostics), for finding where a fit turns non-finite."""
        seg_a, seg_b = pbuf.seg_a[idx], pbuf.seg_b[idx]
        (value, (right, counted, returns_absmax)), grads = grad_fn(state.params, seg_a, seg_b, pbuf.label[idx], mask)
        updates, opt_state = opt.update(grads, state.opt_state, state.params)
        new = RewardModelState(params=optax.apply_updates(state.params, updates), opt_state=opt_state)
        diag = StepDiagnostics(
            loss=value,
            grad_norm=optax.tree.norm(grads),
            input_absmax=jnp.maximum(absmax(seg_a), absmax(seg_b)),
            returns_absmax=returns_absmax,
            params_absmax=tree_absmax(state.params),
        )
        return new, value, right, counted, diag

    def train_step(state: RewardModelState, pbuf: PreferenceBuffer, key):
        """One step on `batch_size` pairs per member, drawn independently with replacement
        (a bootstrap); no-op gradient (zero weight) on an empty buffer."""
        idx = jax.random.randint(key, (m, bs), 0, jnp.maximum(pbuf.count, 1))
        mask = jnp.broadcast_to(pbuf.count > 0, (m, bs))
        state, value, right, counted, _ = apply_batch(state, pbuf, idx, mask)
        return state, {"loss": value / m, "accuracy": right / jnp.maximum(counted, 1.0)}

    def train_epoch(state: RewardModelState, pbuf: PreferenceBuffer, key):
        """One pass over the stored pairs in `ceil(count / batch_size)` steps, each member
        following its own random permutation (BPref's `train_reward`); the last batch is
        masked where it runs past `count`. Metrics: mean per-member loss over steps and
        the training accuracy over all pairs seen, plus the diagnostics of the epoch's first
        step with a non-finite loss, gradient or update (`first_bad_step` -1 if none; the
        `bad_*` fields are then those of no step) and the largest gradient norm before it."""
        cap = pbuf.capacity
        u = jax.random.uniform(key, (m, cap))
        u = jnp.where(jnp.arange(cap)[None, :] < pbuf.count, u, 2.0)
        perm = jnp.argsort(u, axis=1).astype(jnp.int32)  # valid slots first, shuffled
        n_steps = (pbuf.count + bs - 1) // bs
        offs = jnp.arange(bs, dtype=jnp.int32)

        def body(i, carry):
            state, loss_sum, right_sum, counted_sum, first_bad, grad_norm_max, bad = carry
            pos = i * bs + offs
            idx = perm[:, jnp.minimum(pos, cap - 1)]
            mask = jnp.broadcast_to(pos < pbuf.count, (m, bs))
            new, value, right, counted, diag = apply_batch(state, pbuf, idx, mask)
            finite = jnp.isfinite(diag.loss) & jnp.isfinite(diag.grad_norm) & tree_finite(new.params)
            first = (first_bad < 0) & ~finite
            first_bad = jnp.where(first, i, first_bad)
            bad = jax.tree.map(lambda old, cur: jnp.where(first, cur, old), bad, diag)
            grad_norm_max = jnp.where(first_bad < 0, jnp.maximum(grad_norm_max, diag.grad_norm), grad_norm_max)
            return new, loss_sum + value / m, right_sum + right, counted_sum + counted, first_bad, grad_norm_max, bad

        zero = jnp.zeros((), jnp.float32)
        nan = jnp.full((), jnp.nan, jnp.float32)
        no_step = StepDiagnostics(nan, nan, nan, nan, nan)
        carry = (state, zero, zero, zero, jnp.full((), -1, jnp.int32), zero, no_step)
        state, loss_sum, right, counted, first_bad, grad_norm_max, bad = jax.lax.fori_loop(0, n_steps, body, carry)
        metrics = {
            "loss": loss_sum / jnp.maximum(n_steps, 1).astype(jnp.float32),
            "accuracy": right / jnp.maximum(counted, 1.0),
            "steps": n_steps.astype(jnp.float32),
            "first_bad_step": first_bad,
            "grad_norm_max": grad_norm_max,
            **{f"bad_{name}": value for name, value in bad._asdict().items()},
        }
        return state, metrics

    def train_epochs(state: RewardModelState, pbuf: PreferenceBuffer, keys, stop_accuracy):
        """Up to `len(keys)` epochs (`train_epoch`, one key each), stopping after the first
        whose training accuracy exceeds `stop_accuracy` (BPref's `learn_reward` breaks at
        0.97; 1.0 never stops early). Scalar metrics: the last epoch's loss and accuracy,
        `epochs` run, the largest gradient norm before any non-finite step, and the first
        epoch with a non-finite step (`bad_epoch`, -1 if none) with that step's
        `first_bad_step` and `bad_*` diagnostics."""
        max_epochs = keys.shape[0]

        def run(carry):
            state, i, _, _, grad_norm_max, bad_epoch, bad_step, bad = carry
            state, stats = train_epoch(state, pbuf, keys[i])
            first = (bad_epoch < 0) & (stats["first_bad_step"] >= 0)
            bad_epoch = jnp.where(first, i, bad_epoch)
            bad_step = jnp.where(first, stats["first_bad_step"], bad_step)
            stats_bad = StepDiagnostics(*(stats[f"bad_{name}"] for name in StepDiagnostics._fields))
            bad = jax.tree.map(lambda old, cur: jnp.where(first, cur, old), bad, stats_bad)
            grad_norm_max = jnp.maximum(grad_norm_max, stats["grad_norm_max"])
            return state, i + 1, stats["loss"], stats["accuracy"], grad_norm_max, bad_epoch, bad_step, bad

        def more(carry):
            _, i, _, accuracy, *_ = carry
            return (i < max_epochs) & ~(accuracy > stop_accuracy)

        nan = jnp.full((), jnp.nan, jnp.float32)
        minus_one = jnp.full((), -1, jnp.int32)
        no_step = StepDiagnostics(nan, nan, nan, nan, nan)
        carry = (state, jnp.zeros((), jnp.int32), nan, nan, jnp.zeros((), jnp.float32), minus_one, minus_one, no_step)
        state, epochs, loss, accuracy, grad_norm_max, bad_epoch, bad_step, bad = jax.lax.while_loop(more, run, carry)
        metrics = {
            "loss": loss,
            "accuracy": accuracy,
            "epochs": epochs,
            "grad_norm_max": grad_norm_max,
            "bad_epoch": bad_epoch,
            "first_bad_step": bad_step,
            **{f"bad_{name}": value for name, value in bad._asdict().items()},
        }
        return state, metrics

    def member_accuracy(params, seg_a, seg_b, labels, mask=None):
        """[M]: fraction of hard-labelled pairs each member orders like the label."""
        diff = segment_returns(params, seg_b) - segment_returns(params, seg_a)
        right, counted = _correct(diff, labels, mask)
        return right / jnp.maximum(counted, 1.0)

    def accuracy(params, seg_a, seg_b, labels, mask=None, norm: RunningStats | None = None):
        """Scalar: accuracy of the ensemble's ordering, sum_t mean_m r_m, over hard labels;
        with `norm`, of the standardised mean SAC is trained on (members weighted 1/std)."""
        diff = segment_returns(params, seg_b) - segment_returns(params, seg_a)  # [M, B]
        if norm is not None:
            diff = diff / std(norm)[:, None]
        right, counted = _correct(diff.mean(axis=0), labels, mask)
        return right / jnp.maximum(counted, 1.0)

    def fit_norm(params, points, size, chunk_size: int = 65536) -> RunningStats:
        """Per-member mean/std of r_m over `points[:size]` (e.g. the replay buffer's
        next_obs), exact, in chunks of `chunk_size` rows."""

        def fn(stats, rows, index, valid):
            return update(stats, member_rewards(params, rows).T, valid)

        return scan_chunks(points, size, chunk_size, fn, init_stats((m,)))

    def init_reward_params(state: RewardModelState) -> RewardParams:
        """Identity normalisation: raw ensemble mean until `fit_norm` runs."""
        return RewardParams(params=state.params, norm=init_stats((m,)))

    def sac_reward_fn(obs, action, next_obs, reward_params: RewardParams):
        """SAC's `reward_fn(obs, action, next_obs, reward_params)` (and, closed over the
        params, `replay.relabel`'s): the learned reward of next_obs (or obs)."""
        x = next_obs if cfg.score_next_obs else obs
        return reward(reward_params.params, reward_params.norm, x)

    return RewardModel(
        network=shared,
        init=init,
        member_rewards=member_rewards,
        segment_returns=segment_returns,
        reward=reward,
        loss=loss,
        train_step=train_step,
        train_epoch=train_epoch,
        train_epochs=train_epochs,
        accuracy=accuracy,
        member_accuracy=member_accuracy,
        fit_norm=fit_norm,
        init_reward_params=init_reward_params,
        sac_reward_fn=sac_reward_fn,
    )
