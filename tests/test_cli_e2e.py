"""End to end through the real CLI: Rust orchestrator -> pyo3 -> JAX/MJX kernels -> Arrow files."""

from __future__ import annotations

import json
import math
import os
import pathlib
import shutil
import subprocess
import sys

import polars as pl
import pyarrow as pa
import pyarrow.ipc as ipc
import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
CLI = str(pathlib.Path(sys.executable).parent / "bigrasp-pipeline")

METRIC_COLUMNS = {
    "iteration": pa.int64(),
    "env_steps": pa.int64(),
    "wall_time_s": pa.float64(),
    "iteration_time_s": pa.float64(),
    "env_steps_per_s": pa.float64(),
    "success_once": pa.float64(),
    "episode_return": pa.float64(),
    "pg_loss": pa.float64(),
    "v_loss": pa.float64(),
    "approx_kl": pa.float64(),
    "reward_mean": pa.float64(),
    "stage_mean": pa.float64(),
    "stage_max": pa.float64(),
}
EVAL_COLUMNS = {
    "iteration": pa.int64(),
    "env_steps": pa.int64(),
    "num_envs": pa.int64(),
    "success_once": pa.float64(),
    "success_at_end": pa.float64(),
    "episode_return": pa.float64(),
    "episode_return_std": pa.float64(),
    "episode_length": pa.float64(),
    "stage_reached": pa.float64(),
}


def cli(*args, check=True, env=None):
    proc = subprocess.run([CLI, *args], cwd=ROOT, capture_output=True, text=True, timeout=900, env=env)
    if check and proc.returncode != 0:
        raise AssertionError(f"{args} exited {proc.returncode}\nstdout:{proc.stdout}\nstderr:{proc.stderr}")
    return proc


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "smoke"
    proc = cli("--quiet", "--json", "run", "pipelines/smoke.toml", "--out", str(out))
    return out, json.loads(proc.stdout.strip().splitlines()[-1])


def test_run_writes_metrics_eval_checkpoints_and_summary(smoke_run):
    out, summary = smoke_run
    assert summary["iterations"] == 3 and summary["env_steps"] == 240
    assert summary["interrupted"] is False
    assert summary["env_steps_per_s"] > 0
    for name in ["config.toml", "metrics.arrow", "eval.arrow", "summary.json", "run.log"]:
        assert (out / name).is_file(), name
    for ckpt in ["best", "latest"]:
        assert (out / "checkpoints" / ckpt / "manifest.json").is_file()
        assert (out / "checkpoints" / ckpt / "state.npz").stat().st_size > 0
    assert "run started" in (out / "run.log").read_text()


def _assert_schema_and_finite(table: pa.Table, columns: dict, rows: int):
    assert table.num_rows == rows
    for name, dtype in columns.items():
        assert name in table.column_names, name
        assert table.schema.field(name).type == dtype, name
    for name in table.column_names:
        if pa.types.is_floating(table.schema.field(name).type):
            values = table.column(name).to_pylist()
            assert all(math.isfinite(v) for v in values), (name, values)


def test_metrics_file_schema_and_values(smoke_run):
    out, _ = smoke_run
    table = ipc.open_file(out / "metrics.arrow").read_all()
    _assert_schema_and_finite(table, METRIC_COLUMNS, rows=3)
    assert table.column("iteration").to_pylist() == [1, 2, 3]
    assert table.column("env_steps").to_pylist() == [80, 160, 240]
    # smoke.toml ramps the randomisation over steps 0..160 (iteration k starts at step 80 (k - 1)).
    assert table.column("rand_beta").to_pylist() == [0.0, 0.5, 1.0]
    # Every step reaches a reward stage (Pick Cube's are 1..6).
    stages = table.column("stage_max").to_pylist()
    assert all(1.0 <= s <= 6.0 for s in stages), stages
    assert all(1.0 <= m <= s for m, s in zip(table.column("stage_mean").to_pylist(), stages))
    df = pl.read_ipc(out / "metrics.arrow")
    assert df.height == 3 and df["env_steps_per_s"].min() > 0
    # smoke.toml starts the grippers (2 of 16 actions) at std 1, the rest at exp(-0.5);
    # three small updates move them little.
    grip, std = table.column("gripper_action_std").to_pylist(), table.column("action_std").to_pylist()
    assert all(abs(g - 1.0) < 0.05 for g in grip), grip
    assert all(abs(s - (14 * math.exp(-0.5) + 2) / 16) < 0.05 for s in std), std


def test_eval_file_schema_and_values(smoke_run):
    out, summary = smoke_run
    table = ipc.open_file(out / "eval.arrow").read_all()
    _assert_schema_and_finite(table, EVAL_COLUMNS, rows=2)
    assert table.column("iteration").to_pylist() == [2, 3]
    assert table.column("num_envs").to_pylist() == [8, 8]
    for v in table.column("success_once").to_pylist():
        assert 0.0 <= v <= 1.0
    assert table.column("episode_length").to_pylist() == [20.0, 20.0]
    # Every episode reaches at least Pick Cube's first stage (1..6).
    assert all(1.0 <= v <= 6.0 for v in table.column("stage_reached").to_pylist())
    assert summary["final_eval"]["iteration"] == 3
    # `best`: the highest (success_once, success_at_end), the earlier on a full tie; both
    # evaluations come at or after smoke.toml's randomisation end (160 steps).
    best = None
    for row in table.to_pylist():
        if best is None or (row["success_once"], row["success_at_end"]) > (best["success_once"], best["success_at_end"]):
            best = row
    assert summary["best_eval"]["iteration"] == best["iteration"]
    assert summary["best_success_once"] == best["success_once"]
    manifest = json.loads((out / "checkpoints" / "best" / "manifest.json").read_text())
    assert manifest["iteration"] == best["iteration"] and manifest["best_eval"] == summary["best_eval"]


def test_resolved_config_is_complete(smoke_run):
    out, _ = smoke_run
    text = (out / "config.toml").read_text()
    for key in ["[run]", "[task]", "[ppo]", "[train]", "[eval]", "gamma = 0.8", "num_envs = 8"]:
        assert key in text, key


def test_resolve_config_fills_in_what_an_older_config_lacks(smoke_run, tmp_path):
    """`bigrasp.resolve_config` (for scripts reading a run's config.toml) resolves as
    `run` does: a key the file lacks gets its default, overrides are validated."""
    from bigrasp import resolve_config

    out, _ = smoke_run
    resolved = resolve_config(out / "config.toml")
    assert resolved["train"]["checkpoint_min_interval_s"] == 0.0  # smoke.toml sets it
    older = tmp_path / "config.toml"
    text = (out / "config.toml").read_text()
    older.write_text("\n".join(l for l in text.splitlines() if not l.startswith("checkpoint_min_interval_s")))
    assert resolve_config(older)["train"]["checkpoint_min_interval_s"] == 30.0
    assert resolve_config(older, ["train.checkpoint_every=7"])["train"]["checkpoint_every"] == 7
    with pytest.raises(ValueError, match="train.checkpoint_min_interval_s"):
        resolve_config(older, ["train.checkpoint_min_interval_s=-1"])


def test_inspect_reads_the_run(smoke_run):
    out, _ = smoke_run
    info = json.loads(cli("--json", "inspect", str(out)).stdout)
    assert info["iterations_done"] == 3 and info["task"] == "two_robot_pick_cube"
    assert info["checkpoints"] == ["best", "latest"]
    assert len(info["evaluations"]) == 2


def test_a_gpu_run_evaluated_without_a_gpu_says_how_to_use_the_cpu(smoke_run, tmp_path):
    """`eval` of a run, here one whose config names the GPU (as a run copied from the GPU
    machine): without CUDA a clear error, with BIGRASP_PLATFORM=cpu an evaluation."""
    out, _ = smoke_run
    moved = tmp_path / "gpu_run"
    shutil.copytree(out, moved)
    config = moved / "config.toml"
    config.write_text(config.read_text().replace('platform = "cpu"', 'platform = "gpu"'))
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_PLATFORMS", "BIGRASP_PLATFORM")}
    proc = cli("--quiet", "eval", str(moved), "--checkpoint", "latest", check=False, env=env)
    if proc.returncode == 0:
        pytest.skip("this machine has a CUDA GPU")
    first = proc.stderr.splitlines()[0]
    assert 'run.platform is "gpu" but JAX has no usable CUDA backend' in first, proc.stderr
    assert "BIGRASP_PLATFORM=cpu" in first and first.count("run.platform is") == 1, first
    env["BIGRASP_PLATFORM"] = "cpu"
    result = json.loads(cli("--quiet", "--json", "eval", str(moved), "--checkpoint", "latest", env=env).stdout)
    assert result["checkpoint"] == "latest" and result["num_envs"] == 8
    assert 0.0 <= result["success_once"] <= 1.0 and math.isfinite(result["episode_return"])


def test_tasks_lists_every_task_with_sizes():
    tasks = {t["name"]: t for t in json.loads(cli("--json", "tasks").stdout)}
    sizes = {
        name: (t["episode_length"], t["observation_size"], t["action_size"], t["privileged_size"])
        for name, t in tasks.items()
    }
    assert sizes == {
        "two_robot_pick_cube": (100, 61, 16, 0),
        "two_robot_pick_ycb": (50, 68, 16, 11),
        "two_robot_lift_ycb": (50, 68, 16, 11),
        "two_robot_stack_cube": (100, 76, 16, 14),
        "two_robot_lift_ycb_drawer": (100, 68, 16, 11),
        "two_robot_push_box": (16, 55, 6, 18),
        "two_robot_push_box_y": (16, 55, 6, 18),
    }


@pytest.mark.parametrize(
    "override, message",
    [
        ("ppo.gamma=3", "key `ppo.gamma` = 3 is out of range; allowed: 0 to 1"),
        ("ppo.learning_rat=0.1", "unknown field `learning_rat`"),
        ("task.num_envs=many", "key `task.num_envs`"),
        ("task.name=no_such_task", "key `task.name` = \"no_such_task\" is not a known task; allowed: two_robot_lift_ycb, two_robot_lift_ycb_drawer, two_robot_pick_cube, two_robot_pick_ycb, two_robot_push_box, two_robot_push_box_y, two_robot_stack_cube"),
        ("encoder.enabled=true", "key `encoder.enabled` = true, but task `two_robot_pick_cube` has no privileged vector"),
        ("task.approach_reward=false", "key `task.approach_reward` = false is out of range; allowed: true"),
        # 262144 envs of about 50 KiB (x3 during a step) want about 37 GiB: more than any CI machine has.
        ("task.num_envs=262144", "key `task.num_envs` = 262144 does not fit in memory"),
    ],
)
def test_bad_config_exits_2_and_creates_nothing(tmp_path, override, message):
    out = tmp_path / "never"
    proc = cli("run", "pipelines/smoke.toml", "--out", str(out), "--set", override, check=False)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr, proc.stderr
    assert "pipelines/smoke.toml" in proc.stderr
    assert not out.exists()


def test_a_bad_background_compile_setting_stops_run_before_it_writes(tmp_path):
    out = tmp_path / "never"
    env = dict(os.environ, BIGRASP_BACKGROUND_COMPILE="yes")
    proc = cli("run", "pipelines/smoke.toml", "--out", str(out), check=False, env=env)
    assert proc.returncode != 0
    assert "BIGRASP_BACKGROUND_COMPILE='yes': expected 0 or 1" in proc.stderr.splitlines()[0], proc.stderr
    assert not out.exists()


def test_missing_run_dir_is_a_clear_error(tmp_path):
    proc = cli("inspect", str(tmp_path / "nope"), check=False)
    assert proc.returncode == 2
    assert "no such run directory" in proc.stderr




# Trains the first iterations of a run directory's resolved config with the trainer
# alone (no CLI) and prints their metrics and the device count; with argv[3] = "eval",
# then evaluates once and prints the evaluation's means and how many times the task's
# `advance` (its step without the reset) was traced before and after it (the Python
# body runs once per trace) and how many XLA compiles (or compilation-cache reads) the
# evaluation itself made.
_TRAIN_ITERATIONS = """
import importlib, json, sys, tomllib
from jax_kernels.runtime import configure
configure("cpu")
import jax
import numpy as np
from jax import monitoring
compiles = []
def on_duration(event, seconds, **kwargs):
    if event in ("/jax/core/compile/backend_compile_duration", "/jax/compilation_cache/cache_retrieval_time_sec"):
        compiles.append(event)
monitoring.register_event_duration_secs_listener(on_duration)
from jax_kernels.api import make_trainer
from jax_kernels.envs import _REGISTRY
with open(sys.argv[1], "rb") as f:
    cfg = tomllib.load(f)
_, module, cls, *_ = _REGISTRY[cfg["task"]["name"]]
env_class = getattr(importlib.import_module(module), cls)
traces, advance = [], env_class.advance
def counting_advance(self, *args, **kwargs):
    traces.append(1)
    return advance(self, *args, **kwargs)
env_class.advance = counting_advance
trainer = make_trainer(json.dumps(cfg))
rows = [{k: float(v) for k, v in trainer.train_iteration().items()} for _ in range(int(sys.argv[2]))]
out = dict(devices=jax.device_count(), rows=rows)
if sys.argv[3:] == ["eval"]:
    before, compiled_before = len(traces), len(compiles)
    out["eval"] = {k: float(np.mean(v)) for k, v in trainer.evaluate().items()}
    out["step_traces"] = [before, len(traces)]
    out["evaluation_compiles"] = len(compiles) - compiled_before
print(json.dumps(out))
"""


def _assert_reference_rows(rows, reference) -> None:
    """`rows` are the first metrics rows of `reference`'s 1-device run, to 1e-4 relative."""
    with ipc.open_file(reference / "metrics.arrow") as f:
        want = f.read_all().to_pylist()[: len(rows)]
    assert len(want) == len(rows)
    for got, row in zip(rows, want):
        assert got.keys() <= row.keys() and len(got) > 5
        for k, v in got.items():
            assert v == pytest.approx(row[k], rel=1e-4, abs=1e-6), (k, v, row[k])


def run_on_devices(devices: int, reference, iterations: int = 2, evaluate: bool = False) -> None:
    """Train `reference`'s config for a few iterations with the env batch split over
    `devices` CPU devices (XLA's host-platform device count) and assert the metrics are
    the 1-device run's: the envs step independently and only the gradient and metric
    reductions change their summation order, so they agree to 1e-4 relative.
    `evaluate`: then evaluate once, split over the devices too, and assert it is the
    reference's first evaluation (made after `iterations`) and that it reused the
    training iteration's trace of the env step. The evaluation is compiled in the
    background beside the first iteration (`BIGRASP_BACKGROUND_COMPILE=1`, off on the
    CPU by default, so the reference's was not): it must compile nothing when it runs."""
    import os

    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}")
    if evaluate:
        env["BIGRASP_BACKGROUND_COMPILE"] = "1"
    proc = subprocess.run(
        [sys.executable, "-c", _TRAIN_ITERATIONS, str(reference / "config.toml"), str(iterations), *(["eval"] if evaluate else [])],
        cwd=ROOT, capture_output=True, text=True, timeout=900, env=env,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["devices"] == devices
    assert len(result["rows"]) == iterations
    _assert_reference_rows(result["rows"], reference)
    if evaluate:
        with ipc.open_file(reference / "eval.arrow") as f:
            first = f.read_all().to_pylist()[0]
        assert first["iteration"] == iterations
        for k in ("episode_return", "success_once", "success_at_end", "episode_length"):
            assert result["eval"][k] == pytest.approx(first[k], rel=1e-4, abs=1e-6), (k, result["eval"][k], first[k])
        traced_in_training, after_eval = result["step_traces"]
        assert traced_in_training >= 1 and after_eval == traced_in_training, result["step_traces"]
        assert result["evaluation_compiles"] == 0, "the evaluation compiled again after its background compile"


# The same across processes (multi-host, issue 9): BIGRASP_COORDINATOR & co. join this
# process to the others; it trains 2 iterations, checkpoints into argv[3] + its process
# index (process 0 alone writes), every process loads process 0's, then trains 1 more.
_TRAIN_ACROSS_PROCESSES = """
import json, os, sys, tomllib
from jax_kernels.runtime import configure, process_info
configure("cpu")
import jax
from jax_kernels.api import make_trainer
with open(sys.argv[1], "rb") as f:
    trainer = make_trainer(json.dumps(tomllib.load(f)))
rows = [{k: float(v) for k, v in trainer.train_iteration().items()} for _ in range(2)]
index, count = process_info()
trainer.save_checkpoint(sys.argv[2] + str(index))
trainer.load_checkpoint(sys.argv[2] + "0")
rows.append({k: float(v) for k, v in trainer.train_iteration().items()})
print(json.dumps(dict(devices=jax.device_count(), process=index, processes=count, rows=rows)))
"""


def _run_processes(command, count: int = 2, devices_each: int = 2):
    """Run `command` in `count` processes joined by jax.distributed (gloo on CPU), each with
    `devices_each` host devices; returns their stdout once all exit 0."""
    import os
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = []
    for index in range(count):
        env = dict(
            os.environ,
            XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices_each}",
            BIGRASP_COORDINATOR=f"127.0.0.1:{port}",
            BIGRASP_NUM_PROCESSES=str(count),
            BIGRASP_PROCESS_ID=str(index),
        )
        procs.append(subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env))
    outputs = [p.communicate(timeout=900) for p in procs]
    for p, (_, err) in zip(procs, outputs):
        assert p.returncode == 0, err[-3000:]
    return [out for out, _ in outputs]


def test_two_processes_give_the_one_device_metrics_and_one_checkpoint(smoke_run, tmp_path):
    """Multi-host data parallelism on one machine: 2 processes x 2 CPU devices joined by
    jax.distributed (gloo) train the smoke config like 1 device does, through a checkpoint
    that process 0 alone writes and reads, sending it to the other."""
    reference, _ = smoke_run
    command = [sys.executable, "-c", _TRAIN_ACROSS_PROCESSES, str(reference / "config.toml"), str(tmp_path / "ckpt")]
    results = [json.loads(out.strip().splitlines()[-1]) for out in _run_processes(command)]
    assert [(r["process"], r["processes"], r["devices"]) for r in results] == [(0, 2, 4), (1, 2, 4)]
    assert (tmp_path / "ckpt0" / "state.npz").is_file()
    assert not (tmp_path / "ckpt1").exists(), "only process 0 writes checkpoints"
    for r in results:
        _assert_reference_rows(r["rows"], reference)


def test_four_host_devices_give_the_one_device_metrics(smoke_run, tmp_path):
    """Data parallel PPO (issue 9), training and evaluation; a batch that does not split
    evenly is refused."""
    import os

    reference, _ = smoke_run
    run_on_devices(4, reference, evaluate=True)
    # 8 envs do not split over 3 devices: refused before anything is written.
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=3")
    proc = subprocess.run(
        [CLI, "run", "pipelines/smoke.toml", "--out", str(tmp_path / "three")],
        cwd=ROOT, capture_output=True, text=True, timeout=900, env=env,
    )
    assert proc.returncode == 2 and "key `task.num_envs` = 8 is not divisible by the 3 devices" in proc.stderr, proc.stderr
    assert not (tmp_path / "three").exists()
