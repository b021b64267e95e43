"""Bimanual RMA end to end through the CLI: base policy with encoder -> adapter -> deployment."""

from __future__ import annotations

import json
import math

import pyarrow.ipc as ipc
import pytest

from test_cli_e2e import cli


def _rows(path):
    with ipc.open_file(path) as f:
        return f.read_all().to_pylist()


def test_rma_pipeline_chains_base_adaptation_and_deployment(tmp_path):
    out = tmp_path / "rma"
    proc = cli("--quiet", "--json", "run", "pipelines/smoke_rma.toml", "--out", str(out))
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["iterations"] == 2
    adaptation = summary["adaptation"]
    assert adaptation["iterations"] == 2 and adaptation["env_steps"] == 160
    metrics = _rows(out / "adaptation_metrics.arrow")
    assert [r["iteration"] for r in metrics] == [1, 2]
    assert all(math.isfinite(r["adaptation_loss"]) and r["adaptation_loss"] >= 0 for r in metrics)
    (deploy,) = _rows(out / "adaptation_eval.arrow")
    for key in ("success_once", "async_success_once", "episode_return", "async_episode_return"):
        assert math.isfinite(deploy[key]), key
    assert deploy["episode_length"] == 20 and deploy["async_episode_length"] == 20
    for name in ("best", "latest", "adapter_best", "adapter_latest"):
        assert (out / "checkpoints" / name / "manifest.json").is_file(), name


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["encoder.enabled=false"], "key `adaptation.enabled` = true"),
        (["task.history_length=10"], "key `task.history_length` = 10"),
        (["adaptation.use_depth=true"], "key `adaptation.use_depth` = true"),
        (["adaptation.num_minibatches=3"], "key `adaptation.num_minibatches` = 3"),
    ],
)
def test_inconsistent_rma_configs_exit_2_and_create_nothing(tmp_path, overrides, message):
    out = tmp_path / "never"
    args = [a for o in overrides for a in ("--set", o)]
    proc = cli("run", "pipelines/smoke_rma.toml", "--out", str(out), *args, check=False)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr, proc.stderr
    assert not out.exists()
