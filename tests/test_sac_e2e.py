"""SAC as the base-policy learner through the CLI (`train.algorithm = "sac"`)."""

from __future__ import annotations

import json
import math

import pyarrow.ipc as ipc
import pytest

from test_cli_e2e import cli, run_on_devices


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sac") / "sac"
    proc = cli("--quiet", "--json", "run", "pipelines/smoke_sac.toml", "--out", str(out))
    return out, json.loads(proc.stdout.strip().splitlines()[-1])


def test_sac_pipeline_fills_the_buffer_updates_and_evaluates(sac_run):
    out, summary = sac_run
    assert summary["iterations"] == 3 and summary["env_steps"] == 120
    with ipc.open_file(out / "metrics.arrow") as f:
        rows = f.read_all().to_pylist()
    assert [r["buffer_size"] for r in rows] == [40, 80, 120]
    # learning_starts = 80: updates start once the buffer holds 80 transitions.
    assert [r["updates_applied"] > 0 for r in rows] == [False, True, True]
    assert all(math.isfinite(r[k]) for r in rows for k in ("critic_loss", "actor_loss", "alpha", "q_mean"))
    with ipc.open_file(out / "eval.arrow") as f:
        (ev,) = f.read_all().to_pylist()
    assert ev["num_envs"] == 8 and ev["episode_length"] == 20 and 0 <= ev["success_once"] <= 1
    assert (out / "checkpoints" / "latest" / "manifest.json").is_file()
    result = json.loads(cli("--quiet", "--json", "eval", str(out), "--checkpoint", "latest").stdout)
    assert result["num_envs"] == 8 and math.isfinite(result["episode_return"])


def test_four_host_devices_give_the_one_device_sac_metrics(sac_run):
    """Data parallel SAC (issue 9): env batch split over 4 CPU devices, replay buffer and
    networks replicated; the metrics are the 1-device run's to 1e-4 relative."""
    reference, _ = sac_run
    # Iteration 2 is the first with gradient updates (learning_starts = 80).
    run_on_devices(4, reference, iterations=3)


def test_bench_times_the_sac_loop_of_its_config(sac_run):
    """`bench --config` of a SAC config times the SAC iteration (collect + updates), at the
    config's own envs, only once the buffer holds `learning_starts` (every timed iteration
    updates). Runs after `sac_run`, whose compiled iteration it shares; `--loop-only` skips
    the physics program (its own MJX compile)."""
    args = ("--quiet", "--json", "bench", "--config", "pipelines/smoke_sac.toml", "--iters", "1", "--loop-only")
    result = json.loads(cli(*args).stdout.strip().splitlines()[-1])
    assert result["loop"] == "sac" and "ppo_env_steps_per_s" not in result
    assert "physics_env_steps_per_s" not in result
    assert result["task"] == "two_robot_pick_cube" and result["num_envs"] == 8
    # 8 envs x 5 steps; utd_ratio 0.5; learning_starts 80 = two iterations' transitions.
    assert result["sac_transitions_per_iteration"] == 40
    assert result["sac_updates_per_iteration"] == 20
    assert result["sac_warmup_iterations"] == 2 and result["sac_batch_size"] == 32
    assert result["sac_env_steps_per_s"] > 0
