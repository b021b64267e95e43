"""Crash safety (issue 8): runs killed with SIGKILL or stopped with SIGINT / SIGTERM go on
with `run --resume` and end with exactly the metrics of an uninterrupted run.

On CPU, XLA is deterministic for a fixed program, and a resumed run restores every
leaf of the training state (params, optimisers, env states, PRNG keys, replay buffer,
reward ensemble) and the host counters (evaluation keys, query rounds, the scripted
teacher's random stream), so the comparison is bit for bit: every column but the
timing ones."""

from __future__ import annotations

import json
import math
import os
import random
import signal
import subprocess
import time

import pyarrow as pa
import pyarrow.ipc as ipc
import pytest

from test_cli_e2e import CLI, ROOT, cli

TIMING = {"wall_time_s", "iteration_time_s", "env_steps_per_s"}
# 12 short PPO iterations, checkpoints every 4: long enough to kill in the middle.
ITERATIONS = 12
PPO_ARGS = ["--set", f"train.total_env_steps={ITERATIONS * 80}", "--set", "train.checkpoint_every=4", "--set", "eval.every=5"]


def read_rows(path) -> list[dict]:
    """Rows of an Arrow IPC file, also one whose writer was killed (no footer yet)."""
    data = path.read_bytes()
    try:
        return ipc.open_file(pa.py_buffer(data)).read_all().to_pylist()
    except pa.ArrowInvalid:
        start = data.find(b"\xff\xff\xff\xff", 8)
        rows = []
        if start < 0:
            return rows
        try:
            for batch in ipc.open_stream(pa.py_buffer(data[start:])):
                rows.extend(batch.to_pylist())
        except pa.ArrowInvalid:
            pass  # a torn last message
        return rows


def untimed(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def start(*args):
    return subprocess.Popen([CLI, "--quiet", *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_rows(proc, path, rows, timeout=600):
    """Block until `path` holds at least `rows` rows (the process still running)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and len(read_rows(path)) >= rows:
            return
        if proc.poll() is not None:
            raise AssertionError(f"exited {proc.returncode} before {rows} rows:\n{proc.stderr.read()}")
        time.sleep(0.02)
    raise AssertionError(f"no {rows} rows in {path} after {timeout} s")


@pytest.fixture(scope="module")
def reference_ppo(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ppo"
    cli("run", "pipelines/smoke.toml", "--out", str(out), *PPO_ARGS)
    return out


def _stop(proc, sig, path, rows, times=1):
    """Send `sig` `times` times back to back once `path` holds `rows` rows; the run says
    so at once, finishes the iteration under way, checkpoints it and exits 130. Returns
    the iterations it reached."""
    wait_for_rows(proc, path, rows)
    for _ in range(times):
        proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 130, stderr
    # Acknowledged as it arrived (the CLI's own thread), saying what happens next.
    assert f"{sig.name} received: a training run stops after its current iteration" in stderr, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["interrupted"] is True and rows <= summary["iterations"] < ITERATIONS
    manifest = json.loads((path.parent / "checkpoints" / "latest" / "manifest.json").read_text())
    assert manifest["iteration"] == summary["iterations"] == len(read_rows(path))
    return summary["iterations"]


def test_stops_and_a_sigkill_resume_to_the_uninterrupted_metrics(reference_ppo, tmp_path):
    """One run stopped by SIGTERM (twice), its resume stopped by SIGINT, the next resume killed
    with SIGKILL and its newest checkpoint damaged: the last resume falls back to the
    previous checkpoint and ends with the uninterrupted run's metrics, bit for bit."""
    out = tmp_path / "interrupted"
    metrics = out / "metrics.arrow"
    proc = start("--json", "run", "pipelines/smoke.toml", "--out", str(out), *PPO_ARGS)
    # Twice, as GNU `timeout` signals (its child, then its process group), which is how
    # scripts/gpu_session.sh stops runs: a second SIGTERM must not abort the checkpoint.
    after_term = _stop(proc, signal.SIGTERM, metrics, 3, times=2)
    proc = start("--json", "run", "--resume", str(out))
    after_int = _stop(proc, signal.SIGINT, metrics, max(after_term + 2, 6))
    assert after_int < 8, "stopped before the checkpoint at 8, which the kill below needs"

    proc = start("run", "--resume", str(out))
    wait_for_rows(proc, metrics, 10)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    rows_at_kill = len(read_rows(metrics))
    assert proc.returncode == -signal.SIGKILL and rows_at_kill < ITERATIONS, "killed mid-run"
    manifest = json.loads((out / "checkpoints" / "latest" / "manifest.json").read_text())
    assert manifest["iteration"] == 8
    # Damage the newest checkpoint: the resume falls back to its previous version, the
    # one SIGINT left.
    previous = json.loads((out / "checkpoints" / ".latest.prev" / "manifest.json").read_text())
    assert previous["iteration"] == after_int
    (out / "checkpoints" / "latest" / "state.npz").write_bytes(b"not a zip file")

    proc = cli("--json", "run", "--resume", str(out))
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["iterations"] == ITERATIONS and summary["interrupted"] is False
    got, want = read_rows(metrics), read_rows(reference_ppo / "metrics.arrow")
    assert [r["iteration"] for r in got] == list(range(1, ITERATIONS + 1)), "each iteration once"
    assert untimed(got) == untimed(want)
    assert read_rows(out / "eval.arrow") == read_rows(reference_ppo / "eval.arrow")
    log = (out / "run.log").read_text()
    assert log.count("run resumed") == 3 and "falling back to its previous version" in log
    # A finished run has nothing to resume.
    again = cli("run", "--resume", str(out))
    assert "nothing to resume" in again.stdout


def latest_checkpoints(run_dir) -> list[int]:
    """Iterations at which run.log says a `latest` checkpoint was written."""
    lines = [l for l in (run_dir / "run.log").read_text().splitlines() if "checkpoint written" in l]
    return [int(l.split("iteration=")[1].split()[0]) for l in lines if 'checkpoint="latest"' in l]


def test_periodic_checkpoints_wait_for_the_min_interval(reference_ppo, tmp_path):
    """`train.checkpoint_every` iterations apart (the smoke config's min interval is 0),
    but none sooner than `train.checkpoint_min_interval_s` after the last: then only the
    phase's end checkpoints."""
    assert latest_checkpoints(reference_ppo) == [4, 8, 12]
    out = tmp_path / "sparse"
    args = ["--set", "train.total_env_steps=240", "--set", "train.checkpoint_every=1"]
    cli("run", "pipelines/smoke.toml", "--out", str(out), *args, "--set", "train.checkpoint_min_interval_s=3600")
    assert latest_checkpoints(out) == [3]
    assert json.loads((out / "checkpoints" / "latest" / "manifest.json").read_text())["iteration"] == 3


def test_resume_refuses_bad_input(reference_ppo, tmp_path):
    proc = cli("run", "--resume", str(tmp_path / "nowhere"), check=False)
    assert proc.returncode == 2 and "no such run directory" in proc.stderr
    proc = cli("run", "pipelines/smoke.toml", "--resume", str(tmp_path), check=False)
    assert proc.returncode == 2 and "cannot be used with" in proc.stderr
    # A checkpoint from a newer version, with no older one: a clear error, exit 2.
    import shutil

    run = tmp_path / "newer"
    shutil.copytree(reference_ppo, run)
    (run / "summary.json").unlink()
    (run / "phases.json").unlink()
    shutil.rmtree(run / "checkpoints" / ".latest.prev")
    manifest = run / "checkpoints" / "latest" / "manifest.json"
    manifest.write_text(manifest.read_text().replace('"format": 2', '"format": 99'))
    proc = cli("run", "--resume", str(run), check=False)
    assert proc.returncode == 2 and "checkpoint format 99 (this version resumes format 2)" in proc.stderr, proc.stderr


def test_portable_checkpoints_evaluate_alike_and_resume(reference_ppo, tmp_path):
    """A run directory copied without its `state.npz` files (as from the GPU machine, whose
    full checkpoints hold every env state): the portable checkpoints give the same
    evaluation, and `--resume` goes on from one with fresh envs."""
    import shutil

    import numpy as np

    run = tmp_path / "portable"
    shutil.copytree(reference_ppo, run)
    full = sorted(set(run.glob("checkpoints/*/state.npz")) | set(run.glob("checkpoints/.*/state.npz")))
    assert full, "the reference run wrote no checkpoint"
    for state in full:
        with np.load(state) as whole, np.load(state.with_name("portable.npz")) as portable:
            kept = [k for k in portable.files if k.startswith("leaf_")]
            # The portable file is the whole state minus env states: fewer leaves, and
            # each kept one equal to its counterpart.
            assert 0 < len(kept) < sum(k.startswith("leaf_") for k in whole.files)
            assert int(portable["num_leaves"]) == sum(k.startswith("leaf_") for k in whole.files)
            assert all(np.array_equal(whole[k], portable[k]) for k in kept)
        state.unlink()
    info = json.loads(cli("--json", "inspect", str(run)).stdout)
    assert info["portable_only_checkpoints"] == info["checkpoints"] == ["best", "latest"]
    assert json.loads(cli("--json", "inspect", str(reference_ppo)).stdout)["portable_only_checkpoints"] == []
    as_full = json.loads(cli("eval", str(reference_ppo), "--checkpoint", "best").stdout)
    as_portable = json.loads(cli("eval", str(run), "--checkpoint", "best").stdout)
    assert as_portable == as_full
    # Resume from iteration 8 (the latest checkpoint's previous version) of the copy.
    (run / "summary.json").unlink()
    (run / "phases.json").unlink()
    shutil.rmtree(run / "checkpoints" / "latest")
    (run / "checkpoints" / ".latest.prev").rename(run / "checkpoints" / "latest")
    resumed_from = json.loads((run / "checkpoints" / "latest" / "manifest.json").read_text())["iteration"]
    assert 0 < resumed_from < ITERATIONS
    cli("run", "--resume", str(run))
    assert "portable checkpoint" in (run / "run.log").read_text()
    rows = read_rows(run / "metrics.arrow")
    assert [r["iteration"] for r in rows] == [r["iteration"] for r in read_rows(reference_ppo / "metrics.arrow")]
    assert untimed(rows[:resumed_from]) == untimed(read_rows(reference_ppo / "metrics.arrow")[:resumed_from])
    assert all(math.isfinite(r["pg_loss"]) for r in rows[resumed_from:])


def test_bigrasp_killed_at_random_points_keeps_every_label(smoke_bigrasp_run, tmp_path):
    """Kill a reduced Bi-GRASP run (scripted teacher) at random moments, resume each time:
    every run directory stays loadable, labels answered before a kill are still there
    after the resume, no query is stored twice, and the end result is the uninterrupted
    run's, label for label. BIGRASP_KILL_POINTS sets how many kills (default 2, one in
    the query rounds and one in adaptation, to keep CI short)."""
    reference, _ = smoke_bigrasp_run
    kills = int(os.environ.get("BIGRASP_KILL_POINTS", "2"))
    rng = random.Random(0)
    out = tmp_path / "bigrasp"
    # The kill lands after this many preference rows / metric rows exist (random points
    # across pretraining, the query rounds and the base phase).
    points = [("preferences.arrow", n) for n in sorted(rng.sample(range(1, 24), max(kills - 1, 0)))]
    points += [("adaptation_metrics.arrow", rng.randint(1, 3))][: min(kills, 1)]
    proc = start("run", "pipelines/smoke_bigrasp.toml", "--out", str(out))
    for table, rows in points:
        wait_for_rows(proc, out / table, rows)
        time.sleep(rng.uniform(0.0, 1.0))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        answered = {r["query_id"] for r in read_rows(out / "preferences.arrow")}
        assert cli("inspect", str(out)).returncode == 0
        proc = start("run", "--resume", str(out))
        # After the resume has cut the store back and asked again, nothing is missing.
        wait_for_rows(proc, out / "preferences.arrow", len(answered))
    stdout, stderr = proc.communicate(timeout=900)
    assert proc.returncode == 0, stderr
    labels = read_rows(out / "preferences.arrow")
    ids = [r["query_id"] for r in labels]
    assert ids == sorted(set(ids)) == list(range(24)), "every query stored once, in order"
    assert untimed(labels) == untimed(read_rows(reference / "preferences.arrow"))
    assert untimed(read_rows(out / "metrics.arrow")) == untimed(read_rows(reference / "metrics.arrow"))
    assert untimed(read_rows(out / "adaptation_metrics.arrow")) == untimed(read_rows(reference / "adaptation_metrics.arrow"))


def test_injected_nan_rolls_back_with_a_smaller_learning_rate(reference_ppo, tmp_path):
    out = tmp_path / "nan"
    proc = cli("--json", "run", "pipelines/smoke.toml", "--out", str(out), *PPO_ARGS, "--set", "train.inject_nonfinite_at=6")
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["rollbacks"] == 1 and summary["iterations"] == ITERATIONS and not summary["interrupted"]
    got, want = untimed(read_rows(out / "metrics.arrow")), untimed(read_rows(reference_ppo / "metrics.arrow"))
    assert [r["iteration"] for r in got] == list(range(1, ITERATIONS + 1)), "each iteration once after the rollback"
    # Identical up to the checkpoint rolled back to (iteration 4), then a new path.
    assert got[:4] == want[:4] and got[4:] != want[4:]
    assert all(math.isfinite(r["pg_loss"]) for r in got)
    assert "learning_rate = 0.00015" in (out / "config.toml").read_text()
    log = (out / "run.log").read_text()
    assert "rolling back to the last checkpoint" in log
    # What led up to the NaN stays readable: the rows the rollback replaced, and the
    # non-finite iteration's own metrics in the log.
    superseded = untimed(read_rows(out / "metrics.superseded.arrow"))
    assert [(r.pop("resumed_from"), r["iteration"]) for r in superseded] == [(4, 5), (4, 6)]
    assert superseded == want[4:6]
    assert "non-finite iteration" in log and "iteration=7" in log and "pg_loss=NaN" in log


def test_nan_with_stop_policy_exits_1_and_keeps_the_last_checkpoint(tmp_path):
    out = tmp_path / "nan_stop"
    args = [*PPO_ARGS, "--set", "train.inject_nonfinite_at=6", "--set", 'train.on_nonfinite="stop"']
    proc = cli("run", "pipelines/smoke.toml", "--out", str(out), *args, check=False)
    assert proc.returncode == 1, proc.stderr
    assert "base iteration 7: `" in proc.stderr and "is NaN after 0 rollback(s)" in proc.stderr, proc.stderr
    manifest = json.loads((out / "checkpoints" / "latest" / "manifest.json").read_text())
    assert manifest["iteration"] == 4
    # The run directory stays readable (disk-full test below: the checkpoint also resumes).
    info = json.loads(cli("--json", "inspect", str(out)).stdout)
    assert "latest" in info["checkpoints"]


def test_disk_full_stops_with_a_clear_error_and_keeps_the_last_checkpoint(tmp_path):
    """The run directory on a 1.9 MB tmpfs (in a private mount namespace): the first
    `latest` (0.75 MB) and `best` fit, the next checkpoint does not."""
    import shutil

    unshare = shutil.which("unshare")
    if unshare is None or subprocess.run([unshare, "-rm", "true"], capture_output=True).returncode != 0:
        pytest.skip("no mount namespace here (unshare -rm) for a small tmpfs")
    mnt, copy = tmp_path / "mnt", tmp_path / "copy"
    mnt.mkdir()
    script = (
        f'mount -t tmpfs -o size=1900k tmpfs "{mnt}" || exit 99\n'
        f'"{CLI}" --quiet run pipelines/smoke.toml --out "{mnt}/run" {" ".join(PPO_ARGS)} 2>"{tmp_path}/stderr"\n'
        f'echo $? >"{tmp_path}/rc"\n'
        f'ls -a "{mnt}/run/checkpoints" >"{tmp_path}/listing"\n'
        f'cp -a "{mnt}/run" "{copy}"\n'
    )
    proc = subprocess.run([unshare, "-rm", "sh", "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=600)
    if proc.returncode == 99:
        pytest.skip("tmpfs cannot be mounted in a user namespace here")
    stderr = (tmp_path / "stderr").read_text()
    assert (tmp_path / "rc").read_text().strip() == "1", stderr
    assert "No space left on device" in stderr, stderr
    # The failed checkpoint's temporary directory is gone; `latest` is the last good one.
    assert (tmp_path / "listing").read_text().split() == [".", "..", "best", "latest"]
    manifest = json.loads((copy / "checkpoints" / "latest" / "manifest.json").read_text())
    assert manifest["iteration"] == 4
    proc = cli("--json", "run", "--resume", str(copy))
    assert json.loads(proc.stdout.strip().splitlines()[-1])["iterations"] == ITERATIONS


def _resume_portably_at_full_ramp(trainer_class, run_dir, tmp_path, program: str):
    """One iteration of `trainer_class` on `run_dir`'s config with a ramp over its first
    iteration's env steps (full from iteration 1 on), saved as a portable checkpoint only and
    loaded into a fresh trainer. Checks the fresh env states (at beta 0, no noise drawn) and,
    after the load, that they were drawn again at beta 1 and that one more iteration runs the
    program (`program`, the trainer's jitted iteration) it compiled. Returns (trainer, resumed)."""
    import tomllib

    import jax
    import numpy as np

    from jax_kernels.api import CHECKPOINT_FILE

    cfg = tomllib.loads((run_dir / "config.toml").read_text())
    cfg["randomization"].update(enabled=True, start_step=0, end_step=1)
    config_json = json.dumps(cfg)
    trainer = trainer_class(config_json)
    trainer.train_iteration()
    trainer.save_checkpoint(str(tmp_path))
    (tmp_path / CHECKPOINT_FILE).unlink()
    resumed = trainer_class(config_json)
    fresh = resumed._env_states()
    assert float(np.asarray(fresh.rand_beta).max()) == 0.0 == float(np.abs(np.asarray(fresh.obs_noise)).max())
    resumed.load_checkpoint(str(tmp_path))
    redrawn = resumed._env_states()
    np.testing.assert_array_equal(np.asarray(redrawn.rand_beta), 1.0)
    # Drawn at that factor, not only labelled: the per-episode observation noise is on.
    assert float(np.abs(np.asarray(redrawn.obs_noise)).max()) > 0.0
    jax.block_until_ready(resumed.train_iteration())
    assert getattr(resumed, program)._cache_size() == 1
    return trainer, resumed


def test_a_portable_resume_redraws_its_envs_where_the_ramp_stands(reference_ppo, tmp_path):
    """A portable checkpoint holds no env states. The resumed trainer's fresh ones were drawn
    at the ramp's start (beta 0), so one rollout of a late run ran on unrandomised envs;
    they are drawn again at the checkpoint's ramp factor, placed so that the training
    iteration runs the program it compiled."""
    from jax_kernels.api import PpoTrainer

    _, resumed = _resume_portably_at_full_ramp(PpoTrainer, reference_ppo, tmp_path, "_train_iteration")
    assert resumed._env_states() is resumed.state.env_state


def test_a_portable_bigrasp_resume_redraws_its_envs_where_the_ramp_stands(smoke_bigrasp_run, tmp_path):
    """The same for Bi-GRASP, whose env states lie inside its SAC state."""
    from jax_kernels.api import BigraspTrainer

    run, _ = smoke_bigrasp_run
    trainer, resumed = _resume_portably_at_full_ramp(BigraspTrainer, run, tmp_path, "_step")
    assert resumed._env_states() is resumed.state.sac.env_state
    # The counters came back with the load: the redraw's ramp factor is the checkpoint's.
    steps = trainer.global_env_steps + resumed.env_steps_per_iteration  # the helper trained one more
    assert resumed.phase == "pretrain" and resumed.global_env_steps == steps
