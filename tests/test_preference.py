"""PEBBLE kernels: kNN state entropy, running stats, Bradley-Terry loss, the reward ensemble,
the preference buffer and query sampling, each against numpy. CPU, no physics."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_kernels.agents import replay
from jax_kernels.agents.replay import Transition
from jax_kernels.preference import knn, queries
from jax_kernels.preference.reward_model import (
    REWARD_CLIP,
    RewardModelConfig,
    RewardParams,
    add_preferences,
    bradley_terry_loss,
    init_preferences,
    make_reward_model,
    preference_targets,
)

# -- numpy references ------------------------------------------------------------------------------


def np_kth_distance(q, pts, k, self_index=None):
    """Brute force: k-th smallest Euclidean distance, the point at self_index[i] left out."""
    d = np.sqrt(((q[:, None, :].astype(np.float64) - pts[None, :, :]) ** 2).sum(-1))
    if self_index is not None:
        d[np.arange(len(q)), self_index] = np.inf
    return np.sort(d, axis=1)[:, k - 1]


def np_bt_loss(ra, rb, labels, mask):
    """Eq. 10-11 literally: softmax over the two summed returns, cross-entropy to the target."""
    t = np.where(labels == 1, 1.0, np.where(labels == 0, 0.0, 0.5))
    total = 0.0
    for m in range(ra.shape[0]):
        mx = np.maximum(ra[m], rb[m])
        pa = np.exp(ra[m] - mx) / (np.exp(ra[m] - mx) + np.exp(rb[m] - mx))
        ce = -((1 - t) * np.log(pa) + t * np.log(1 - pa))
        total += (ce * mask).sum() / mask.sum()
    return total


# -- kNN --------------------------------------------------------------------------------------------


knn_dist = jax.jit(knn.knn_distance, static_argnames=("k", "chunk_size", "exclude_self"))


@pytest.mark.parametrize("chunk", [8, 37, 100])
@pytest.mark.parametrize("size", [29, 37])
def test_knn_matches_brute_force_partial_buffer_and_odd_chunks(chunk, size):
    rng = np.random.default_rng(0)
    n, b, d, k = 37, 11, 5, 5
    pts = rng.normal(size=(n, d)).astype(np.float32)
    pts[size:] = 0.0  # unfilled slots: zeros that must never count as neighbours
    q = rng.normal(size=(b, d)).astype(np.float32)
    got = knn_dist(jnp.asarray(q), jnp.asarray(pts), jnp.int32(size), k=k, chunk_size=chunk)
    np.testing.assert_allclose(np.asarray(got), np_kth_distance(q, pts[:size], k), rtol=1e-5)
    log = knn.knn_log_distance(jnp.asarray(q), jnp.asarray(pts), jnp.int32(size), k, chunk, eps=0.0)
    np.testing.assert_allclose(np.asarray(log), np.log(np_kth_distance(q, pts[:size], k)), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("chunk", [6, 64])
def test_knn_self_exclusion_by_rank_and_by_index(chunk):
    rng = np.random.default_rng(1)
    n, size, d, k = 40, 33, 4, 5
    pts = rng.normal(size=(n, d)).astype(np.float32)
    pts[7] = pts[3]  # a duplicate state: a genuine neighbour at distance 0 for slot 3
    idx = np.array([3, 7, 0, 12, 32, 20, 5], np.int32)
    q = pts[idx]
    ref = np_kth_distance(q, pts[:size], k, self_index=idx)
    args = (jnp.asarray(q), jnp.asarray(pts), jnp.int32(size))
    by_index = knn_dist(*args, k=k, chunk_size=chunk, exclude_self=True, query_indices=jnp.asarray(idx))
    by_rank = knn_dist(*args, k=k, chunk_size=chunk, exclude_self=True)
    with_self = knn_dist(*args, k=k, chunk_size=chunk)
    np.testing.assert_allclose(np.asarray(by_index), ref, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(by_rank), ref, rtol=1e-5)
    # Not excluding counts the zero self-distance: the (k-1)-th other neighbour.
    np.testing.assert_allclose(np.asarray(with_self), np_kth_distance(q, pts[:size], k - 1, idx), rtol=1e-5)
    assert np.all(np.asarray(with_self) < ref)


def test_knn_too_few_points_is_inf_and_intrinsic_reward_zero():
    pts = jnp.asarray(np.random.default_rng(2).normal(size=(16, 3)), jnp.float32)
    q = pts[:4]
    d = knn.knn_distance(q, pts, jnp.int32(5), k=5, chunk_size=4, exclude_self=True)
    assert np.all(np.isinf(np.asarray(d)))  # 5 points, self dropped: only 4 neighbours
    r, stats, raw = knn.intrinsic_reward(knn.init_stats(), q, pts, jnp.int32(5), k=5, chunk_size=4)
    np.testing.assert_array_equal(np.asarray(r), 0.0)
    assert float(stats.count) == 0.0 and np.all(np.isinf(np.asarray(raw)))


def test_intrinsic_reward_is_log_distance_over_running_std():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(50, 6)).astype(np.float32)
    stats = knn.init_stats()
    seen = []
    for _ in range(3):
        idx = rng.integers(0, 45, size=8).astype(np.int32)
        r, stats, raw = knn.intrinsic_reward(
            stats,
            jnp.asarray(pts[idx]),
            jnp.asarray(pts),
            jnp.int32(45),
            k=3,
            chunk_size=16,
            query_indices=jnp.asarray(idx),
        )
        ref_raw = np.log(np_kth_distance(pts[idx], pts[:45], 3, idx) + 1e-6)
        np.testing.assert_allclose(np.asarray(raw), ref_raw, rtol=1e-4, atol=1e-5)
        seen.append(ref_raw)
        np.testing.assert_allclose(np.asarray(r), ref_raw / np.concatenate(seen).std(), rtol=1e-4, atol=1e-5)


def test_knn_sac_hook_scores_next_obs_against_snapshot():
    rng = np.random.default_rng(4)
    buf_obs = rng.normal(size=(30, 4)).astype(np.float32)
    params = knn.init_knn_params(30, 4)
    params = jax.jit(knn.refresh_knn_params, static_argnames=("k", "chunk_size", "sample_size"))(
        jax.random.PRNGKey(0), params, jnp.asarray(buf_obs), jnp.int32(24), k=3, chunk_size=7, sample_size=64
    )
    assert int(params.size) == 24 and float(params.stats.count) == 64.0
    np.testing.assert_array_equal(np.asarray(params.points), buf_obs)
    fn = knn.make_knn_reward_fn(k=3, chunk_size=7)
    nxt = rng.normal(size=(9, 4)).astype(np.float32)
    r = fn(None, None, jnp.asarray(nxt), params)
    ref = np.log(np_kth_distance(nxt, buf_obs[:24], 3) + 1e-6) / float(knn.std(params.stats))
    np.testing.assert_allclose(np.asarray(r), ref, rtol=1e-4, atol=1e-5)


# -- running stats ----------------------------------------------------------------------------------


def test_running_stats_match_numpy_over_masked_batches():
    rng = np.random.default_rng(5)
    stats = knn.init_stats((3,))
    np.testing.assert_array_equal(np.asarray(knn.normalize(stats, jnp.ones((2, 3)))), 1.0)  # identity when empty
    kept = []
    upd = jax.jit(knn.update)
    for n in (1, 7, 64, 5):
        x = (rng.normal(size=(n, 3)) * [1.0, 10.0, 0.1] + [5.0, -3.0, 100.0]).astype(np.float32)
        mask = rng.random(n) < 0.7
        stats = upd(stats, jnp.asarray(x), jnp.asarray(mask))
        kept.append(x[mask])
    ref = np.concatenate(kept).astype(np.float64)
    assert float(stats.count) == len(ref)
    np.testing.assert_allclose(np.asarray(stats.mean), ref.mean(0), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(knn.std(stats)), ref.std(0), rtol=1e-4)
    x = rng.normal(size=(4, 3)).astype(np.float32)
    np.testing.assert_allclose(
        np.asarray(knn.normalize(stats, jnp.asarray(x))), (x - ref.mean(0)) / ref.std(0), rtol=1e-4, atol=1e-5
    )
    np.testing.assert_allclose(
        np.asarray(knn.normalize(stats, jnp.asarray(x), center=False)), x / ref.std(0), rtol=1e-4
    )


# -- Bradley-Terry and the ensemble -------------------------------------------------------------------


def test_bradley_terry_loss_matches_numpy():
    rng = np.random.default_rng(6)
    m, b = 3, 50
    ra = rng.normal(size=(m, b)).astype(np.float32) * 3
    rb = rng.normal(size=(m, b)).astype(np.float32) * 3
    labels = rng.choice([-1, 0, 1], size=b).astype(np.int32)
    mask = (rng.random(b) < 0.8).astype(np.float32)
    got = bradley_terry_loss(jnp.asarray(ra), jnp.asarray(rb), jnp.asarray(labels), jnp.asarray(mask))
    np.testing.assert_allclose(float(got), np_bt_loss(ra, rb, labels, mask), rtol=1e-4)
    np.testing.assert_array_equal(np.asarray(preference_targets(jnp.array([0, 1, -1]))), [0.0, 1.0, 0.5])
    # An invalid label (a skip that slipped through) weighs nothing.
    labels2 = labels.copy()
    labels2[0] = 7
    mask2 = mask.copy()
    mask2[0] = 0.0
    got2 = bradley_terry_loss(jnp.asarray(ra), jnp.asarray(rb), jnp.asarray(labels2), jnp.asarray(mask))
    np.testing.assert_allclose(float(got2), np_bt_loss(ra, rb, labels, mask2), rtol=1e-4)


def test_ensemble_members_differ_and_segment_returns_sum_steps():
    model = make_reward_model(5)
    state = model.init(jax.random.PRNGKey(0))
    seg = jax.random.normal(jax.random.PRNGKey(1), (4, 3, 5))
    r = model.member_rewards(state.params, seg)
    assert r.shape == (3, 4, 3)
    assert float(jnp.abs(r[0] - r[1]).max()) > 1e-3  # independently initialised members
    np.testing.assert_allclose(np.asarray(model.segment_returns(state.params, seg)), np.asarray(r.sum(-1)), rtol=1e-6)
    # The member-wise training path sees the same networks as the shared-input path.
    labels = jnp.array([0, 1, 1, -1])
    mask = jnp.ones((3, 4))
    per_member = model.loss(state.params, jnp.stack([seg] * 3), jnp.stack([seg[::-1]] * 3), labels, mask)[0]
    shared = bradley_terry_loss(
        model.segment_returns(state.params, seg), model.segment_returns(state.params, seg[::-1]), labels
    )
    np.testing.assert_allclose(float(per_member), float(shared), rtol=1e-5)


def test_preference_buffer_drops_masked_rows_and_wraps():
    pb = init_preferences(5, 2, 1)
    add = jax.jit(add_preferences)

    def segs(ids):
        ids = np.asarray(ids, np.float32)
        return jnp.asarray(np.broadcast_to(ids[:, None, None], (len(ids), 2, 1)).copy())

    pb = add(pb, segs([1, 2, 3, 4]), segs([-1, -2, -3, -4]), jnp.array([0, 1, -1, 0]), jnp.array([1, 0, 1, 1]))
    assert int(pb.count) == 3 and int(pb.insert_pos) == 3
    np.testing.assert_array_equal(np.asarray(pb.seg_a[:3, 0, 0]), [1, 3, 4])
    np.testing.assert_array_equal(np.asarray(pb.label[:3]), [0, -1, 0])
    np.testing.assert_array_equal(np.asarray(pb.seg_b[:3, 1, 0]), [-1, -3, -4])
    # 4 more, one with an invalid label: 3 kept, the last two wrap into slots 0, 1.
    pb = add(pb, segs([5, 6, 7, 8]), segs([0, 0, 0, 0]), jnp.array([1, 5, 1, 0]), None)
    assert int(pb.count) == 5 and int(pb.insert_pos) == 1
    np.testing.assert_array_equal(np.asarray(pb.seg_a[:, 0, 0]), [8, 3, 4, 5, 7])
    np.testing.assert_array_equal(np.asarray(pb.label), [0, -1, 0, 1, 1])


def oracle_pairs(rng, w, n, length):
    """Random 8-D state segments and labels from the linear ground-truth reward s . w."""
    a = rng.normal(size=(n, length, w.size)).astype(np.float32)
    b = rng.normal(size=(n, length, w.size)).astype(np.float32)
    labels = ((b @ w).sum(-1) > (a @ w).sum(-1)).astype(np.int32)
    return a, b, labels


def test_train_epochs_stops_at_the_accuracy_bpref_stops_at():
    """`train_epochs` is `train_epoch` repeated, cut after the first epoch whose training
    accuracy exceeds the threshold; with 1.0 it runs every epoch."""
    rng = np.random.default_rng(3)
    w = rng.normal(size=8).astype(np.float32)
    model = make_reward_model(8, RewardModelConfig())
    state0 = model.init(jax.random.PRNGKey(0))
    a, b, labels = oracle_pairs(rng, w, 200, 1)
    pb = add_preferences(init_preferences(256, 1, 8), a, b, labels)
    keys = jax.random.split(jax.random.PRNGKey(1), 12)
    epochs = jax.jit(model.train_epochs)

    @jax.jit
    def scanned(state, keys):
        return jax.lax.scan(lambda s, k: model.train_epoch(s, pb, k), state, keys)

    full_state, full = epochs(state0, pb, keys, 1.0)
    ref_state, ref = scanned(state0, keys)
    assert int(full["epochs"]) == 12 and int(full["bad_epoch"]) == -1
    np.testing.assert_allclose(float(full["loss"]), float(ref["loss"][-1]), rtol=1e-6)
    np.testing.assert_allclose(float(full["grad_norm_max"]), float(ref["grad_norm_max"].max()), rtol=1e-6)
    for x, y in zip(jax.tree.leaves(full_state.params), jax.tree.leaves(ref_state.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)

    # The first epoch past 0.8 ends the fit: the same state as that many scanned epochs.
    acc = np.asarray(ref["accuracy"])
    assert (acc > 0.8).any() and not (acc > 0.8).all(), acc
    first = int(np.argmax(acc > 0.8)) + 1
    cut_state, cut = epochs(state0, pb, keys, 0.8)
    assert int(cut["epochs"]) == first and float(cut["accuracy"]) > 0.8
    np.testing.assert_allclose(float(cut["accuracy"]), acc[first - 1], rtol=1e-6)
    part_state, _ = scanned(state0, keys[:first])
    for x, y in zip(jax.tree.leaves(cut_state.params), jax.tree.leaves(part_state.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)


def test_ensemble_learns_oracle_preferences():
    rng = np.random.default_rng(7)
    w = rng.normal(size=8).astype(np.float32)
    length = 2
    model = make_reward_model(8, RewardModelConfig())
    state = model.init(jax.random.PRNGKey(0))
    a, b, labels = oracle_pairs(rng, w, 400, length)
    pb = add_preferences(init_preferences(512, length, 8), a, b, labels)
    ta, tb, tl = (jnp.asarray(x) for x in oracle_pairs(rng, w, 500, length))
    before = float(model.accuracy(state.params, ta, tb, tl))

    @jax.jit
    def fit(state, key):
        def epoch(state, k):
            return model.train_epoch(state, pb, k)

        return jax.lax.scan(epoch, state, jax.random.split(key, 30))

    state, metrics = fit(state, jax.random.PRNGKey(1))
    assert float(metrics["steps"][0]) == 10  # ceil(400 / 40)
    assert float(metrics["loss"][-1]) < 0.5 * float(metrics["loss"][0])
    # A clean fit: no non-finite step in any epoch, finite gradients.
    assert np.all(np.asarray(metrics["first_bad_step"]) == -1)
    assert np.all(np.isfinite(np.asarray(metrics["grad_norm_max"])))
    after = float(model.accuracy(state.params, ta, tb, tl))
    members = np.asarray(model.member_accuracy(state.params, ta, tb, tl))
    assert after > 0.85 and after > before + 0.1 and np.all(members > 0.8), (before, after, members)
    # Bootstrapped single steps keep improving it too.
    step = jax.jit(model.train_step)
    for k in jax.random.split(jax.random.PRNGKey(2), 5):
        state, m = step(state, pb, k)
    assert np.isfinite(float(m["loss"])) and float(m["accuracy"]) > 0.8

    # Per-member normalisation over a partially filled replay buffer, then the SAC reward.
    pts = np.zeros((100, 8), np.float32)
    pts[:70] = rng.normal(size=(70, 8))
    norm = jax.jit(model.fit_norm, static_argnums=3)(state.params, jnp.asarray(pts), jnp.int32(70), 16)
    raw = np.asarray(model.member_rewards(state.params, jnp.asarray(pts[:70])))  # [M, 70]
    np.testing.assert_allclose(np.asarray(norm.mean), raw.mean(1), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(knn.std(norm)), raw.std(1), rtol=1e-4)
    x = rng.normal(size=(6, 8)).astype(np.float32)
    rm = np.asarray(model.member_rewards(state.params, jnp.asarray(x)))
    ref = np.clip((rm - raw.mean(1)[:, None]) / raw.std(1)[:, None], -REWARD_CLIP, REWARD_CLIP).mean(0)
    rp = RewardParams(params=state.params, norm=norm)
    np.testing.assert_allclose(
        np.asarray(model.sac_reward_fn(None, None, jnp.asarray(x), rp)), ref, rtol=1e-4, atol=1e-5
    )
    # A buffer of nearly one state (tiny stds) and states away from it, where SAC would farm
    # an unbounded MLP: the standardised reward stays within the clip.
    narrow = jnp.asarray(1e-3 * rng.normal(size=(100, 8)).astype(np.float32))
    tight = RewardParams(params=state.params, norm=model.fit_norm(state.params, narrow, jnp.int32(100), 16))
    away = jnp.asarray(rng.normal(size=(64, 8)).astype(np.float32))
    unclipped = (np.asarray(model.member_rewards(state.params, away)) - np.asarray(tight.norm.mean)[:, None]) / np.asarray(knn.std(tight.norm))[:, None]
    assert np.abs(unclipped).max() > 10 * REWARD_CLIP
    assert np.abs(np.asarray(model.sac_reward_fn(None, None, away, tight))).max() <= REWARD_CLIP
    # The normalised reward still ranks held-out pairs like the oracle.
    assert float(model.accuracy(state.params, ta, tb, tl, norm=norm)) > 0.85


# -- query sampling --------------------------------------------------------------------------------------


def env_buffer(num_envs=3, steps=14, capacity=20, episode=4):
    """A SAC-like buffer: per step all envs appended in env order; obs = [env, t, episode]."""
    example = Transition(
        obs=jnp.zeros(3),
        action=jnp.zeros(1),
        reward=jnp.zeros(()),
        next_obs=jnp.zeros(3),
        done=jnp.zeros(()),
        terminated=jnp.zeros(()),
    )
    buf = replay.init(capacity, example)
    add = jax.jit(replay.add_batch)
    for t in range(steps):
        env = np.arange(num_envs, dtype=np.float32)
        # Envs end episodes at different times, so done is not aligned across envs.
        t_env = t + env
        ep = t_env // episode
        done = ((t_env + 1) % episode == 0).astype(np.float32)
        obs = np.stack([env, np.full(num_envs, t, np.float32), ep], 1)
        tr = Transition(
            obs=jnp.asarray(obs),
            action=jnp.zeros((num_envs, 1)),
            reward=jnp.asarray(obs[:, 1]),
            next_obs=jnp.asarray(obs),
            done=jnp.asarray(done),
            terminated=jnp.zeros(num_envs),
        )
        buf = add(buf, tr)
    return buf


def test_uniform_queries_are_consecutive_steps_of_one_episode_across_the_wrap():
    num_envs, length = 3, 3
    buf = env_buffer(num_envs=num_envs)  # 42 writes into 20 slots: wrapped twice
    assert int(buf.size) == 20 and int(buf.insert_pos) == 42 % 20
    sample = jax.jit(queries.uniform_queries, static_argnums=(2, 3, 4))
    q = sample(jax.random.PRNGKey(0), buf, 256, length, num_envs)
    obs = np.asarray(buf.data.obs)
    valid = np.asarray(q.valid)
    # Half the starts straddle a reset; 4 candidates each side leave few pairs without one.
    assert valid.mean() > 0.8
    one_episode = np.ones_like(valid)
    for idx in (np.asarray(q.idx_a), np.asarray(q.idx_b)):
        seg = obs[idx]  # [M, L, 3]
        assert np.all(seg[:, :, 0] == seg[:, :1, 0])  # one env
        assert np.all(np.diff(seg[:, :, 1], axis=1) == 1)  # consecutive steps
        one_episode &= np.all(seg[:, :, 2] == seg[:, :1, 2], axis=1)
    np.testing.assert_array_equal(valid, one_episode)  # valid exactly when inside one episode
    # Some segments run across the ring's end (slot indices wrap back to 0).
    assert np.any(np.diff(np.asarray(q.idx_a), axis=1) < 0)
    # Without the episode check, segments that straddle a reset do occur.
    q2 = jax.jit(queries.uniform_queries, static_argnums=(2, 3, 4, 5))(
        jax.random.PRNGKey(0), buf, 256, length, num_envs, False
    )
    seg = obs[np.asarray(q2.idx_a)]
    assert np.any(seg[:, :, 2] != seg[:, :1, 2]) and np.all(np.diff(seg[:, :, 1], axis=1) == 1)
    # L = 1: single states, every stored slot reachable; max_age keeps to the newest writes.
    q1 = queries.uniform_queries(jax.random.PRNGKey(1), buf, 2000, 1, num_envs, max_age=6)
    ages = (int(buf.insert_pos) - 1 - np.asarray(q1.idx_a)[:, 0]) % 20
    assert set(ages.tolist()) == set(range(6))
    empty = replay.init(20, jax.tree.map(lambda x: x[0], buf.data))
    assert not np.any(np.asarray(queries.uniform_queries(jax.random.PRNGKey(2), empty, 4, 1).valid))


def test_disagreement_picks_the_most_disputed_candidates():
    buf = env_buffer(num_envs=3, steps=60, capacity=150)
    pts = jax.random.normal(jax.random.PRNGKey(3), (150, 5))
    model = make_reward_model(5)
    params = model.init(jax.random.PRNGKey(4)).params

    def member_returns(seg):
        return model.segment_returns(params, seg)

    def np_std(idx_a, idx_b, kind="probability"):
        diff = np.asarray(member_returns(pts[idx_b])) - np.asarray(member_returns(pts[idx_a]))
        return (1.0 / (1.0 + np.exp(-diff))).std(0) if kind == "probability" else diff.std(0)

    key, m, length, stride = jax.random.PRNGKey(5), 6, 2, 3
    pick = jax.jit(queries.disagreement_queries, static_argnums=(3, 4, 5, 6), static_argnames="score")
    q, top = pick(key, buf, pts, member_returns, m, length, stride)
    cand = queries.uniform_queries(key, buf, 10 * m, length, stride)
    valid = np.asarray(cand.valid)
    assert valid.sum() > m
    cand_std = np.where(valid, np_std(cand.idx_a, cand.idx_b), -np.inf)
    best = np.sort(cand_std)[::-1][:m]

    # The chosen pairs are candidates, their scores are their own stds, and they are the top m.
    def pairs(qs):
        return [(tuple(a), tuple(b)) for a, b in zip(np.asarray(qs.idx_a).tolist(), np.asarray(qs.idx_b).tolist())]

    assert set(pairs(q)) <= set(pairs(cand))
    np.testing.assert_allclose(np.asarray(top), np_std(q.idx_a, q.idx_b), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(top), best, rtol=1e-4)
    assert np.all(np.asarray(q.valid)) and best[-1] > np.median(cand_std[valid])
    # The return-difference score ranks by the std of R_b - R_a.
    q_d, top_d = pick(key, buf, pts, member_returns, m, length, stride, score="return_diff")
    best_d = np.sort(np.where(valid, np_std(cand.idx_a, cand.idx_b, "return_diff"), -np.inf))[::-1][:m]
    np.testing.assert_allclose(np.asarray(top_d), best_d, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(top_d), np_std(q_d.idx_a, q_d.idx_b, "return_diff"), rtol=1e-4)
