"""The surface the Rust orchestrator calls (through pyo3). Nothing here runs per env step.

Rust passes the resolved pipeline config as JSON, holds a `PpoTrainer` as an
opaque handle and calls `train_iteration()` once per iteration; every call
returns a dict of numpy arrays (0-d for scalars, 1-d per env for evaluations).
"""

from __future__ import annotations

import atexit
import dataclasses
import json
import math
import os
import threading
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from jax_kernels.agents.evaluation import data_parallel_envs
from jax_kernels.agents.ppo import PpoConfig, make_ppo
from jax_kernels.agents.sac import SacConfig, make_sac
from jax_kernels.preference.trainer import BigraspTrainer as BigraspKernels
from jax_kernels.rma.adaptation import AdaptConfig, make_adaptation
from jax_kernels.rma.finetune import make_finetune
from jax_kernels.envs import batched_reset_at, batched_step, make_env, task_names
from jax_kernels.envs.pick_cube import PUSHED_START_Y
from jax_kernels.runtime import background_compile_enabled, device_description

CHECKPOINT_FILE = "state.npz"
# The same checkpoint without per-env simulator states and the replay buffer: a few MB
# where `state.npz` holds hundreds at GPU scale, so a run can move between machines.
# Resuming from it starts the envs afresh and the replay buffer empty (README, `--resume`).
PORTABLE_CHECKPOINT_FILE = "portable.npz"
# Per-env state fields (`FinetuneState.held_z_hat` goes with its envs' `env_state`):
# split over the devices along the env axis and, like the buffer, not portable.
_PER_ENV = ("env_state", "held_z_hat")
_NOT_PORTABLE = (*_PER_ENV, "buffer")


def task_infos() -> list[dict]:
    """Registry listing for `bigrasp-pipeline tasks` and config validation. Every task's
    env is built for it (about 1.5 s on a 2-core CPU, at every CLI start), so the listing
    is kept beside the traced programs, keyed by the sources and versions it follows from."""
    from jax_kernels.programs import cached_json

    return cached_json("task-infos", _build_task_infos)


def _build_task_infos() -> list[dict]:
    out = []
    for name in task_names():
        spec = make_env(name).spec
        out.append(
            dict(
                name=spec.name,
                description=spec.description,
                episode_length=spec.episode_length,
                observation_size=spec.observation_size,
                action_size=spec.action_size,
                control_dt=spec.control_dt,
                physics_dt=spec.physics_dt,
                privileged_size=spec.privileged_size,
            )
        )
    return out


def _ppo_config(cfg: dict) -> PpoConfig:
    ppo = dict(cfg["ppo"])
    ppo["hidden_sizes"] = tuple(ppo.pop("hidden_sizes"))
    encoder = cfg.get("encoder") or {}
    return PpoConfig(
        num_envs=cfg["task"]["num_envs"],
        encoder=bool(encoder.get("enabled", False)),
        latent_size=int(encoder.get("latent_size", 8)),
        **ppo,
    )


def memory_estimate(config_json: str) -> dict:
    """Bytes of one env's state for the config's task (traced with `eval_shape`: nothing is
    compiled or allocated), one device's memory and the device count, for the checks of
    task.num_envs (split evenly over the devices) and eval.num_envs before a run starts."""
    from jax_kernels.runtime import device_memory_bytes

    env = _make_task(json.loads(config_json))
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    per_env = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree.leaves(state))
    return dict(per_env_bytes=per_env, device_bytes=device_memory_bytes(), device_count=jax.device_count())


# Task keys of the training-only start curricula: training envs reset with them, evaluation
# envs and later phases without.
START_CURRICULA = ("pushed_start_fraction", "reach_start_fraction", "pregrasp_start_fraction", "held_start_fraction")


def _make_task(cfg: dict, training: bool = False):
    """The config's task; `training`: the training envs' variant (with the START_CURRICULA
    the config sets), else the one evaluation and later phases use."""
    task = cfg["task"]
    kwargs = {}
    if task.get("episode_length"):
        kwargs["episode_length"] = task["episode_length"]
    if task.get("depth_cameras"):
        kwargs["depth_size"] = task["depth_size"]
    if task.get("history_length"):
        kwargs["history_length"] = task["history_length"]
    if not task.get("approach_reward", True):  # the config allows false for the lift tasks only
        kwargs["approach_reward"] = False
    if task.get("grasp_shaping"):  # the config allows true for Pick Cube only
        kwargs["grasp_shaping"] = True
    if task.get("tcp_orientation_obs"):  # the config allows true for Pick Cube only
        kwargs["tcp_orientation_obs"] = True
    if task.get("maniskill_arm_gains"):  # the config allows true for the gripper tasks only
        kwargs["maniskill_arm_gains"] = True
    # Passed only off its default (the config allows that for Pick Cube and Pick YCB only), so
    # that the default builds the env make_env already memoised.
    if task.get("grasp_check", "force_direction") != "force_direction":
        kwargs["grasp_check"] = task["grasp_check"]
    if training:  # the config allows the curricula for some tasks' PPO only
        kwargs.update({key: float(task[key]) for key in START_CURRICULA if task.get(key)})
        # Passed only when moved (the config allows that for Pick Cube only), so that the
        # default builds the env make_env already memoised.
        if task.get("pushed_start_y") and tuple(task["pushed_start_y"]) != PUSHED_START_Y:
            kwargs["pushed_start_y"] = tuple(float(y) for y in task["pushed_start_y"])
    if cfg.get("randomization"):
        kwargs["randomization"] = cfg["randomization"]
    return make_env(task["name"], **kwargs)


def _to_numpy(tree) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in jax.device_get(tree).items()}


def _save_leaves(state, counters: dict[str, float], directory: str) -> None:
    """Every leaf of a training state (params, optimiser, env states, keys, replay buffer)
    and the trainer's host-side counters, as one fsynced .npz."""
    if jax.process_count() > 1:
        # Every process takes part in gathering the env shards of the other hosts; process 0
        # alone writes (the run directory is on a file system all hosts share).
        from jax.experimental import multihost_utils

        from jax_kernels.runtime import barrier

        leaves = [np.asarray(x) for x in multihost_utils.process_allgather(jax.tree.leaves(state), tiled=True)]
        if jax.process_index() == 0:
            _write_leaves(leaves, counters, directory, portable_mask(state))
        # Nobody goes on (and perhaps reads it back) before the file is complete.
        barrier("checkpoint written")
    else:
        _write_leaves(jax.tree.leaves(jax.device_get(state)), counters, directory, portable_mask(state))


def portable_mask(state) -> list[bool]:
    """Per leaf of `state` (in flatten order): whether a portable checkpoint keeps it,
    i.e. it lies under no `env_state` or replay `buffer` field."""
    paths = [path for path, _ in jax.tree_util.tree_flatten_with_path(state)[0]]
    return [
        not any(isinstance(k, jax.tree_util.GetAttrKey) and k.name in _NOT_PORTABLE for k in path) for path in paths
    ]


def _write_leaves(leaves, counters: dict[str, float], directory: str, portable: list[bool]) -> None:
    os.makedirs(directory, exist_ok=True)
    arrays = {f"leaf_{i:05d}": np.asarray(x) for i, x in enumerate(leaves)}
    counter_arrays = {f"counter_{k}": np.asarray(v) for k, v in counters.items()}
    kept = {k: v for (k, v), keep in zip(arrays.items(), portable) if keep}
    # Leaf names keep their index in the whole state, so a reader knows what is missing.
    for name, content in (
        (CHECKPOINT_FILE, {**arrays, **counter_arrays}),
        (PORTABLE_CHECKPOINT_FILE, {**kept, **counter_arrays, "num_leaves": np.asarray(len(leaves))}),
    ):
        with open(os.path.join(directory, name), "wb") as f:
            np.savez(f, **content)
            f.flush()
            os.fsync(f.fileno())


def _holds_only_portable(directory: str) -> bool:
    """The checkpoint in `directory` is `portable.npz` alone (its `state.npz` left behind)."""
    return not os.path.exists(os.path.join(directory, CHECKPOINT_FILE)) and os.path.exists(
        os.path.join(directory, PORTABLE_CHECKPOINT_FILE)
    )


def _load_leaves(state, directory: str, shardings=None, counter_names: tuple = ()):
    """(state with the stored leaves, counters); shapes and dtypes must match `state`'s.
    With `shardings` (a tree like the state's) the leaves are placed that way, else as
    `state`'s own leaves are. In a multi-process run process 0 alone reads the file and
    sends the values to the others (whose `directory` is not read); `counter_names` are
    the counters sent along."""
    leaves, treedef = jax.tree.flatten(state)
    portable = _holds_only_portable(directory)
    if portable and jax.process_count() > 1:
        raise ValueError(
            f"{directory}: holds only a portable checkpoint ({PORTABLE_CHECKPOINT_FILE}); "
            f"a multi-process run resumes from a full one ({CHECKPOINT_FILE})"
        )
    if portable:
        new, counters = _read_portable_leaves(leaves, portable_mask(state), directory)
    elif jax.process_count() > 1:
        from jax.experimental import multihost_utils

        if jax.process_index() == 0:
            new, counters = _read_leaves(leaves, directory)
        else:
            new = [np.zeros(x.shape, x.dtype) for x in leaves]
            counters = {}
        values = np.array([counters.get(k, np.nan) for k in counter_names], np.float64)
        new, values = multihost_utils.broadcast_one_to_all((new, values))
        new = [np.asarray(x) for x in new]
        counters = {k: float(v) for k, v in zip(counter_names, np.asarray(values)) if not np.isnan(v)}
    else:
        new, counters = _read_leaves(leaves, directory)
    if shardings is not None:
        return jax.device_put(jax.tree.unflatten(treedef, new), shardings), counters
    # Placed as the state it replaces: a committed leaf loaded uncommitted would make the
    # next call of every jitted function on the state compile a second program.
    placed = [
        jax.device_put(x, old.sharding) if getattr(old, "committed", False) else jax.device_put(x)
        for x, old in zip(new, leaves)
    ]
    return jax.tree.unflatten(treedef, placed), counters


def _stored_leaf(z, path: str, name: str, ref):
    x = z[name]
    if x.shape != ref.shape or x.dtype != ref.dtype:
        raise ValueError(f"{path}: {name} is {x.dtype}{x.shape}, expected {ref.dtype}{ref.shape}")
    return x


def _stored_counters(z) -> dict:
    counters = {k[len("counter_") :]: z[k].item() for k in z.files if k.startswith("counter_")}
    if "evaluations" in z.files:  # checkpoints before host counters had a prefix
        counters["evaluations"] = int(z["evaluations"])
    return counters


def _read_leaves(leaves, directory: str):
    path = os.path.join(directory, CHECKPOINT_FILE)
    with np.load(path) as z:
        stored = sorted(k for k in z.files if k.startswith("leaf_"))
        if len(stored) != len(leaves):
            raise ValueError(f"{path}: holds {len(stored)} arrays, this config's state has {len(leaves)}")
        new = [_stored_leaf(z, path, k, ref) for k, ref in zip(stored, leaves)]
        return new, _stored_counters(z)


def _read_portable_leaves(leaves, portable: list[bool], directory: str, from_full: bool = False):
    """`leaves` with every portable one replaced by its stored value; the others (env
    states, replay buffer) stay as given, i.e. as the trainer initialised them. Read from
    `portable.npz`, or with `from_full` from `state.npz`, whose other members are then
    never read (an .npz reads its members one by one)."""
    path = os.path.join(directory, CHECKPOINT_FILE if from_full else PORTABLE_CHECKPOINT_FILE)
    with np.load(path) as z:
        expected = [f"leaf_{i:05d}" for i, keep in enumerate(portable) if keep]
        stored = sorted(k for k in z.files if k.startswith("leaf_"))
        if from_full and len(stored) != len(leaves):
            raise ValueError(f"{path}: holds {len(stored)} arrays, this config's state has {len(leaves)}")
        if not from_full and (int(z["num_leaves"]) != len(leaves) or stored != expected):
            raise ValueError(
                f"{path}: a portable checkpoint of a state with {int(z['num_leaves'])} arrays "
                f"({len(stored)} kept), this config's state has {len(leaves)} ({len(expected)} portable)"
            )
        new = [_stored_leaf(z, path, f"leaf_{i:05d}", ref) if keep else ref for i, (keep, ref) in enumerate(zip(portable, leaves))]
        return new, _stored_counters(z)


def _data_parallel(init, key, num_envs: int):
    """The data-parallel layout of a trainer state `init(key)` builds: its per-env fields
    (`_PER_ENV`: `env_state` and, when fine-tuning, `held_z_hat`) split over the devices
    along the env axis, everything else replicated (see `runtime.data_shardings`).
    Returns (state shardings, replicated sharding)."""
    from jax_kernels.runtime import data_shardings, env_batch_shardings

    devices = jax.device_count()
    if num_envs % devices:
        raise ValueError(
            f"key `task.num_envs` = {num_envs} is not divisible by the {devices} devices of this run; "
            f"allowed: a multiple of {devices}"
        )
    _, replicated = data_shardings()
    shapes = jax.eval_shape(init, key)
    layout = jax.tree.map(lambda _: replicated, shapes)
    per_env = {name: env_batch_shardings(getattr(shapes, name)) for name in _PER_ENV if hasattr(shapes, name)}
    return layout.replace(**per_env), replicated


class _Trainer:
    """What every trainer shares: `state`, a jitted `_train_iteration`, `.npz` checkpoints
    of the whole state, and one fresh evaluation key per evaluation. A subclass's
    `_evaluation_calls(key)` lists the argument tuples of its jitted `_evaluate` that one
    evaluation makes."""

    # The thread compiling the evaluation beside the first training iteration; False once
    # there is none to wait for.
    _evaluation_compile: threading.Thread | None | bool = None

    def train_iteration(self) -> dict[str, np.ndarray]:
        self._start_evaluation_compile()
        self.state, metrics = self._train_iteration(self.state)
        return _to_numpy(metrics)

    def _start_evaluation_compile(self) -> None:
        """Once, before the first training iteration (later calls return at once):
        compiles the evaluation in a thread while the first training iteration compiles
        and runs, so that the first evaluation does not stop training to compile: on a GPU
        host each took 70-100 s (docs/benchmarks.md, forty-eighth session). The program is
        lowered here from the very arguments of the next evaluation (same shapes, shardings
        and weak types, so the evaluation finds the executable in jit's cache); only XLA's
        compile, which releases the GIL, runs in the thread. Off for several processes (they
        compile in step) and as `background_compile_enabled` says."""
        if self._evaluation_compile is not None:
            return
        self._evaluation_compile = False
        if self._abstract or jax.process_count() > 1 or not background_compile_enabled():
            return
        key = jax.random.fold_in(self._eval_key, self.evaluations)
        # The first call only: the deployment evaluation's three variants share its program
        # (their refresh interval and privileged switch are traced, not static).
        lowered = self._evaluate.lower(*self._evaluation_calls(key)[0])

        def compile_all() -> None:
            try:
                lowered.compile()
            except Exception as err:  # noqa: BLE001 - the evaluation compiles itself again and raises
                warnings.warn(f"compiling the evaluation in the background failed ({err}); it compiles when first used")

        thread = threading.Thread(target=compile_all, name="evaluation-compile", daemon=True)
        thread.start()
        # An exit during the first iteration waits for the compile rather than kill XLA in it.
        atexit.register(thread.join)
        self._evaluation_compile = thread

    def _await_evaluation_compile(self) -> None:
        """Before an evaluation: waits for the background compile; an evaluation that comes
        first (`eval`, a resume at an evaluation) compiles the program itself, so none starts."""
        if isinstance(self._evaluation_compile, threading.Thread):
            self._evaluation_compile.join()
        self._evaluation_compile = False

    def _evaluation_calls(self, key) -> list[tuple]:
        """The base policies' one call (PPO, SAC): the actor at the ramp's current point."""
        beta = self.env.rand.beta(self.state.iteration * self.env_steps_per_iteration)
        return [(self.state.actor_params, key, self.eval_envs, beta)]

    def evaluate(self) -> dict[str, np.ndarray]:
        """One evaluation on `eval.num_envs` fresh envs with a fresh key (the base
        policies' single call; `_DeploymentTrainer` makes three)."""
        self._await_evaluation_compile()
        (args,) = self._evaluation_calls(self._next_eval_key())
        return _to_numpy(self._evaluate(*args))

    def _build_data_parallel(self, init, train_iteration, num_envs: int, *init_args) -> None:
        """`state` from `init(self._train_key, *init_args)` and a jitted `_train_iteration`,
        both in the data-parallel layout (`_data_parallel`). The state is donated: each
        iteration updates env states, optimisers and any replay buffer in place. An abstract
        trainer keeps the state's shapes only (`load_parameters`)."""
        if self._abstract:
            self.state = jax.eval_shape(init, self._train_key, *init_args)
            return
        self._shardings, replicated = _data_parallel(lambda key: init(key, *init_args), self._train_key, num_envs)
        self._train_iteration = jax.jit(
            train_iteration, donate_argnums=0, out_shardings=(self._shardings, replicated)
        )
        self.state = jax.jit(init, out_shardings=self._shardings)(self._train_key, *init_args)
        if jax.process_count() > 1:
            # Every process compiles first, then all start stepping together.
            from jax_kernels.runtime import barrier

            self._train_iteration = self._train_iteration.lower(self.state).compile()
            barrier("train iteration compiled")

    def _next_eval_key(self) -> jax.Array:
        key = jax.random.fold_in(self._eval_key, self.evaluations)
        self.evaluations += 1
        return key

    def poison_parameters(self) -> None:
        """Fault injection (`train.inject_nonfinite_at`): the policy's parameters become NaN."""
        nan = lambda tree: jax.tree.map(lambda x: x * jnp.nan, tree)  # noqa: E731
        if hasattr(self.state, "actor_params"):
            self.state = self.state.replace(actor_params=nan(self.state.actor_params))
        elif hasattr(self.state, "sac"):
            self.state = self.state.replace(sac=self.state.sac.replace(actor_params=nan(self.state.sac.actor_params)))
        else:
            self.state = self.state.replace(adapter_vars=nan(self.state.adapter_vars))

    # Host-side attributes a resumed trainer needs besides `state` (all numbers).
    _counters = ("evaluations",)
    # Built with `abstract=True`: `state` is its shape tree (`jax.eval_shape`); nothing is
    # compiled, allocated or trained; `load_parameters` fills in what a later phase reads.
    _abstract = False
    # The state's layout over the devices (`_build_data_parallel`); None: default device.
    _shardings = None

    def save_checkpoint(self, directory: str) -> None:
        _save_leaves(self.state, {k: getattr(self, k) for k in self._counters}, directory)

    def load_checkpoint(self, directory: str) -> None:
        portable = _holds_only_portable(directory)
        self.state, counters = _load_leaves(self.state, directory, self._shardings, self._counters)
        for k in self._counters:
            if k in counters:
                setattr(self, k, type(getattr(self, k))(counters[k]))
        if portable and self._training_env is not None:
            self._redraw_env_states()

    # The env a base trainer's training envs reset with (None: a trainer whose fresh env
    # states already start where its ramp stands, or that has none).
    _training_env = None

    def _redraw_env_states(self) -> None:
        """A portable checkpoint holds no env states, so the trainer's own fresh ones stand,
        drawn at the ramp's start (beta 0): one rollout of a resumed late run would run on
        unrandomised envs. Draw them again, from their own keys, where the ramp stands now,
        and placed as the iteration's output places them (so nothing compiles twice)."""
        env = self._training_env
        beta = env.rand.beta(self.global_env_steps)
        layout = self._shardings.env_state if self._shardings is not None else None
        keys = self._env_states().key
        self._set_env_states(jax.jit(lambda k: batched_reset_at(env, k, beta), out_shardings=layout)(keys))

    # Where the training envs' states lie in `state` (Bi-GRASP keeps them inside its SAC state).
    def _env_states(self):
        return self.state.env_state

    def _set_env_states(self, env_state) -> None:
        self.state = self.state.replace(env_state=env_state)

    def load_parameters(self, directory: str) -> None:
        """Of an abstract trainer: every portable leaf of a checkpoint (full or portable) as
        host arrays: parameters, optimiser states, keys, iteration. Env states and the
        replay buffer are neither read nor built; they stay abstract. What a later phase
        takes from an earlier phase's checkpoint, at the cost of a few MB where the whole
        state is hundreds at GPU scale."""
        if not self._abstract:
            raise ValueError("load_parameters is for trainers built with abstract=True; use load_checkpoint")
        leaves, treedef = jax.tree.flatten(self.state)
        portable = portable_mask(self.state)
        from_full = os.path.exists(os.path.join(directory, CHECKPOINT_FILE))
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            # Process 0 alone reads the file, as `_load_leaves` does; the portable leaves travel.
            if jax.process_index() == 0:
                new, _ = _read_portable_leaves(leaves, portable, directory, from_full)
            else:
                new = [np.zeros(x.shape, x.dtype) if keep else x for x, keep in zip(leaves, portable)]
            sent = iter(multihost_utils.broadcast_one_to_all([x for x, keep in zip(new, portable) if keep]))
            new = [np.asarray(next(sent)) if keep else x for x, keep in zip(leaves, portable)]
        else:
            new, _ = _read_portable_leaves(leaves, portable, directory, from_full)
        self.state = jax.tree.unflatten(treedef, new)

    @property
    def policy_params(self):
        """The actor's parameters (what the adapter's deployment acts with)."""
        return self.state.actor_params

    @property
    def global_env_steps(self) -> int:
        """Env steps trained so far: where this phase's randomisation ramp stands."""
        return int(self.state.iteration) * self.env_steps_per_iteration


class PpoTrainer(_Trainer):
    """PPO on one task: jitted iteration, jitted evaluation."""

    def __init__(self, config_json: str, abstract: bool = False):
        cfg = json.loads(config_json)
        self.cfg = cfg
        self._abstract = abstract
        self.env = _make_task(cfg)
        # A second env object only where training resets differ from evaluation's; an
        # abstract trainer (later phases) needs shapes only, which both envs share.
        curriculum = any(cfg["task"].get(key) for key in START_CURRICULA)
        train_env = _make_task(cfg, training=True) if curriculum and not abstract else self.env
        self.ppo_cfg = _ppo_config(cfg)
        self.eval_envs = int(cfg["eval"]["num_envs"])
        self.actor, _, init, train_iteration, evaluate = make_ppo(
            train_env, self.ppo_cfg, env_layout=data_parallel_envs, eval_env=self.env
        )
        self._training_env = train_env
        seed = int(cfg["run"]["seed"])
        self._train_key, self._eval_key = jax.random.split(jax.random.PRNGKey(seed))
        self._build_data_parallel(init, train_iteration, self.ppo_cfg.num_envs)
        self._evaluate = jax.jit(evaluate, static_argnums=2)
        self.evaluations = 0

    @property
    def env_steps_per_iteration(self) -> int:
        return self.ppo_cfg.batch_size


class SacTrainer(_Trainer):
    """SAC on one task: jitted collect + updates per iteration over a device replay buffer."""

    def __init__(self, config_json: str, abstract: bool = False):
        cfg = json.loads(config_json)
        self.cfg = cfg
        self._abstract = abstract
        self.env = _make_task(cfg)
        self.sac_cfg = SacConfig.from_pipeline(cfg)
        self.eval_envs = int(cfg["eval"]["num_envs"])
        self.actor, _, init, train_iteration, evaluate = make_sac(self.env, self.sac_cfg, env_layout=data_parallel_envs)
        self._training_env = self.env
        seed = int(cfg["run"]["seed"])
        self._train_key, self._eval_key = jax.random.split(jax.random.PRNGKey(seed))
        self._build_data_parallel(init, train_iteration, self.sac_cfg.num_envs)
        self._evaluate = jax.jit(evaluate, static_argnums=2)
        self.evaluations = 0

    @property
    def env_steps_per_iteration(self) -> int:
        return self.sac_cfg.num_envs * self.sac_cfg.steps_per_iteration


class BigraspTrainer(BigraspKernels, _Trainer):
    """Bi-GRASP (report Algorithm 4): SAC on PEBBLE's state entropy, then on a reward
    ensemble learned from preference labels; the schedule and teacher live in Rust."""

    _counters = ("evaluations", "rounds", "recent_episode_return")

    def __init__(self, config_json: str, abstract: bool = False):
        self._abstract = abstract
        BigraspKernels.__init__(self, config_json, _make_task, abstract=abstract)
        self._training_env = self.env

    def train_iteration(self) -> dict[str, np.ndarray]:
        # The kernels' own iteration, with the base trainers' background compile of the
        # evaluation before the first (`_Trainer._start_evaluation_compile`).
        self._start_evaluation_compile()
        return BigraspKernels.train_iteration(self)

    def evaluate(self) -> dict[str, np.ndarray]:
        self._await_evaluation_compile()
        return BigraspKernels.evaluate(self)

    def _env_states(self):
        return self.state.sac.env_state

    def _set_env_states(self, env_state) -> None:
        self.state = self.state.replace(sac=self.state.sac.replace(env_state=env_state))


def make_trainer(config_json: str, abstract: bool = False):
    """The base-policy trainer the config names: Bi-GRASP with `preference.enabled`, else
    the learner of `train.algorithm`. `abstract`: see `_Trainer.load_parameters`."""
    cfg = json.loads(config_json)
    if (cfg.get("preference") or {}).get("enabled"):
        return BigraspTrainer(config_json, abstract)
    algorithm = cfg["train"].get("algorithm", "ppo")
    return {"ppo": PpoTrainer, "sac": SacTrainer}[algorithm](config_json, abstract)


class _DeploymentTrainer(_Trainer):
    """A phase whose evaluation is RMA's deployment evaluation (adaptation, fine-tuning).
    Subclasses set `env`, `base_env_steps`, `eval_envs`, `refresh_every` and a jitted
    `_evaluate(adapter_vars, params, key, num_envs, beta, refresh_every, privileged)`, and
    say which parameters are deployed and which are the privileged reference."""

    def _deployed_params(self):
        """(the policy deployed on z_hat, the reference acting with the encoder's z)."""
        raise NotImplementedError

    def _evaluation_calls(self, key) -> list[tuple]:
        """The three variants on the same envs (same key and beta), one program: the deployed
        policy on z_hat refreshed every step and every `refresh_every` steps, and the
        reference on the encoder's privileged z. All at the randomisation the base policy
        finished with."""
        beta = self.env.rand.beta(self.base_env_steps)
        policy_params, reference_params = self._deployed_params()
        adapter_vars = self.state.adapter_vars

        def call(params, refresh_every, privileged):
            return (adapter_vars, params, key, self.eval_envs, beta, refresh_every, privileged)

        return [call(policy_params, 1, False), call(policy_params, self.refresh_every, False), call(reference_params, 1, True)]

    def evaluate(self) -> dict[str, np.ndarray]:
        """`_evaluation_calls`' variants: the deployed policy's columns, then `async_` and
        `base_` ones."""
        self._await_evaluation_compile()
        calls = self._evaluation_calls(self._next_eval_key())
        deployed, asynchronous, reference = (_to_numpy(self._evaluate(*args)) for args in calls)
        out = dict(deployed)
        out.update({f"async_{k}": v for k, v in asynchronous.items()})
        out.update({f"base_{k}": v for k, v in reference.items()})
        return out


class AdaptTrainer(_DeploymentTrainer):
    """RMA adaptation phase over a frozen base policy (PPO or SAC, as `train.algorithm`
    says; loaded from its checkpoint directory).

    `evaluate` is the deployment evaluation: the policy acts with the adapter's z_hat
    only, refreshed every step (`success_once`, ...) and every `refresh_every` steps
    (`async_success_once`, ...); `base_success_once`, ... is the base policy with the
    encoder's z on the same envs, the reference the deployment gap is measured against.
    """

    def __init__(self, config_json: str, base_checkpoint_dir: str, abstract: bool = False):
        cfg = json.loads(config_json)
        if cfg["adaptation"]["use_depth"] and not cfg["task"].get("depth_cameras"):
            # The depth adapter's phases render the wrist cameras; the base phase, which never
            # reads them, need not have paid for them. Its observations are the same either way.
            cfg["task"]["depth_cameras"] = True
            config_json = json.dumps(cfg)
        self._abstract = abstract
        # The frozen base policy's parameters, read without building its envs or buffer.
        base = make_trainer(config_json, abstract=True)
        base.load_parameters(base_checkpoint_dir)
        self.env = base.env
        # The base policy's global env step, where its randomisation ramp ended up.
        self.base_env_steps = base.global_env_steps
        adapt = cfg["adaptation"]
        self.adapt_cfg = AdaptConfig(
            num_envs=int(cfg["task"]["num_envs"]),
            rollout_steps=int(adapt["rollout_steps"]),
            learning_rate=float(adapt["learning_rate"]),
            num_minibatches=int(adapt["num_minibatches"]),
            update_epochs=int(adapt["update_epochs"]),
            use_depth=bool(adapt["use_depth"]),
            ramp_start_step=self.base_env_steps if adapt["ramp"] == "continue" else 0,
        )
        self.refresh_every = int(adapt["refresh_every"])
        self.eval_envs = int(cfg["eval"]["num_envs"])
        latent_size = int(cfg["encoder"]["latent_size"])
        # The adapter and the frozen policy's module, kept for deployment rollouts (`export`).
        self.actor = base.actor
        self.adapter, init, train_iteration, evaluate = make_adaptation(
            self.env, base.actor, latent_size, self.adapt_cfg, env_layout=data_parallel_envs
        )
        policy_params = base.policy_params
        # PPO's privileged critic, where the fine-tuning phase (`FinetuneTrainer`) starts from.
        self.base_critic_params = getattr(base.state, "critic_params", None)
        del base
        key = jax.random.fold_in(jax.random.PRNGKey(int(cfg["run"]["seed"])), 1)
        self._train_key, self._eval_key = jax.random.split(key)
        # Laid out as the base trainers lay out theirs (the frozen policy's parameters, host
        # arrays here, replicated), so that evaluation shares the training iteration's env trace.
        self._build_data_parallel(init, train_iteration, self.adapt_cfg.num_envs, policy_params)
        self._evaluate = jax.jit(evaluate, static_argnums=3)
        self.evaluations = 0

    @property
    def env_steps_per_iteration(self) -> int:
        return self.adapt_cfg.batch_size

    def _deployed_params(self):
        # The frozen base policy is both the deployed policy and the privileged reference.
        return self.state.policy_params, self.state.policy_params


class FinetuneTrainer(_DeploymentTrainer):
    """RMA's optional third phase (report 4.1.5, 6.2): the PPO base policy fine-tuned while
    it acts on the frozen adapter's z_hat (`rma.finetune`). Built from the base policy's
    checkpoint (its privileged critic) and the adapter's (the adapter and the policy it
    was trained against); `[finetune]` sets its length and learning rate, `[ppo]` the rest.

    `evaluate` is the adaptation phase's deployment evaluation with the fine-tuned policy:
    z_hat only, refreshed every step (`success_once`, ...) and every `refresh_every` steps
    (`async_success_once`, ...); `base_success_once`, ... is the policy before fine-tuning
    with the encoder's z on the same envs, the privileged reference.
    """

    def __init__(self, config_json: str, base_checkpoint_dir: str, adapter_checkpoint_dir: str):
        cfg = json.loads(config_json)
        if cfg["train"].get("algorithm", "ppo") != "ppo":
            raise ValueError("fine-tuning against the adapter needs a PPO base policy (train.algorithm = \"ppo\")")
        # The adapter and the frozen parts, read without building the adaptation's envs.
        adapt = AdaptTrainer(config_json, base_checkpoint_dir, abstract=True)
        adapt.load_parameters(adapter_checkpoint_dir)
        self.env, self.actor, self.adapter, self.adapt_cfg = adapt.env, adapt.actor, adapt.adapter, adapt.adapt_cfg
        self.base_env_steps, self.refresh_every = adapt.base_env_steps, adapt.refresh_every
        self.eval_envs = adapt.eval_envs
        # The deployment evaluation, compiled as the adaptation phase compiles it.
        self._evaluate = adapt._evaluate
        self.ppo_cfg = dataclasses.replace(_ppo_config(cfg), learning_rate=float(cfg["finetune"]["learning_rate"]))
        _, critic, _, _, _ = make_ppo(self.env, self.ppo_cfg)
        init, train_iteration = make_finetune(
            self.env,
            self.actor,
            critic,
            self.adapter,
            self.ppo_cfg,
            use_depth=self.adapt_cfg.use_depth,
            ramp_start_step=self.base_env_steps,
            refresh_every=int(cfg["finetune"]["refresh_every"]),
        )
        frozen = (adapt.state.policy_params, adapt.base_critic_params, adapt.state.adapter_vars)
        del adapt
        key = jax.random.fold_in(jax.random.PRNGKey(int(cfg["run"]["seed"])), 2)
        self._train_key, self._eval_key = jax.random.split(key)
        self._build_data_parallel(init, train_iteration, self.ppo_cfg.num_envs, *frozen)
        self.evaluations = 0

    @property
    def env_steps_per_iteration(self) -> int:
        return self.ppo_cfg.batch_size

    def _deployed_params(self):
        return self.state.actor_params, self.state.base_actor_params


def render_pair(config_json: str, size: int) -> tuple[bytes, bytes]:
    """PNGs of two differently seeded start states of the config's task
    (`bigrasp-pipeline vlm-check`). Start states only: an endpoint check needs a real
    pair of the task's images, not motion, and no env step means no MJX step to compile
    (about 30 s on a small CPU)."""
    from jax_kernels.preference.trainer import encode_png

    env = _make_task(json.loads(config_json))
    camera = env.scene_camera(int(size), int(size))

    # One jitted program: run eagerly, the MJX reset dispatches (and compiles) op by op.
    @jax.jit
    def render(key):
        states = jax.vmap(env.reset)(jax.random.split(key, 2))
        return jax.vmap(lambda s: env.render_rgb(camera, s))(states)

    images = np.asarray(render(jax.random.PRNGKey(0)))
    return encode_png(images[0]), encode_png(images[1])


def bench(config_json: str, iterations: int, parts: str = "both") -> dict:
    """env-steps/s of (a) physics with random actions and (b) the full training iteration of
    `train.algorithm`: PPO's rollout + update, or SAC's collect + gradient updates (timed
    only once the buffer holds `sac.learning_starts`, so every timed iteration updates).
    `parts`: "both", "physics" (a only) or "loop" (b only, no physics program to compile)."""
    if parts not in ("both", "physics", "loop"):
        raise ValueError(f"bench parts must be both, physics or loop, got {parts!r}")
    cfg = json.loads(config_json)
    env = _make_task(cfg)
    n = int(cfg["task"]["num_envs"])
    steps = int(cfg["ppo"]["rollout_steps"])
    result = dict(
        task=env.spec.name,
        num_envs=n,
        iterations=iterations,
        steps_per_iteration=n * steps,
        device=device_description(),
        randomization=bool(env.rand.enabled),
        depth_cameras=getattr(env, "depth", None) is not None,
        jax_version=jax.__version__,
    )
    if parts != "loop":
        result.update(_bench_physics(env, n, steps, iterations))
    if parts == "physics":
        return result
    if cfg["train"].get("algorithm", "ppo") == "sac":
        return dict(result, **_bench_sac(config_json, iterations))
    trainer = PpoTrainer(config_json)
    ppo_compile, _ = _run_iterations(trainer, 1)
    ppo_s, _ = _run_iterations(trainer, iterations)
    return dict(result, loop="ppo", ppo_env_steps_per_s=iterations * n * steps / ppo_s, ppo_compile_s=ppo_compile)


def _bench_physics(env, n: int, steps: int, iterations: int) -> dict:
    """The physics part of `bench`: `steps` batched steps with random actions per iteration."""
    v_step = batched_step(env)

    def physics(env_state, key):
        def body(s, k):
            a = jax.random.uniform(k, (n, env.spec.action_size), minval=-1.0, maxval=1.0)
            return v_step(s, a), None

        s, _ = jax.lax.scan(body, env_state, jax.random.split(key, steps))
        return s

    physics = jax.jit(physics, donate_argnums=0)
    # With randomisation enabled, bench at the end of the ramp (every range at full width).
    full_beta = env.rand.beta(np.iinfo(np.int64).max)
    # The trainers' reset program: its states are placed as `physics` returns them. A jitted
    # `vmap(env.reset)` gave uncommitted arrays, so the first timed call compiled a second
    # program (inside the timing: the forty-second session's 56k rows against 90k).
    env_state = jax.jit(lambda keys: batched_reset_at(env, keys, full_beta))(jax.random.split(jax.random.PRNGKey(0), n))
    t0 = time.perf_counter()
    env_state = jax.block_until_ready(physics(env_state, jax.random.PRNGKey(1)))
    physics_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(iterations):
        env_state = physics(env_state, jax.random.PRNGKey(2 + i))
    jax.block_until_ready(env_state)
    physics_s = time.perf_counter() - t0
    del env_state
    return dict(
        physics_env_steps_per_s=iterations * n * steps / physics_s,
        physics_compile_s=physics_compile,
        # One, or the timing above included a compile (jit's cache size: private, hence getattr).
        physics_programs_compiled=getattr(physics, "_cache_size", lambda: None)(),
    )


def _run_iterations(trainer, count: int) -> tuple[float, dict]:
    """Seconds for `count` jitted iterations of `trainer` (dispatched back to back, one
    sync at the end) and the last iteration's metrics."""
    t0 = time.perf_counter()
    for _ in range(count):
        trainer.state, metrics = trainer._train_iteration(trainer.state)
    jax.block_until_ready(metrics)
    return time.perf_counter() - t0, metrics


def _bench_sac(config_json: str, iterations: int) -> dict:
    """The SAC loop's part of `bench`: the plain SAC iteration of the config (no reward
    model: Bi-GRASP's relabelling and reward fits come once per query round on top)."""
    trainer = SacTrainer(config_json)
    cfg = trainer.sac_cfg
    # Untimed: the compile iteration and any before the buffer reaches learning_starts.
    warmup = max(1, math.ceil(cfg.update_threshold / cfg.transitions_per_iteration))
    sac_compile, _ = _run_iterations(trainer, warmup)
    sac_s, metrics = _run_iterations(trainer, iterations)
    return dict(
        loop="sac",
        sac_env_steps_per_s=iterations * cfg.transitions_per_iteration / sac_s,
        sac_transitions_per_iteration=cfg.transitions_per_iteration,
        sac_updates_per_iteration=int(np.asarray(metrics["updates_applied"])),
        sac_batch_size=cfg.batch_size,
        sac_warmup_iterations=warmup,
        sac_compile_s=sac_compile,
    )
