"""Shared fixtures: one JAX set-up per session and compiled functions reused across tests."""

from __future__ import annotations

import json
import os
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
os.environ.setdefault("BIGRASP_JAX_CACHE", str(ROOT / ".cache" / "jax"))
# The suite is dominated by XLA compiling MJX steps for tiny batches: skipping the CPU
# backend's optimisation passes compiles about a third faster and the few hundred steps
# a test runs barely notice; the older (non-MLIR) fusion emitters and LLVM without its
# expensive passes compile about a fifth faster again and run as fast. Inherited by the
# CLI subprocesses of the end-to-end tests.
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    flags = (
        " --xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
        " --xla_llvm_disable_expensive_passes=true"
    )
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + flags).strip()

from jax_kernels.runtime import configure  # noqa: E402

configure("cpu")

# Proprioception history kept by the Pick YCB fixture (the RMA adapter reads 50 steps).
HISTORY_LENGTH = 50
# Long enough for the history and rollout tests, short enough for cheap evaluations.
PICK_YCB_EPISODE = 60


@pytest.fixture(scope="session")
def pick_cube_env():
    from jax_kernels.envs import make_env

    return make_env("two_robot_pick_cube", episode_length=6)


@pytest.fixture(scope="session")
def batched(pick_cube_env):
    """jit(vmap(reset)) and jit(vmap(step)) for a batch of 4, compiled once per session."""
    import jax

    return jax.jit(jax.vmap(pick_cube_env.reset)), jax.jit(jax.vmap(pick_cube_env.step))


@pytest.fixture(scope="session")
def pick_ycb_env():
    from jax_kernels.envs import make_env

    return make_env("two_robot_pick_ycb", episode_length=PICK_YCB_EPISODE, history_length=HISTORY_LENGTH)


@pytest.fixture(scope="session")
def ycb_batched(pick_ycb_env):
    import jax

    return jax.jit(jax.vmap(pick_ycb_env.reset)), jax.jit(jax.vmap(pick_ycb_env.step))


def _shared_root(tmp_path_factory) -> pathlib.Path:
    """The temp folder every xdist worker of this session shares (one worker's parent)."""
    root = tmp_path_factory.getbasetemp()
    return root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root


def _make_smoke_bigrasp_run(root: pathlib.Path) -> None:
    """Runs `pipelines/smoke_bigrasp.toml` into root/smoke_bigrasp_run unless a finished
    run is there, under an flock that the other workers (and this one's fixture) wait on."""
    import fcntl

    from test_cli_e2e import cli

    out = root / "smoke_bigrasp_run"
    with open(root / "smoke_bigrasp_run.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (out / "summary.json").is_file():
            # Its evaluations compiled beside the first iteration, as on a GPU (off on the CPU
            # by default), so that the tests of this run test that too.
            env = dict(os.environ, BIGRASP_BACKGROUND_COMPILE="1")
            proc = cli("--quiet", "--json", "run", "pipelines/smoke_bigrasp.toml", "--out", str(out), env=env)
            (root / "smoke_bigrasp_run.stdout").write_text(proc.stdout)


def pytest_collection_finish(session):
    """Starts the shared smoke Bi-GRASP run at once, in a thread of the first worker to get
    here, when a collected test needs it. Made on first use instead, it kept the other
    worker idle on its lock for about 90 s of the suite (forty-sixth session)."""
    if session.config.option.collectonly:
        return
    if not any("smoke_bigrasp_run" in getattr(item, "fixturenames", ()) for item in session.items):
        return
    import threading

    root = _shared_root(session.config._tmp_path_factory)  # what the `tmp_path_factory` fixture returns
    try:  # only the first worker to create the marker starts the run
        os.close(os.open(root / "smoke_bigrasp_run.started", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return

    def run():
        try:
            _make_smoke_bigrasp_run(root)
        except Exception:  # the fixture runs it again and reports the failure on its test
            pass

    threading.Thread(target=run, name="smoke_bigrasp_run", daemon=True).start()


@pytest.fixture(scope="session")
def smoke_bigrasp_run(tmp_path_factory):
    """One finished `pipelines/smoke_bigrasp.toml` run (pretraining, base, preferences,
    adaptation) shared by every test that reads a run directory: made once per test
    session, across xdist workers, started as soon as the tests are collected."""
    root = _shared_root(tmp_path_factory)
    _make_smoke_bigrasp_run(root)
    summary = json.loads((root / "smoke_bigrasp_run.stdout").read_text().strip().splitlines()[-1])
    return root / "smoke_bigrasp_run", summary


@pytest.fixture(scope="session")
def base_trainer(smoke_bigrasp_run):
    """The smoke Bi-GRASP run's `best` checkpoint in the trainer its config names (as the
    export loads it). A test that changes its state loads the checkpoint again after."""
    import tomllib

    from jax_kernels.api import make_trainer

    run, _ = smoke_bigrasp_run
    cfg = tomllib.loads((run / "config.toml").read_text())
    trainer = make_trainer(json.dumps(cfg))
    trainer.load_checkpoint(str(run / "checkpoints" / "best"))
    return trainer
