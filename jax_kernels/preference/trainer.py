"""Bi-GRASP's kernel side (report Algorithm 4): the SAC base policy (bi-RMA SAC with
`[encoder]`) trained first on PEBBLE's state-entropy reward, then on a reward
ensemble learned from a teacher's preference labels. The Rust orchestrator owns the
schedule and the teacher; this class owns the device state and the jitted steps:

  set_phase("pretrain" | "train")   which reward the SAC iterations store; entering
                                    "train" resets the critics (PEBBLE)
  train_iteration()                 one fused collect + SAC updates (jitted, donated)
  sample_queries(count)             query pairs of buffer segments (uniform before any
                                    label or with `sampling = "uniform"`, else ensemble
                                    disagreement), with their ground-truth rewards
  add_preferences(first, second, targets)   labelled pairs into the device buffer
  train_reward()                    `reward_epochs` passes of the Bradley-Terry loss,
                                    per-member normalisation refit, whole-buffer relabel
  query_images(width, height)       PNGs of the last sampled pairs (teachers that look)

With images (`preference.teacher = "vlm"`) every transition also stores a render
snapshot of the state it starts from (`envs.render.RenderSnapshot`: qpos, mocap,
task parameters; a few hundred bytes), images are rendered only for queried states,
and the reward scores that state (`obs`); without, it scores the state reached
(`next_obs`), which the env reward the scripted teacher judges belongs to.

Both phases share one state pytree (the kNN snapshot and the learned reward ride
together in SAC's `reward_params`), so one checkpoint format serves every phase and
the adapter can load any of them. The reward model and the kNN see the task
observation x only: with the encoder the buffer stores [x, g | e, s] and the
privileged part is sliced off.
"""

from __future__ import annotations

import json
import math
import struct as struct_
import zlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jax_kernels.agents import replay
from jax_kernels.agents.sac import SacConfig, make_sac
from jax_kernels.preference import knn, queries
from jax_kernels.preference.reward_model import (
    RewardModelConfig,
    RewardParams,
    absmax,
    add_preferences,
    init_preferences,
    make_reward_model,
    tree_finite,
)

PHASES = ("pretrain", "train")


def encode_png(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 -> PNG bytes (8-bit RGB, no filter, zlib level 6)."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[r].tobytes() for r in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct_.pack(">I", len(data)) + kind + data + struct_.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct_.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
# Rounds an unanswered (skipped) pair's segments are kept for a late label.
ASK_ROUNDS_KEPT = 8
# Rows per chunk for the whole-buffer passes (kNN, normalisation, relabel): bounds memory.
CHUNK = 4096


@struct.dataclass
class BigraspRewardParams:
    """SAC's `reward_params` in both phases: the kNN snapshot and the learned reward."""

    knn: knn.KnnRewardParams
    learned: RewardParams


@struct.dataclass
class BigraspState:
    sac: object  # SacState
    reward_model: object  # RewardModelState
    preferences: object  # PreferenceBuffer
    # 0 pretrain, 1 train (saved with the checkpoint).
    phase: jax.Array


class BigraspTrainer:
    def __init__(self, config_json: str, make_task, abstract: bool = False):
        cfg = json.loads(config_json)
        self.cfg = cfg
        pref = cfg["preference"]
        self.env = make_task(cfg)
        self.obs_size = self.env.spec.observation_size
        self.sac_cfg = SacConfig.from_pipeline(cfg)
        self.eval_envs = int(cfg["eval"]["num_envs"])
        self.segment_length = int(pref["segment_length"])
        self.sampling = pref["sampling"]
        self.reward_epochs = int(pref["reward_epochs"])
        self.reward_stop_accuracy = float(pref["reward_stop_accuracy"])
        self.images = pref.get("teacher") == "vlm"
        # Every round samples and stores this many pairs (padded): one compiled shape.
        self.round_size = int(pref["queries_per_round"])
        k = int(pref["knn_k"])
        obs_size = self.obs_size
        capacity = self.sac_cfg.buffer_size
        # The kNN snapshot only needs the pretraining part of the buffer.
        per_iter = self.sac_cfg.transitions_per_iteration
        pretrain_steps = int(pref["pretrain_env_steps"])
        self.snapshot_size = int(min(capacity, max(per_iter, math.ceil(pretrain_steps / per_iter) * per_iter)))
        snapshot = self.snapshot_size

        self.model = make_reward_model(
            obs_size,
            RewardModelConfig(
                num_members=int(pref["ensemble_size"]),
                hidden_sizes=tuple(pref["reward_hidden_sizes"]),
                learning_rate=float(pref["reward_learning_rate"]),
                batch_size=int(pref["reward_batch_size"]),
                score_next_obs=not self.images,
            ),
        )
        model = self.model
        knn_reward = knn.make_knn_reward_fn(k=k, chunk_size=CHUNK)

        def pretrain_reward(obs, action, next_obs, params: BigraspRewardParams):
            return knn_reward(obs[..., :obs_size], action, next_obs[..., :obs_size], params.knn)

        def learned_reward(obs, action, next_obs, params: BigraspRewardParams):
            return model.sac_reward_fn(obs[..., :obs_size], action, next_obs[..., :obs_size], params.learned)

        def phase_reward(obs, action, next_obs, phased):
            """The reward of the phase in `phased` = (phase, BigraspRewardParams): one
            compiled iteration serves both phases (an MJX step compiles once)."""
            phase, params = phased
            return jax.lax.cond(phase == 0, pretrain_reward, learned_reward, obs, action, next_obs, params)

        extra = jax.vmap(self.env.render_snapshot) if self.images else None
        self.actor, self.critic, sac_init, sac_iteration, evaluate = make_sac(
            self.env, self.sac_cfg, reward_fn=phase_reward, transition_extra=extra
        )
        images = self.images

        def points(buffer):
            """The states the reward scores (observation part only)."""
            return (buffer.data.obs if images else buffer.data.next_obs)[:, :obs_size]

        def init(key):
            k_sac, k_model = jax.random.split(key)
            model_state = model.init(k_model)
            params = BigraspRewardParams(
                knn=knn.init_knn_params(snapshot, obs_size), learned=model.init_reward_params(model_state)
            )
            return BigraspState(
                sac=sac_init(k_sac, reward_params=params),
                reward_model=model_state,
                preferences=init_preferences(int(pref["capacity"]), self.segment_length, obs_size),
                phase=jnp.zeros((), jnp.int32),
            )

        def refresh_snapshot(s):
            """Pretraining: the kNN reward's snapshot of the buffer, taken before collecting."""
            key, k_refresh = jax.random.split(s.key)
            buf = s.buffer
            fresh = knn.refresh_knn_params(
                k_refresh,
                s.reward_params.knn,
                points(buf)[:snapshot],
                jnp.minimum(buf.size, snapshot),
                k=k,
                chunk_size=CHUNK,
            )
            return s.replace(key=key, reward_params=s.reward_params.replace(knn=fresh))

        def step(state: BigraspState):
            s = jax.lax.cond(state.phase == 0, refresh_snapshot, lambda s: s, state.sac)
            s, metrics = sac_iteration(s.replace(reward_params=(state.phase, s.reward_params)))
            return state.replace(sac=s.replace(reward_params=s.reward_params[1])), metrics

        def enter_train(state: BigraspState, key):
            """PEBBLE after pretraining: fresh critics (their values were for r_int)."""
            s = state.sac
            dummy_obs = jnp.zeros((1, s.buffer.data.obs.shape[-1]))
            dummy_act = jnp.zeros((1, self.env.spec.action_size))
            critic_params = self.critic.init(key, dummy_obs, dummy_act)
            s = s.replace(
                critic_params=critic_params,
                target_critic_params=jax.tree.map(jnp.copy, critic_params),
                critic_opt_state=jax.tree.map(jnp.zeros_like, s.critic_opt_state),
            )
            return state.replace(sac=s, phase=jnp.ones((), jnp.int32))

        def sample(state: BigraspState, key, count: int, disagreement: bool):
            buf = state.sac.buffer
            geo = dict(length=self.segment_length, stride=self.sac_cfg.num_envs)
            if disagreement:
                params = state.reward_model.params
                q, _ = queries.disagreement_queries(
                    key, buf, points(buf), lambda seg: model.segment_returns(params, seg), count, **geo
                )
            else:
                q = queries.uniform_queries(key, buf, count, **geo)
            rewards = buf.data.env_reward
            out = dict(
                idx_a=q.idx_a,
                idx_b=q.idx_b,
                valid=q.valid,
                seg_a=points(buf)[q.idx_a],
                seg_b=points(buf)[q.idx_b],
                rewards_a=rewards[q.idx_a],
                rewards_b=rewards[q.idx_b],
                # The frame each segment is shown by: its last step's state.
                snap_a=None if not images else jax.tree.map(lambda x: x[q.idx_a[:, -1]], buf.data.extra),
                snap_b=None if not images else jax.tree.map(lambda x: x[q.idx_b[:, -1]], buf.data.extra),
            )
            if images:
                facts = jax.vmap(self.env.snapshot_facts)
                out["facts_a"], out["facts_b"] = facts(out["snap_a"]), facts(out["snap_b"])
            return out

        def add(state: BigraspState, seg_a, seg_b, labels):
            return state.replace(preferences=add_preferences(state.preferences, seg_a, seg_b, labels))

        def fit(state: BigraspState, key):
            """Up to `reward_epochs` passes over the labels, stopping after the first whose
            training accuracy exceeds `reward_stop_accuracy` (BPref's rule, 0.97); then refit
            the normalisation and relabel. A fixed epoch count made every round cost 50 passes
            over all labels even once the model fitted them: on the GPU a round took as long as
            25 SAC iterations."""
            keys = jax.random.split(key, self.reward_epochs)
            fitted, stats = model.train_epochs(state.reward_model, state.preferences, keys, self.reward_stop_accuracy)
            # A non-finite fit is discarded (the previous model kept, the buffer relabelled
            # by it as before): relabelling with NaN would turn every SAC update NaN.
            finite = tree_finite(fitted.params) & tree_finite(fitted.opt_state)
            model_state = jax.tree.map(lambda new, old: jnp.where(finite, new, old), fitted, state.reward_model)
            s = state.sac
            norm = model.fit_norm(model_state.params, points(s.buffer), s.buffer.size, chunk_size=CHUNK)
            learned = RewardParams(params=model_state.params, norm=norm)
            params = s.reward_params.replace(learned=learned)
            buffer = replay.relabel(
                s.buffer, lambda o, a, n: learned_reward(o, a, n, params), chunk_size=CHUNK
            )
            s = s.replace(buffer=buffer, reward_params=params)
            metrics = dict(
                reward_loss=stats["loss"],
                reward_accuracy=stats["accuracy"],
                reward_epochs_run=stats["epochs"].astype(jnp.float32),
                labelled_pairs=state.preferences.count.astype(jnp.float32),
                reward_update_finite=finite.astype(jnp.float32),
                reward_bad_epoch=stats["bad_epoch"].astype(jnp.float32),
                reward_bad_step=stats["first_bad_step"].astype(jnp.float32),
                reward_grad_norm_max=stats["grad_norm_max"],
                stored_segments_absmax=jnp.maximum(absmax(state.preferences.seg_a), absmax(state.preferences.seg_b)),
                **{f"reward_{k}": stats[k] for k in stats if k.startswith("bad_") and k != "bad_epoch"},
            )
            return state.replace(sac=s, reward_model=model_state), metrics

        seed = int(cfg["run"]["seed"])
        self._train_key, self._eval_key = jax.random.split(jax.random.PRNGKey(seed))
        self._query_key = jax.random.fold_in(self._train_key, 7)
        self._step = jax.jit(step, donate_argnums=0)
        self._enter_train = jax.jit(enter_train, donate_argnums=0)
        self._sample = jax.jit(sample, static_argnums=(2, 3))
        self._add = jax.jit(add, donate_argnums=0)
        self._fit = jax.jit(fit, donate_argnums=0)
        self._evaluate = jax.jit(evaluate, static_argnums=2)
        # Abstract (`api.make_trainer(..., abstract=True)`): the state's shapes only.
        self.state = jax.eval_shape(init, self._train_key) if abstract else jax.jit(init)(self._train_key)
        self.evaluations = 0
        self.rounds = 0
        self.recent_episode_return = float("nan")
        # Sampled segments awaiting labels, by (first slot, second slot): the buffer may
        # overwrite those slots before an asynchronous teacher answers.
        # (first slot, second slot) -> [(round, seg_a, seg_b), ...], oldest first.
        self._asked: dict[tuple[int, int], list] = {}
        self._renderers: dict = {}
        self._last_snapshots = None

    # -- what every trainer has ---------------------------------------------------------

    @property
    def phase(self) -> str:
        return PHASES[int(self.state.phase)]

    @property
    def env_steps_per_iteration(self) -> int:
        return self.sac_cfg.transitions_per_iteration

    @property
    def global_env_steps(self) -> int:
        return int(self.state.sac.iteration) * self.env_steps_per_iteration

    @property
    def policy_params(self):
        return self.state.sac.actor_params

    def set_phase(self, name: str) -> None:
        if name not in PHASES:
            raise ValueError(f"unknown phase {name!r}; allowed: {', '.join(PHASES)}")
        if name == "train" and self.phase == "pretrain":
            self.state = self._enter_train(self.state, jax.random.fold_in(self._train_key, 11))
        elif name == "pretrain" and self.phase == "train":
            raise ValueError("pretraining comes first: this trainer is already past it")

    def train_iteration(self) -> dict[str, np.ndarray]:
        self.state, metrics = self._step(self.state)
        out = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
        if float(out["episodes_done"]) > 0:
            self.recent_episode_return = float(out["episode_return"])
        return out

    def _evaluation_calls(self, key) -> list[tuple]:
        """The argument tuples of `_evaluate` that one evaluation with `key` makes."""
        beta = self.env.rand.beta(self.global_env_steps)
        return [(self.state.sac.actor_params, key, self.eval_envs, beta)]

    def evaluate(self) -> dict[str, np.ndarray]:
        key = jax.random.fold_in(self._eval_key, self.evaluations)
        self.evaluations += 1
        (args,) = self._evaluation_calls(key)
        out = self._evaluate(*args)
        return {k: np.asarray(v) for k, v in jax.device_get(out).items()}

    # -- preferences ------------------------------------------------------------------------

    def sample_queries(self, count: int) -> dict[str, np.ndarray]:
        labelled = int(self.state.preferences.count) > 0
        disagreement = self.sampling == "disagreement" and labelled
        key = jax.random.fold_in(self._query_key, self.rounds)
        self.rounds += 1
        if not 1 <= count <= self.round_size:
            raise ValueError(f"count must be 1 to queries_per_round = {self.round_size}, got {count}")
        q = jax.device_get(self._sample(self.state, key, self.round_size, disagreement))
        valid = np.asarray(q["valid"], bool)
        keep = valid & (np.cumsum(valid) <= count)
        first, second = np.asarray(q["idx_a"])[keep, 0], np.asarray(q["idx_b"])[keep, 0]
        # Pairs never answered (skipped) are forgotten after a few rounds.
        for pair in [p for p, entries in self._asked.items() if entries[0][0] < self.rounds - ASK_ROUNDS_KEPT]:
            del self._asked[pair]
        seg_a, seg_b = np.asarray(q["seg_a"])[keep], np.asarray(q["seg_b"])[keep]
        for i, pair in enumerate(zip(first.tolist(), second.tolist())):
            self._asked.setdefault(pair, []).append((self.rounds, seg_a[i], seg_b[i]))
        if self.images:
            # Snapshots of the pairs just asked, in order, for `query_images`.
            self._last_snapshots = jax.tree.map(lambda x: np.asarray(x)[keep], (q["snap_a"], q["snap_b"]))
        return dict(
            first_index=first.astype(np.int64),
            second_index=second.astype(np.int64),
            first_rewards=np.asarray(q["rewards_a"])[keep].reshape(-1).astype(np.float32),
            second_rewards=np.asarray(q["rewards_b"])[keep].reshape(-1).astype(np.float32),
            segment_length=np.asarray(self.segment_length, np.int64),
            recent_episode_return=np.asarray(self.recent_episode_return, np.float64),
            episode_length=np.asarray(self.env.episode_length, np.int64),
            **(
                {}
                if not self.images
                else {
                    # Per pair: the shown states' object height and goal distance (m), flattened.
                    "first_facts": np.asarray(q["facts_a"])[keep].reshape(-1).astype(np.float64),
                    "second_facts": np.asarray(q["facts_b"])[keep].reshape(-1).astype(np.float64),
                }
            ),
        )

    def add_preferences(self, first, second, targets) -> None:
        """Labelled pairs (targets 0, 1 or 0.5 for equal) of segments `sample_queries` gave."""
        if not (len(first) == len(second) == len(targets)):
            raise ValueError(f"{len(first)} first, {len(second)} second and {len(targets)} targets: lengths differ")
        if not len(first):
            return
        if len(first) > self.round_size:
            raise ValueError(f"{len(first)} labels in one call; at most queries_per_round = {self.round_size}")
        seg_a, seg_b, labels = [], [], []
        for a, b, t in zip(first, second, targets):
            entries = self._asked.get((int(a), int(b)))
            if not entries:
                raise ValueError(f"pair ({a}, {b}) was never asked (or already labelled)")
            # The newest ask of the pair: at most one round is out at a time, and an older
            # entry is one that was skipped (its slots may hold other states by now).
            _, seg_first, seg_second = entries.pop()
            if not entries:
                del self._asked[(int(a), int(b))]
            seg_a.append(seg_first)
            seg_b.append(seg_second)
            labels.append({0.0: 0, 1.0: 1, 0.5: -1}[float(t)])
        # Pad to the round size with an invalid label (-2: not stored).
        pad = self.round_size - len(labels)
        seg_a, seg_b = np.stack(seg_a), np.stack(seg_b)
        seg_a = np.concatenate([seg_a, np.zeros((pad,) + seg_a.shape[1:], seg_a.dtype)])
        seg_b = np.concatenate([seg_b, np.zeros((pad,) + seg_b.shape[1:], seg_b.dtype)])
        labels = np.asarray(labels + [-2] * pad, np.int32)
        self.state = self._add(self.state, seg_a, seg_b, labels)

    def query_images(self, width: int, height: int) -> list[tuple[bytes, bytes]]:
        """PNG images of both segments of each pair the last `sample_queries` returned."""
        if not self.images:
            raise ValueError("this run keeps no render snapshots (preference.teacher is not \"vlm\")")
        key = (int(width), int(height))
        if key not in self._renderers:
            camera = self.env.scene_camera(*key)
            self._renderers[key] = jax.jit(jax.vmap(lambda snap: self.env.render_from_snapshot(camera, snap)))
        render = self._renderers[key]
        snap_a, snap_b = self._last_snapshots
        imgs_a, imgs_b = np.asarray(render(snap_a)), np.asarray(render(snap_b))
        return [(encode_png(a), encode_png(b)) for a, b in zip(imgs_a, imgs_b)]

    def train_reward(self) -> dict[str, np.ndarray]:
        key = jax.random.fold_in(self._train_key, 1_000_003 + self.rounds)
        self.state, metrics = self._fit(self.state, key)
        return {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
