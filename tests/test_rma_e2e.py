"""Bimanual RMA: the pipeline end to end through the CLI (base policy with encoder ->
adapter -> deployment -> fine-tuning on z_hat), then the phases' kernels in process on
that run's resolved config (report Eq. 7, Algorithm 2 and 4.1.5).

The in-process trainers are built from the run's own `config.toml`, so they compile the
programs the CLI run compiled: XLA's persistent cache serves them, and the checks below
cost no MJX compile of their own."""

from __future__ import annotations

import json
import math
import os
import pathlib
import shutil
import subprocess
import sys
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.ipc as ipc
import pytest

from test_cli_e2e import cli
from test_resume import read_rows, untimed

ADAPT_ITERATIONS = 8


def _rows(path):
    with ipc.open_file(path) as f:
        return f.read_all().to_pylist()


@pytest.fixture(scope="module")
def rma_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("rma") / "rma"
    # Every phase's evaluation compiled beside its first iteration, as on a GPU (off on the
    # CPU by default), so the phases' evaluations below are also its test.
    env = dict(os.environ, BIGRASP_BACKGROUND_COMPILE="1")
    proc = cli("--quiet", "--json", "run", "pipelines/smoke_rma.toml", "--out", str(out), env=env)
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    config_json = json.dumps(tomllib.loads((out / "config.toml").read_text()))
    return out, summary, config_json


def test_rma_pipeline_chains_base_adaptation_and_deployment(rma_run):
    out, summary, _ = rma_run
    assert summary["iterations"] == 2
    adaptation = summary["adaptation"]
    assert adaptation["iterations"] == 2 and adaptation["env_steps"] == 160
    metrics = _rows(out / "adaptation_metrics.arrow")
    assert [r["iteration"] for r in metrics] == [1, 2]
    assert all(math.isfinite(r["adaptation_loss"]) and r["adaptation_loss"] >= 0 for r in metrics)
    # adaptation.ramp = "continue": the base ended at the ramp's end (160 env steps), so
    # the adapter trains at full randomisation from its first iteration.
    assert summary["env_steps"] == 160 and [r["rand_beta"] for r in metrics] == [1.0, 1.0]
    (deploy,) = _rows(out / "adaptation_eval.arrow")
    for variant in ("", "async_", "base_"):
        for key in ("success_once", "success_at_end", "episode_return"):
            assert math.isfinite(deploy[variant + key]), variant + key
        assert deploy[variant + "episode_length"] == 20, variant
    for name in ("best", "latest", "adapter_best", "adapter_latest", "finetune_best", "finetune_latest"):
        assert (out / "checkpoints" / name / "manifest.json").is_file(), name


def test_finetune_phase_follows_adaptation_with_deployment_evaluations(rma_run):
    out, summary, _ = rma_run
    finetune = summary["finetune"]
    assert finetune["iterations"] == 4 and finetune["env_steps"] == 320
    metrics = _rows(out / "finetune_metrics.arrow")
    assert [r["iteration"] for r in metrics] == [1, 2, 3, 4]
    for r in metrics:
        for key in ("pg_loss", "v_loss", "approx_kl", "reward_mean", "action_std"):
            assert math.isfinite(r[key]), key
        assert r["minibatches_applied"] >= 1 and r["rand_beta"] == 1.0
    (deploy,) = _rows(out / "finetune_eval.arrow")
    assert deploy["iteration"] == 4
    for variant in ("", "async_", "base_"):
        assert math.isfinite(deploy[variant + "episode_return"]), variant
        assert deploy[variant + "episode_length"] == 20, variant
    assert json.loads((out / "phases.json").read_text())["finetune"]["iterations"] == 4


def test_ppo_with_encoder_updates_the_encoder_and_sees_the_privileged_vector(rma_run):
    from jax_kernels.api import PpoTrainer

    out, _, config_json = rma_run
    trainer = PpoTrainer(config_json)
    # Copied out: the iteration donates the state it updates.
    before = jax.device_get(trainer.state.actor_params["params"]["encoder"])
    metrics = trainer.train_iteration()
    assert all(np.isfinite(v) for v in metrics.values()), metrics
    # The in-process iteration is the CLI run's first, bit for bit.
    (first, _) = _rows(out / "metrics.arrow")
    for key in ("pg_loss", "v_loss", "approx_kl", "reward_mean"):
        assert float(metrics[key]) == first[key], key
    after = trainer.state.actor_params["params"]["encoder"]
    moved = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - b).max()), after, before)
    assert max(jax.tree.leaves(moved)) > 0, "PPO's gradient reaches the encoder"
    # The policy depends on the privileged part of its input, through z only.
    actor, params = trainer.actor, trainer.state.actor_params
    obs = trainer.state.env_state.obs[:1]
    priv = trainer.state.env_state.privileged[:1]
    assert priv.shape == (1, trainer.env.spec.privileged_size)
    mean, _ = actor.apply(params, jnp.concatenate([obs, priv], axis=-1))
    z = actor.apply(params, priv, method=actor.encode)
    mean_z, _ = actor.apply(params, obs, z, method=actor.policy_with_latent)
    np.testing.assert_allclose(np.asarray(mean), np.asarray(mean_z), rtol=1e-5, atol=1e-6)
    other = priv.at[0, 0].set((priv[0, 0] + 1) % 20)  # another object id
    mean_other, _ = actor.apply(params, jnp.concatenate([obs, other], axis=-1))
    assert not np.allclose(np.asarray(mean), np.asarray(mean_other))


def test_later_phases_read_parameters_without_building_the_earlier_state(rma_run, tmp_path):
    """What adaptation and fine-tuning read of an earlier checkpoint (`load_parameters`):
    the portable leaves as host arrays; the env states stay shapes, neither built nor read."""
    from jax_kernels.api import PORTABLE_CHECKPOINT_FILE, make_trainer

    out, _, config_json = rma_run
    best = out / "checkpoints" / "best"
    full = make_trainer(config_json, abstract=True)
    full.load_parameters(str(best))
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree.leaves(full.state.env_state))
    assert all(isinstance(x, np.ndarray) for x in jax.tree.leaves(full.state.actor_params))
    # The portable file alone gives the same parameters.
    only_portable = tmp_path / "portable"
    only_portable.mkdir()
    shutil.copy(best / PORTABLE_CHECKPOINT_FILE, only_portable)
    portable = make_trainer(config_json, abstract=True)
    portable.load_parameters(str(only_portable))
    def parameters(trainer):
        return jax.tree.leaves((trainer.state.actor_params, trainer.state.critic_params, trainer.state.iteration))

    for a, b in zip(parameters(full), parameters(portable), strict=True):
        np.testing.assert_array_equal(a, b)
    assert full.global_env_steps == portable.global_env_steps > 0
    # Another phase's checkpoint does not fit this state.
    with pytest.raises(ValueError, match="this config's state has"):
        make_trainer(config_json, abstract=True).load_parameters(str(out / "checkpoints" / "adapter_best"))


@pytest.fixture(scope="module")
def adapter_trainer(rma_run):
    """The adaptation phase over the run's `best` base policy, as the CLI builds it."""
    from jax_kernels.api import AdaptTrainer, PpoTrainer

    out, _, config_json = rma_run
    base = PpoTrainer(config_json)
    base.load_checkpoint(str(out / "checkpoints" / "best"))
    trainer = AdaptTrainer(config_json, str(out / "checkpoints" / "best"))
    return trainer, jax.device_get(base.policy_params)


def test_adaptation_envs_start_where_the_ramp_continues(rma_run):
    """A fresh adaptation phase's envs are drawn at the ramp factor its first iteration
    trains at (here the base's end of the ramp: 1), not at the defaults: a first rollout
    on unrandomised envs trained the adapter, and scored it, on the easy case."""
    from jax_kernels.api import AdaptTrainer

    out, _, config_json = rma_run
    trainer = AdaptTrainer(config_json, str(out / "checkpoints" / "best"))
    beta = float(trainer.env.rand.beta(trainer.adapt_cfg.ramp_start_step))
    assert beta == 1.0
    np.testing.assert_array_equal(np.asarray(trainer.state.env_state.rand_beta), beta)


def test_adapter_learns_to_predict_the_frozen_encoder(adapter_trainer):
    trainer, base_params = adapter_trainer
    first = jax.device_get(trainer.state.adapter_vars)
    losses = [float(trainer.train_iteration()["adaptation_loss"])]
    # A fixed batch of mid-episode states (10 steps in), scored before and after training.
    states = jax.device_get(trainer.state.env_state)
    target = trainer.actor.apply(base_params, states.privileged, method=trainer.actor.encode)

    def mse(adapter_vars):
        z_hat = trainer.adapter.apply(adapter_vars, states.history)
        return float(jnp.mean(jnp.sum((z_hat - target) ** 2, axis=-1)))

    losses += [float(trainer.train_iteration()["adaptation_loss"]) for _ in range(ADAPT_ITERATIONS - 1)]
    assert all(np.isfinite(losses)), losses
    before, after = mse(first), mse(jax.device_get(trainer.state.adapter_vars))
    # 9.0 -> 4.3 on the CI machine's CPU; the margin leaves room for another CPU's rounding.
    assert after < 0.6 * before, (before, after, losses)
    # The base policy and its encoder stay frozen: only omega, psi and phi move.
    same = jax.tree.map(lambda a, b: bool(np.array_equal(np.asarray(a), b)), trainer.state.policy_params, base_params)
    assert all(jax.tree.leaves(same))


def test_deployment_never_reads_the_privileged_vector(adapter_trainer):
    trainer, _ = adapter_trainer
    s = trainer.state
    # Poison the encoder: any path from the privileged vector to the actions would give NaN.
    poisoned = dict(s.policy_params)
    poisoned["params"] = dict(s.policy_params["params"])
    poisoned["params"]["encoder"] = jax.tree.map(lambda x: x * jnp.nan, s.policy_params["params"]["encoder"])
    key, n = jax.random.PRNGKey(3), trainer.eval_envs
    # Typed as the trainer's own ramp factor (a float32 array, not a weakly typed Python
    # float), so that these calls run the CLI run's compiled program.
    beta = jnp.float32(0.0)

    def evaluate(policy_params, refresh_every, privileged):
        run = trainer._evaluate(s.adapter_vars, policy_params, key, n, beta, refresh_every, privileged)
        return jax.device_get(run)

    clean, deployed = evaluate(s.policy_params, 1, False), evaluate(poisoned, 1, False)
    for k in clean:
        assert np.all(np.isfinite(np.asarray(deployed[k], np.float64))), k
        np.testing.assert_array_equal(clean[k], deployed[k])
    # Asynchronous variant: z_hat refreshed every 10 steps; still finite episodes.
    slow = evaluate(poisoned, 10, False)
    assert np.all(np.isfinite(np.asarray(slow["episode_return"])))
    assert np.all(np.asarray(slow["episode_length"]) == trainer.env.episode_length)
    # The privileged variant (the base policy on the same envs) does act through the encoder:
    # poisoned, its episodes change; clean, they differ from the deployment's.
    base, poisoned_base = evaluate(s.policy_params, 1, True), evaluate(poisoned, 1, True)
    assert np.all(np.isfinite(base["episode_return"]))
    assert not np.array_equal(base["episode_return"], poisoned_base["episode_return"])
    assert not np.array_equal(base["episode_return"], clean["episode_return"])


def test_eval_of_a_deployment_checkpoint_says_where_its_evaluations_are(rma_run):
    out, _, _ = rma_run
    for name, table in (("adapter_best", "adaptation_eval.arrow"), ("finetune_latest", "finetune_eval.arrow")):
        proc = cli("eval", str(out), "--checkpoint", name, check=False)
        assert proc.returncode == 2, proc.stderr
        assert f"`{name}` is a" in proc.stderr and table in proc.stderr, proc.stderr


@pytest.fixture(scope="module")
def finetune_trainer(rma_run):
    """The fine-tuning phase as the CLI built it: on `best` and the adapter it chose."""
    from jax_kernels.api import FinetuneTrainer

    out, summary, config_json = rma_run
    adapter = summary["adaptation"]["best_checkpoint"]
    return FinetuneTrainer(config_json, str(out / "checkpoints" / "best"), str(out / "checkpoints" / adapter))


def _copy(tree):
    return jax.tree.map(lambda x: np.array(x, copy=True), jax.device_get(tree))


def test_finetune_trains_the_policy_on_z_hat_and_keeps_adapter_and_encoder(rma_run, finetune_trainer):
    out, _, config_json = rma_run
    trainer = finetune_trainer
    before = _copy(trainer.state)
    metrics = trainer.train_iteration()
    # The in-process iteration is the CLI run's first fine-tuning iteration, bit for bit.
    first = _rows(out / "finetune_metrics.arrow")[0]
    for key in ("pg_loss", "v_loss", "approx_kl", "reward_mean", "explained_variance"):
        assert float(metrics[key]) == first[key], key
    after = jax.device_get(trainer.state)

    def equal(a, b):
        return all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(np.array_equal(x, y)), a, b)))

    # Frozen: the adapter (weights and batch statistics), the actor's encoder, the reference.
    assert equal(after.adapter_vars, before.adapter_vars)
    assert equal(after.actor_params["params"]["encoder"], before.actor_params["params"]["encoder"])
    assert equal(after.base_actor_params, before.base_actor_params)
    assert equal(before.base_actor_params, before.actor_params), "fine-tuning starts from the adapted policy"
    # Trained: the policy layers and the privileged critic.
    assert not equal(after.actor_params["params"]["policy"], before.actor_params["params"]["policy"])
    assert not equal(after.critic_params, before.critic_params)
    # Where it starts: the adapter checkpoint's policy and the base checkpoint's critic.
    from jax_kernels.api import PpoTrainer

    base = PpoTrainer(config_json)
    base.load_checkpoint(str(out / "checkpoints" / "best"))
    assert equal(jax.device_get(base.state.critic_params), before.critic_params)
    assert equal(jax.device_get(base.state.actor_params), before.actor_params)


def test_finetuned_actor_never_reads_the_privileged_vector(finetune_trainer):
    """With the actor's encoder poisoned, the fine-tuning iteration is the same bit for
    bit: the actor sees [x, g, z_hat] only (the critic's own encoder does read e, s)."""
    trainer = finetune_trainer
    state = _copy(trainer.state)
    poisoned = jax.tree.map(lambda x: x * np.nan, state.actor_params["params"]["encoder"])
    params = dict(state.actor_params, params=dict(state.actor_params["params"], encoder=poisoned))
    # Placed as the trainer places its state: the compiled iteration serves all three.
    put = lambda s: jax.device_put(s, trainer._shardings)  # noqa: E731
    _, clean = trainer._train_iteration(put(state))
    _, dirty = trainer._train_iteration(put(state.replace(actor_params=params)))
    for k in clean:
        np.testing.assert_array_equal(np.asarray(clean[k]), np.asarray(dirty[k]), err_msg=k)
    poisoned_critic = jax.tree.map(lambda x: x * np.nan, state.critic_params["params"]["encoder"])
    critic = dict(state.critic_params, params=dict(state.critic_params["params"], encoder=poisoned_critic))
    _, blind = trainer._train_iteration(put(state.replace(critic_params=critic)))
    assert not np.isfinite(float(blind["v_loss"])), "the critic's value goes through the privileged encoder"


def test_finetune_for_the_asynchronous_deployment_holds_z_hat_between_refreshes(rma_run):
    """`finetune.refresh_every` = k: each env's z_hat is recomputed on its episode steps
    0, k, 2k, ... and held in between, as the `async_` deployment acts (report 4.1.5)."""
    from jax_kernels.api import FinetuneTrainer, portable_mask

    out, summary, config_json = rma_run
    cfg = json.loads(config_json)
    assert cfg["finetune"]["refresh_every"] == 1 and cfg["task"]["episode_length"] == 20
    first = _rows(out / "finetune_metrics.arrow")[0]
    assert first["z_hat_refresh_fraction"] == 1.0, "the CLI run's default: z_hat every step"
    cfg["finetune"]["refresh_every"] = 1000  # only on each episode's first step
    adapter = summary["adaptation"]["best_checkpoint"]
    trainer = FinetuneTrainer(json.dumps(cfg), str(out / "checkpoints" / "best"), str(out / "checkpoints" / adapter))
    start = _copy(trainer.state)
    assert (start.env_state.step_count == 0).all()
    metrics = trainer.train_iteration()
    after = jax.device_get(trainer.state)
    # 10 rollout steps of 20-step episodes from their start: z_hat is computed on step 0 only.
    assert (after.env_state.step_count == 10).all()
    assert float(metrics["z_hat_refresh_fraction"]) == pytest.approx(0.1)
    np.testing.assert_allclose(after.held_z_hat, start.held_z_hat, rtol=1e-5, atol=1e-6)
    # The held z_hat is what the policy saw: the update differs from the every-step run's first.
    assert float(metrics["pg_loss"]) != first["pg_loss"]
    # Steps 10-19 hold it; the next iteration starts new episodes, whose first step
    # refreshes (the done state already holds the new episode, its step_count the old one).
    fractions = [float(trainer.train_iteration()["z_hat_refresh_fraction"]) for _ in range(2)]
    assert fractions == pytest.approx([0.0, 0.1])
    # Per env, like the env states: not in the portable checkpoint (a resume with fresh envs
    # starts from their own first z_hat).
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(trainer.state)[0]]
    assert [keep for p, keep in zip(paths, portable_mask(trainer.state)) if "held_z_hat" in p] == [False]


def test_finetune_cut_after_its_checkpoint_resumes_to_the_uninterrupted_run(rma_run, tmp_path):
    """A run stopped in the fine-tuning phase after its iteration-2 checkpoint, its tables
    already holding later rows (what a SIGKILL there leaves; tests/test_resume.py kills real
    processes), goes on with `run --resume` from that checkpoint: the earlier phases are
    skipped, the later rows cut back and made again, and the end is the uninterrupted
    run's, bit for bit."""
    reference, _, _ = rma_run
    out = tmp_path / "rma"
    shutil.copytree(reference, out)
    (out / "summary.json").unlink()  # written when a run ends
    phases = json.loads((out / "phases.json").read_text())
    del phases["finetune"]
    (out / "phases.json").write_text(json.dumps(phases))
    ckpt = out / "checkpoints"
    shutil.rmtree(ckpt / "finetune_best")
    shutil.rmtree(ckpt / "finetune_latest")
    (ckpt / ".finetune_latest.prev").rename(ckpt / "finetune_latest")
    assert json.loads((ckpt / "finetune_latest" / "manifest.json").read_text())["iteration"] == 2
    proc = cli("--json", "run", "--resume", str(out))
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["finetune"]["iterations"] == 4 and summary["adaptation"]["iterations"] == 2
    assert "resuming" in proc.stderr and "finetune_latest" in proc.stderr, proc.stderr
    for table in ("finetune_metrics.arrow", "finetune_eval.arrow"):
        assert untimed(read_rows(out / table)) == untimed(read_rows(reference / table)), table
    assert read_rows(out / "adaptation_metrics.arrow") == read_rows(reference / "adaptation_metrics.arrow")


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["adaptation.enabled=false"], "key `finetune.enabled` = true"),
        (["encoder.enabled=false"], "key `adaptation.enabled` = true"),
        (["task.history_length=10"], "key `task.history_length` = 10"),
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


def test_base_from_trains_a_new_adapter_on_another_runs_base_policy(rma_run, tmp_path):
    """`run CONFIG --base-from RUN`: the base phase is RUN's (its chosen checkpoint, tables
    and phases.json entry, copied), and this config's adaptation trains a new adapter on it."""
    out, summary, _ = rma_run
    new = tmp_path / "new_adapter"
    args = ("--quiet", "--json", "run", "pipelines/smoke_rma.toml", "--base-from", str(out), "--out", str(new))
    # A depth adapter on a base phase that rendered no depth: its phase turns the cameras on.
    # 8 x 8 images: the 32 x 32 ray caster alone took this test to 200 s of a CI run.
    depth = ("--set", "adaptation.use_depth=true", "--set", "task.depth_size=8")
    result = json.loads(cli(*args, "--set", "finetune.enabled=false", *depth).stdout.strip().splitlines()[-1])
    source_phases = json.loads((out / "phases.json").read_text())
    phases = json.loads((new / "phases.json").read_text())
    assert phases["base"] == source_phases["base"] and phases["adaptation"]["iterations"] == 2
    assert phases.get("finetune") is None
    assert result["iterations"] == summary["iterations"] and result["best_success_once"] == summary["best_success_once"]
    for name in ("manifest.json", "portable.npz"):
        assert (new / "checkpoints" / "best" / name).read_bytes() == (out / "checkpoints" / "best" / name).read_bytes()
    assert len(_rows(new / "metrics.arrow")) == len(_rows(out / "metrics.arrow"))
    assert [r["iteration"] for r in _rows(new / "adaptation_metrics.arrow")] == [1, 2]
    assert (new / "checkpoints" / "adapter_latest" / "manifest.json").is_file()
    assert "base phase taken from another run" in (new / "run.log").read_text()
    from jax_kernels.api import AdaptTrainer

    config = tomllib.loads((new / "config.toml").read_text())
    assert config["adaptation"]["use_depth"] and not config["task"]["depth_cameras"]
    adapter = AdaptTrainer(json.dumps(config), str(new / "checkpoints" / "best"), abstract=True)
    adapter.load_parameters(str(new / "checkpoints" / "adapter_latest"))
    assert adapter.env.depth is not None and "depth" in adapter.state.adapter_vars["params"]


def test_base_from_refuses_a_mismatched_or_unfinished_base_and_leaves_nothing(rma_run, tmp_path):
    out, _, _ = rma_run
    new = tmp_path / "refused"
    args = ("--quiet", "run", "pipelines/smoke_rma.toml", "--out", str(new), "--base-from")
    proc = cli(*args, str(out), "--set", "encoder.latent_size=4", check=False)
    assert proc.returncode == 2 and "--base-from" in proc.stderr and "another encoder than" in proc.stderr, proc.stderr
    assert not new.exists()
    # A run directory whose base phase never finished.
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    shutil.copy(out / "config.toml", unfinished / "config.toml")
    proc = cli(*args, str(unfinished), check=False)
    assert proc.returncode == 2 and "its base phase has not finished" in proc.stderr, proc.stderr
    assert not new.exists()


def test_adaptation_memory_reports_the_compiled_iteration_with_the_overrides(rma_run):
    out, _, _ = rma_run
    script = pathlib.Path(__file__).resolve().parents[1] / "bench" / "adaptation_memory.py"
    proc = subprocess.run(
        [sys.executable, str(script), str(out), "--set", "adaptation.num_minibatches=4"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert (report["num_envs"], report["rollout_steps"], report["num_minibatches"]) == (8, 10, 4)
    # The compiled iteration holds at least the rollout's stored histories and privileged vectors.
    assert report["rollout_sample_bytes"] > 0 and report["temp_bytes"] >= report["rollout_sample_bytes"], report
    bad = subprocess.run(
        [sys.executable, str(script), str(out), "--set", "adaptation.num_minibatches=0"],
        capture_output=True, text=True, timeout=600,
    )
    assert bad.returncode != 0 and "adaptation.num_minibatches" in bad.stderr, bad.stderr
