"""`bigrasp-pipeline export` on the shared smoke Bi-GRASP run (two_robot_push_box, bi-RMA
SAC, preferences, adaptation): every export read back with pyarrow, schemas exact, and
the values checked against the run's own tables and against the kernels (reset states,
the deterministic policy, the task's reward)."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc
import pyarrow.parquet as pq
import pytest

from test_cli_e2e import cli

PHASE_TABLES = {
    "metrics": [("pretrain", "pretrain_metrics.arrow"), ("base", "metrics.arrow"), ("adaptation", "adaptation_metrics.arrow")],
    "eval": [("pretrain", "pretrain_eval.arrow"), ("base", "eval.arrow"), ("adaptation", "adaptation_eval.arrow")],
}
F32_LIST = pa.list_(pa.float32())
TRAJECTORY_SCHEMA = pa.schema(
    [
        pa.field("run_id", pa.string(), nullable=False),
        pa.field("phase", pa.string(), nullable=False),
        pa.field("checkpoint", pa.string(), nullable=False),
        pa.field("iteration", pa.int64(), nullable=False),
        pa.field("env", pa.int32(), nullable=False),
        pa.field("t", pa.int32(), nullable=False),
        pa.field("episode", pa.int32(), nullable=False),
        pa.field("observation", F32_LIST, nullable=False),
        pa.field("action", F32_LIST, nullable=False),
        pa.field("reward", pa.float32(), nullable=False),
        pa.field("done", pa.bool_(), nullable=False),
        pa.field("success", pa.bool_(), nullable=False),
        pa.field("object_id", pa.int32()),
        pa.field("category_id", pa.int32()),
        pa.field("randomized_parameters", F32_LIST, nullable=False),
    ]
)
ENVS, STEPS, CHUNK = 64, 50, 16
EPISODE = 16  # two_robot_push_box


def _read(path, fmt):
    return ipc.open_file(path).read_all() if fmt == "arrow" else pq.read_table(path)


def _export(run, tmp_path, what, fmt="arrow", *extra):
    out = tmp_path / f"{what}.{fmt}"
    proc = cli("--quiet", "--json", "export", str(run), "--what", what, "--format", fmt, "--out", str(out), *extra)
    return out, json.loads(proc.stdout.strip().splitlines()[-1])


def _matrix(table, column):
    return np.asarray(table.column(column).to_pylist(), np.float32)


@pytest.mark.parametrize("what", ["metrics", "eval"])
def test_table_exports_are_the_phase_tables_with_run_id_and_phase(smoke_bigrasp_run, tmp_path, what):
    run, _ = smoke_bigrasp_run
    phases = [(p, ipc.open_file(run / f).read_all()) for p, f in PHASE_TABLES[what] if (run / f).is_file()]
    assert [p for p, _ in phases] == ["pretrain", "base", "adaptation"]
    # The union of the phases' columns, in order of first appearance, nullable.
    fields = {}
    for _, table in phases:
        for field in table.schema:
            fields.setdefault(field.name, field.type)
    expected = pa.schema(
        [pa.field("run_id", pa.string(), nullable=False), pa.field("phase", pa.string(), nullable=False)]
        + [pa.field(name, t) for name, t in fields.items()]
    )
    tables = {}
    for fmt in ["arrow", "parquet"]:
        out, summary = _export(run, tmp_path, what, fmt)
        assert summary["rows"] == sum(t.num_rows for _, t in phases)
        assert summary["phases"] == ["pretrain", "base", "adaptation"]
        tables[fmt] = table = _read(out, fmt)
        assert table.schema.equals(expected), table.schema
        assert set(table.column("run_id").to_pylist()) == {run.name}
    assert tables["arrow"].equals(tables["parquet"])
    rows = tables["arrow"].to_pylist()
    start = 0
    for phase, source in phases:
        part = rows[start : start + source.num_rows]
        start += source.num_rows
        for got, want in zip(part, source.to_pylist()):
            assert got["phase"] == phase
            assert {k: got[k] for k in want} == want
            assert all(got[k] is None for k in fields if k not in want), (phase, got)
    assert start == len(rows)


def test_preferences_export_re_emits_every_pair_with_run_id(smoke_bigrasp_run, tmp_path):
    run, summary = smoke_bigrasp_run
    stored = ipc.open_file(run / "preferences.arrow").read_all()
    out, result = _export(run, tmp_path, "preferences", "parquet", "--run-id", "seed-0")
    assert result["rows"] == stored.num_rows == summary["preference"]["queries"] == 24
    table = pq.read_table(out)
    expected = pa.schema([pa.field("run_id", pa.string(), nullable=False)] + list(stored.schema))
    assert table.schema.equals(expected), table.schema
    assert table.column("run_id").to_pylist() == ["seed-0"] * 24
    assert table.drop_columns(["run_id"]).equals(stored)
    for r in table.to_pylist():
        # Agreement is the teacher's label against the one the ground-truth returns give.
        if r["label"] in (0, 1) and r["ground_truth"] in (0, 1):
            assert r["agrees"] == int(r["label"] == r["ground_truth"]), r
        assert isinstance(r["first_image"], bytes) and r["teacher"] == "scripted:oracle"


def _push_box_reward(obs_next):
    """The task's reward (`push_box_reward`, normalised) from the observation of the state reached."""

    def reach(d):
        return 1.0 - np.tanh(5.0 * d)

    o = obs_next.astype(np.float64)
    dense = (
        0.5 * (reach(np.linalg.norm(o[:, 44:47], axis=1)) + reach(np.linalg.norm(o[:, 47:50], axis=1)))
        + 2.0 * reach(np.linalg.norm(o[:, 50:52], axis=1))
        + reach(np.abs(o[:, 53]))
        + 2.0 * o[:, 54]
    )
    return np.where(o[:, 54] > 0.85, 8.0, dense) / 8.0


def _reset(env, seed, num_envs, beta):
    import jax
    import jax.numpy as jnp

    keys = jax.random.split(jax.random.PRNGKey(seed), num_envs)
    return jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, jnp.asarray(beta, jnp.float32))


def test_trajectory_export_rolls_out_the_checkpoint(smoke_bigrasp_run, tmp_path, base_trainer):
    import jax.numpy as jnp

    from jax_kernels.rma.policy import network_input

    run, _ = smoke_bigrasp_run
    out, summary = _export(
        run, tmp_path, "trajectories", "arrow", "--checkpoint", "best", "--envs", str(ENVS), "--steps", str(STEPS),
        "--chunk-steps", str(CHUNK),
    )
    manifest = json.loads((run / "checkpoints" / "best" / "manifest.json").read_text())
    assert summary["rows"] == ENVS * STEPS and summary["iteration"] == manifest["iteration"]
    reader = ipc.open_file(out)
    # One record batch per chunk of 16 steps, the last cut to the 2 steps left.
    assert reader.num_record_batches == 4
    assert [reader.get_batch(i).num_rows for i in range(4)] == [CHUNK * ENVS] * 3 + [2 * ENVS]
    table = reader.read_all()
    assert table.schema.equals(TRAJECTORY_SCHEMA), table.schema
    meta = table.schema.metadata
    assert meta[b"bigrasp.task"] == b"two_robot_push_box" and meta[b"bigrasp.seed"] == b"0"
    assert meta[b"bigrasp.randomized_parameters"] == b"mass,density,friction"
    d = table.to_pydict()
    assert set(d["run_id"]) == {run.name} and set(d["phase"]) == {"base"} and set(d["checkpoint"]) == {"best"}
    assert set(d["iteration"]) == {manifest["iteration"]}
    t, env = np.asarray(d["t"]), np.asarray(d["env"])
    np.testing.assert_array_equal(t, np.repeat(np.arange(STEPS), ENVS))
    np.testing.assert_array_equal(env, np.tile(np.arange(ENVS), STEPS))
    done, success, reward = np.asarray(d["done"]), np.asarray(d["success"]), np.asarray(d["reward"])
    # Episodes end on their 16th step and auto-reset; `episode` counts the finished ones.
    np.testing.assert_array_equal(done, t % EPISODE == EPISODE - 1)
    np.testing.assert_array_equal(d["episode"], t // EPISODE)
    assert np.all((reward >= 0) & (reward <= 1)) and np.all(reward[success] == 1.0)
    assert d["object_id"] == [None] * len(t) and d["category_id"] == [None] * len(t)
    obs = _matrix(table, "observation").reshape(STEPS, ENVS, -1)
    action = _matrix(table, "action").reshape(STEPS, ENVS, -1)
    assert obs.shape[2] == 55 and action.shape[2] == 6

    # t = 0 is a reset with the keys split from PRNGKey(seed), at the checkpoint's ramp.
    env_ = base_trainer.env
    states = _reset(env_, 0, ENVS, env_.rand.beta(base_trainer.global_env_steps))
    np.testing.assert_array_equal(obs[0], np.asarray(states.obs))
    task = states.task
    params = np.stack([np.asarray(task.mass), np.asarray(task.density), np.asarray(task.friction)], axis=1)
    np.testing.assert_allclose(_matrix(table, "randomized_parameters")[:ENVS], params, rtol=1e-6)
    # ... and the actions are the deterministic bi-RMA SAC policy, tanh(mean(x, g, mu(e, s))).
    mean, _ = base_trainer.actor.apply(base_trainer.policy_params, network_input(states, True))
    np.testing.assert_allclose(action[0], np.asarray(jnp.tanh(mean)), atol=2e-5)
    # Every step's reward is the task's reward of the state it reached, seen in the next
    # row's observation (no observation noise at ramp 0) unless the env reset in between.
    steady = ~done.reshape(STEPS, ENVS)[:-1]
    recomputed = _push_box_reward(obs[1:][steady])
    np.testing.assert_allclose(reward.reshape(STEPS, ENVS)[:-1][steady], recomputed, atol=2e-5)


def test_trajectory_chunks_run_one_compiled_program(smoke_bigrasp_run):
    """The first chunk starts from the reset, the others from a chunk's output: both are
    placed alike, so the chunk compiles once. (They were not, and every export compiled
    its chunk twice.)"""
    import tomllib

    from jax_kernels.export import TrajectoryExport

    run, _ = smoke_bigrasp_run
    request = dict(
        config=tomllib.loads((run / "config.toml").read_text()), phase="base",
        checkpoint=str(run / "checkpoints" / "best"), num_envs=ENVS, steps=STEPS, chunk_steps=CHUNK,
    )
    export = TrajectoryExport(json.dumps(request))
    assert [len(rows["t"]) for rows in export] == [CHUNK * ENVS] * 3 + [2 * ENVS]
    assert export._chunk._cache_size() == 1


def test_export_bad_input_exits_2_naming_the_path(smoke_bigrasp_run, tmp_path):
    run, _ = smoke_bigrasp_run
    existing = tmp_path / "exists.arrow"
    existing.write_text("keep me")
    cases = [
        (["export", str(tmp_path / "nope"), "--what", "metrics", "--out", str(tmp_path / "a")], "no such run directory"),
        (["export", str(run), "--what", "metrics", "--out", str(existing)], "already exists; remove it or pick another --out"),
        (
            ["export", str(run), "--what", "trajectories", "--checkpoint", "nope", "--out", str(tmp_path / "b")],
            "no complete checkpoint `nope`; pick --checkpoint from: adapter_best, adapter_latest, best, latest, pretrain_latest",
        ),
        (["export", str(run), "--what", "trajectories", "--depth", "--out", str(tmp_path / "c")], "task.depth_cameras = false"),
        (["export", str(run), "--what", "plots", "--out", str(tmp_path / "d")], "invalid value 'plots'"),
    ]
    for args, message in cases:
        proc = cli(*args, check=False)
        assert proc.returncode == 2, (args, proc.stderr)
        assert message in proc.stderr, proc.stderr
    assert existing.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exists.arrow"]
