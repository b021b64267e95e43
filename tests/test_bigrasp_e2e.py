"""Bi-GRASP end to end through the CLI (report Algorithm 4): PEBBLE pretraining ->
bi-RMA SAC on a learned reward with the scripted teacher's labels -> adapter ->
deployment, labels waited for (synchronous). The asynchronous mode runs in
test_vlm_e2e, with the VLM teacher on a loopback server."""

from __future__ import annotations

import json
import math
import statistics

import pyarrow.ipc as ipc
import pytest

from test_cli_e2e import cli


def _rows(path):
    with ipc.open_file(path) as f:
        return f.read_all().to_pylist()


def test_bigrasp_pipeline_pretrains_queries_learns_a_reward_and_adapts(smoke_bigrasp_run):
    out, summary = smoke_bigrasp_run
    assert summary["pretraining"]["iterations"] == 2 and summary["pretraining"]["env_steps"] == 64
    assert summary["iterations"] == 4

    pretrain = _rows(out / "pretrain_metrics.arrow")
    # The state-entropy reward needs stored states: 0 on the first iteration, then not.
    assert pretrain[0]["reward_mean"] == 0.0 and pretrain[1]["reward_mean"] != 0.0

    labels = _rows(out / "preferences.arrow")
    # The oracle labels every query and always agrees with the ground-truth returns.
    assert summary["preference"]["queries"] == len(labels) == 24
    assert summary["preference"]["teacher_accuracy"] == 1.0
    assert [r["query_id"] for r in labels] == list(range(24))
    for r in labels:
        assert r["teacher"] == "scripted:oracle"
        want = 1 if r["second_return"] > r["first_return"] else 0
        assert r["label"] == want, r
        assert r["agrees"] == (1 if r["first_return"] != r["second_return"] else -1)

    rows = _rows(out / "metrics.arrow")
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]
    for r in rows:
        assert r["labels_total"] <= r["queries_total"] <= 24
        assert math.isfinite(r["reward_correlation"]) and math.isfinite(r["critic_loss"])
    # The initial round after pretraining, then one every query_every = 2 iterations.
    assert [r["queries_total"] for r in rows] == [8, 16, 16, 24]
    assert [r["labels_total"] for r in rows] == [8, 16, 16, 24]
    assert not any(r["labels_pending"] for r in rows)
    assert rows[-1]["labelled_pairs"] >= 16 and 0.0 <= rows[-1]["reward_accuracy"] <= 1.0

    for name in ("pretrain_latest", "best", "latest"):
        assert (out / "checkpoints" / name / "manifest.json").is_file(), name
    # The adapter learns the bi-RMA SAC actor's z; deployment acts with z_hat only.
    assert summary["adaptation"]["iterations"] == 4
    (deploy,) = _rows(out / "adaptation_eval.arrow")
    assert math.isfinite(deploy["success_once"]) and math.isfinite(deploy["async_episode_return"])
    assert (out / "checkpoints" / "adapter_latest" / "manifest.json").is_file()


def test_inspect_reports_every_phase_from_its_tables(smoke_bigrasp_run):
    """`inspect` reads each phase's progress back from the run directory: rows done and
    planned, the last env steps, the median speed after the compiling first iteration,
    `phases.json`'s verdict and the last evaluation."""
    out, summary = smoke_bigrasp_run
    info = json.loads(cli("--json", "inspect", str(out)).stdout)
    phases = info["phases"]
    assert [p["phase"] for p in phases] == ["pretrain", "base", "adaptation"]
    planned = {"pretrain": summary["pretraining"]["iterations"], "base": 4, "adaptation": summary["adaptation"]["iterations"]}
    tables = {"pretrain": "pretrain_", "base": "", "adaptation": "adaptation_"}
    for p in phases:
        rows = _rows(out / f"{tables[p['phase']]}metrics.arrow")
        evals = _rows(out / f"{tables[p['phase']]}eval.arrow")
        assert p["finished"] and p["iterations_done"] == len(rows) == p["iterations_planned"] == planned[p["phase"]]
        assert p["env_steps"] == rows[-1]["env_steps"]
        assert p["env_steps_per_s"] == pytest.approx(statistics.median(r["env_steps_per_s"] for r in rows[1:]))
        assert p["last_eval"]["success_once"] == evals[-1]["success_once"]
    assert "base_success_once" in phases[-1]["last_eval"], "the deployment evaluation's reference"
    text = cli("inspect", str(out)).stdout
    assert "  adaptation       4 of 4" in text and "(base policy with z: " in text, text


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["train.algorithm=\"ppo\""], "key `preference.enabled` = true"),
        (["scripted_teacher.preset=\"wise\""], "wise"),
        (["scripted_teacher.eps_mistake=1.5"], "key `scripted_teacher.eps_mistake` = 1.5"),
        (["preference.segment_length=40", "task.episode_length=16"], "key `preference.segment_length` = 40"),
    ],
)
def test_inconsistent_bigrasp_configs_exit_2_and_create_nothing(tmp_path, overrides, message):
    out = tmp_path / "never"
    args = [a for o in overrides for a in ("--set", o)]
    proc = cli("run", "pipelines/smoke_bigrasp.toml", "--out", str(out), *args, check=False)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr, proc.stderr
    assert not out.exists()


def test_a_non_finite_reward_fit_is_discarded_and_located(smoke_bigrasp_run, base_trainer):
    """A NaN in a stored segment turns the ensemble's fit NaN: the fit is discarded (the
    previous model kept, the buffer relabelled by it), and the metrics say where it broke.
    A GPU Push Box run's fit went NaN this way at 350 labels, and SAC followed."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    run, _ = smoke_bigrasp_run
    trainer = base_trainer
    try:
        state = trainer.state
        pbuf = state.preferences
        count = int(pbuf.count)
        assert count > 0
        before = jax.device_get(state.reward_model.params)
        rewards_before = np.asarray(state.sac.buffer.data.reward)
        trainer.state = state.replace(preferences=pbuf.replace(seg_b=pbuf.seg_b.at[0].set(jnp.nan)))
        out = trainer.train_reward()
        assert out["reward_update_finite"] == 0.0
        # Every epoch visits the poisoned pair, so the first epoch already breaks.
        assert out["reward_bad_epoch"] == 0.0 and 0 <= out["reward_bad_step"] < math.ceil(count / 40)
        assert out["stored_segments_absmax"] == np.inf and out["reward_bad_input_absmax"] == np.inf, out
        assert np.isfinite(out["reward_bad_params_absmax"])  # the step started from finite params
        after = jax.device_get(trainer.state.reward_model.params)
        for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after)):
            np.testing.assert_array_equal(a, b)
        rewards = np.asarray(trainer.state.sac.buffer.data.reward)
        assert np.all(np.isfinite(rewards))
        np.testing.assert_allclose(rewards, rewards_before, rtol=1e-5, atol=1e-5)

        # The same fit on the clean checkpoint is kept and reports no bad step.
        trainer.load_checkpoint(str(run / "checkpoints" / "best"))
        out = trainer.train_reward()
        assert out["reward_update_finite"] == 1.0 and out["reward_bad_epoch"] == -1.0 and out["reward_bad_step"] == -1.0
        assert np.isfinite(out["reward_grad_norm_max"]) and out["reward_grad_norm_max"] > 0
    finally:
        trainer.load_checkpoint(str(run / "checkpoints" / "best"))


def test_a_loaded_checkpoint_runs_the_fresh_states_compiled_step(smoke_bigrasp_run):
    """A resumed run's state is placed as a fresh run's: the jitted SAC step runs one
    compiled program before and after `load_checkpoint`. (A state loaded uncommitted made
    the first step of every resumed Bi-GRASP run compile the step a second time.)"""
    import tomllib

    import jax

    from jax_kernels.api import make_trainer

    run, _ = smoke_bigrasp_run
    trainer = make_trainer(json.dumps(tomllib.loads((run / "config.toml").read_text())))
    fresh = [(x.sharding, x.committed) for x in jax.tree.leaves(trainer.state)]
    trainer.train_iteration()
    trainer.load_checkpoint(str(run / "checkpoints" / "best"))
    assert [(x.sharding, x.committed) for x in jax.tree.leaves(trainer.state)] == fresh
    assert math.isfinite(float(trainer.train_iteration()["critic_loss"]))
    assert trainer._step._cache_size() == 1
