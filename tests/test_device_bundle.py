"""scripts/source_hash.sh: the check that keeps a stale wheel off the GPU machine."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def source_hash(tree: Path) -> str:
    out = subprocess.run(["bash", str(ROOT / "scripts/source_hash.sh"), str(tree)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_the_source_hash_follows_what_the_wheel_is_built_from(tmp_path):
    for name, text in {
        "rust/bigrasp-config/src/lib.rs": "fn main() {}\n",
        "rust/bigrasp-config/Cargo.toml": "[package]\n",
        "jax_kernels/agents/ppo.py": "x = 1\n",
        "mjx_scenes/panda.py": "y = 2\n",
        "Cargo.toml": "[workspace]\n",
        "Cargo.lock": "",
        "pyproject.toml": "[project]\n",
    }.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    first = source_hash(tmp_path)
    assert len(first) == 64 and source_hash(tmp_path) == first
    # Byte code, build output and files the wheel does not carry leave it alone.
    (tmp_path / "jax_kernels/agents/__pycache__").mkdir()
    (tmp_path / "jax_kernels/agents/__pycache__/ppo.cpython-312.pyc").write_bytes(b"\0")
    (tmp_path / "rust/target").mkdir()
    (tmp_path / "rust/target/lib.rs").write_text("built")
    (tmp_path / "README.md").write_text("docs")
    assert source_hash(tmp_path) == first
    # A change to a kernel, a crate or the build config does not.
    (tmp_path / "jax_kernels/agents/ppo.py").write_text("x = 2\n")
    second = source_hash(tmp_path)
    assert second != first
    (tmp_path / "rust/bigrasp-config/src/lib.rs").write_text("fn main() { }\n")
    assert source_hash(tmp_path) not in (first, second)
    # The repository's own tree hashes too (device_bundle.sh records it next to the wheel).
    assert len(source_hash(ROOT)) == 64


def test_check_device_bundle_says_here_whether_the_wheel_matches_the_tree(tmp_path):
    """scripts/check_device_bundle.sh (`make device-check`), run before a device call: a
    stale or missing bundle is caught here, not after a GPU machine has started."""
    (tmp_path / "scripts").mkdir()
    for name in ("source_hash.sh", "check_device_bundle.sh"):
        (tmp_path / "scripts" / name).write_text((ROOT / "scripts" / name).read_text())
    for folder in ("rust", "jax_kernels", "mjx_scenes"):
        (tmp_path / folder).mkdir()
    (tmp_path / "jax_kernels/ppo.py").write_text("x = 1\n")
    for name in ("Cargo.toml", "Cargo.lock", "pyproject.toml"):
        (tmp_path / name).write_text("")

    def check():
        return subprocess.run(["bash", "scripts/check_device_bundle.sh"], cwd=tmp_path, capture_output=True, text=True)

    missing = check()
    assert missing.returncode == 1 and "no .device bundle" in missing.stderr and "make device-bundle" in missing.stderr
    (tmp_path / ".device").mkdir()
    (tmp_path / ".device/source_hash").write_text(source_hash(tmp_path) + "\n")
    ok = check()
    assert ok.returncode == 0 and "matches" in ok.stdout, ok.stderr
    (tmp_path / "jax_kernels/ppo.py").write_text("x = 2\n")
    stale = check()
    assert stale.returncode == 1 and "other sources than this tree" in stale.stderr


def packed_files(archive: Path, parent: Path, *names: str) -> set[str]:
    """The files `scripts/pack_runs.sh ARCHIVE PARENT NAME...` puts into its archive."""
    out = subprocess.run(
        ["bash", str(ROOT / "scripts/pack_runs.sh"), str(archive), str(parent), *names], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    listing = subprocess.run(["tar", "tzf", str(archive)], capture_output=True, text=True, check=True).stdout
    return {line for line in listing.splitlines() if not line.endswith("/")}


def test_pack_runs_keeps_what_a_resume_reads_and_drops_the_rest(tmp_path):
    """scripts/pack_runs.sh, as gpu_session.sh calls it (a folder of run directories):
    portable checkpoints and tables travel; env states, previous versions, the
    pretraining checkpoint of a run past pretraining and the base `latest` of a run in
    adaptation that has a `best` (neither read again) stay behind."""
    files = [
        "runs/past/metrics.arrow",
        "runs/past/checkpoints/latest/manifest.json",
        "runs/past/checkpoints/latest/portable.npz",
        "runs/past/checkpoints/latest/state.npz",
        "runs/past/checkpoints/.latest.prev/manifest.json",
        "runs/past/checkpoints/pretrain_latest/portable.npz",
        "runs/past/checkpoints/pretrain_latest/manifest.json",
        # Cut during pretraining: its pretraining checkpoint is what a resume reads.
        "runs/pretraining/checkpoints/pretrain_latest/manifest.json",
        "runs/pretraining/checkpoints/pretrain_latest/portable.npz",
        # In adaptation with a `best` base policy: the base `latest` is never read again.
        "runs/adapting/checkpoints/latest/manifest.json",
        "runs/adapting/checkpoints/latest/portable.npz",
        "runs/adapting/checkpoints/best/manifest.json",
        "runs/adapting/checkpoints/best/portable.npz",
        "runs/adapting/checkpoints/adapter_latest/manifest.json",
        "runs/adapting/checkpoints/adapter_latest/portable.npz",
        "runs/adapting/phases.json",
        # In adaptation with no `best` chosen (phases.json names none): the base `latest`
        # is the policy it adapts to, whatever else lies in `checkpoints/`.
        "runs/no_best/checkpoints/latest/manifest.json",
        "runs/no_best/checkpoints/latest/portable.npz",
        "runs/no_best/checkpoints/best/manifest.json",
        "runs/no_best/checkpoints/adapter_latest/manifest.json",
        "runs/no_best/checkpoints/adapter_latest/portable.npz",
        "runs/no_best/phases.json",
    ]
    for name in files:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"x")
    # What the orchestrator writes once the base phase chose its checkpoint.
    (tmp_path / "runs/adapting/phases.json").write_text('{\n  "base": {\n    "best_checkpoint": "best"\n  }\n}\n')
    (tmp_path / "runs/no_best/phases.json").write_text('{\n  "base": {\n    "best_checkpoint": null\n  }\n}\n')
    archive = tmp_path / "out.tgz"
    packed = packed_files(archive, tmp_path, "runs")
    # Exactly what was made, less what a resume never reads.
    dropped = {
        "runs/past/checkpoints/latest/state.npz",
        "runs/past/checkpoints/.latest.prev/manifest.json",
        "runs/past/checkpoints/pretrain_latest/portable.npz",
        "runs/past/checkpoints/pretrain_latest/manifest.json",
        "runs/adapting/checkpoints/latest/manifest.json",
        "runs/adapting/checkpoints/latest/portable.npz",
    }
    assert packed == set(files) - dropped, packed
    # A single run directory named directly (the carry's form) is handled alike.
    packed = packed_files(archive, tmp_path / "runs", "past")
    assert packed == {
        "past/metrics.arrow",
        "past/checkpoints/latest/manifest.json",
        "past/checkpoints/latest/portable.npz",
    }, packed


def unpack(archive: Path, dest: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", str(ROOT / "scripts/unpack_runs.sh"), str(archive), str(dest)], capture_output=True, text=True
    )


def test_unpack_runs_restores_packed_runs_on_a_fresh_machine_and_leaves_a_warm_machines_own(tmp_path):
    """scripts/unpack_runs.sh (gpu_session.sh's CARRY_RUNS) on what pack_runs.sh packed:
    a fresh machine gets every run back; on a warm one a run that holds a checkpoint keeps
    its own files (its env states too) and only the runs it lacks are added. A carried
    archive beside the runs is not packed again, and split parts are joined."""
    src = tmp_path / "src"
    files = {
        "runs/a/metrics.arrow": b"a-metrics",
        "runs/a/checkpoints/latest/manifest.json": b"a-manifest",
        "runs/a/checkpoints/latest/portable.npz": b"a-portable",
        "runs/a/checkpoints/latest/state.npz": b"a-state",
        "runs/b/checkpoints/latest/manifest.json": b"b-manifest",
        "runs/b/checkpoints/latest/portable.npz": b"b-portable",
        "runs/stdout-0.log": b"log",
        "runs/carry.tgz": b"an older archive",
    }
    for name, data in files.items():
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        (src / name).write_bytes(data)
    archive = tmp_path / "runs.tgz"
    packed = packed_files(archive, src, "runs")
    assert "runs/carry.tgz" not in packed and "runs/a/checkpoints/latest/state.npz" not in packed

    fresh = tmp_path / "fresh"
    out = unpack(archive, fresh)
    assert out.returncode == 0, out.stderr
    restored = {str(p.relative_to(fresh)) for p in fresh.rglob("*") if p.is_file()}
    assert restored == packed, restored
    assert (fresh / "runs/a/checkpoints/latest/portable.npz").read_bytes() == b"a-portable"
    assert "2 run(s) unpacked" in out.stderr

    warm = tmp_path / "warm"
    (warm / "runs/a/checkpoints/latest").mkdir(parents=True)
    (warm / "runs/a/checkpoints/latest/manifest.json").write_bytes(b"newer")
    (warm / "runs/a/checkpoints/latest/state.npz").write_bytes(b"env states")
    (warm / "runs/stdout-0.log").write_bytes(b"warm log")
    # The parts pack_runs.sh splits a large archive into, named by the archive.
    subprocess.run(["split", "-b", "100", "-d", str(archive), f"{archive}."], check=True)
    archive.unlink()
    assert len(list(tmp_path.glob("runs.tgz.*"))) >= 2
    out = unpack(archive, warm)
    assert out.returncode == 0, out.stderr
    assert "runs/a already holds a checkpoint" in out.stderr and "1 run(s) unpacked" in out.stderr
    assert (warm / "runs/a/checkpoints/latest/manifest.json").read_bytes() == b"newer"
    assert (warm / "runs/a/checkpoints/latest/state.npz").read_bytes() == b"env states"
    assert not (warm / "runs/a/metrics.arrow").exists()
    assert (warm / "runs/stdout-0.log").read_bytes() == b"warm log"
    assert (warm / "runs/b/checkpoints/latest/portable.npz").read_bytes() == b"b-portable"

    out = unpack(tmp_path / "missing.tgz", tmp_path / "none")
    assert out.returncode != 0 and "no archive" in out.stderr and "missing.tgz" in out.stderr


def test_gpu_session_refuses_a_runs_dir_the_next_call_would_not_find(tmp_path):
    """The device copies the working tree afresh at each call and drops untracked paths git
    does not ignore, so a RUNS_DIR outside an ignored folder cannot be resumed: the script
    refuses it before it installs or starts anything. runs/ and absolute paths pass that check
    (and then stop at the missing .device bundle here)."""
    import os

    def session(runs_dir: str):
        env = {**os.environ, "RUNS_DIR": runs_dir, "OUT": str(tmp_path / "out")}
        return subprocess.run(
            ["bash", str(ROOT / "scripts/gpu_session.sh"), "0", "0"], cwd=tmp_path, env=env, capture_output=True, text=True
        )

    (tmp_path / ".gitignore").write_text((ROOT / ".gitignore").read_text())
    refused = session("lift/runs")
    assert refused.returncode == 2 and "RUNS_DIR=lift/runs is not under a git-ignored folder" in refused.stderr
    assert not (tmp_path / "lift").exists()
    for accepted in ("runs", "runs/session45", str(tmp_path / "elsewhere")):
        out = session(accepted)
        assert out.returncode == 1 and "git-ignored" not in out.stderr and ".device/setup.sh" in out.stderr, out.stderr


def test_gpu_session_takes_the_set_up_out_of_learn_seconds(tmp_path):
    """LEARN_SECONDS counts from the script's start: a run gets what the install left of it,
    so LEARN_SECONDS plus the packing fits the device's per-call limit on a fresh machine
    too. A set-up that takes it all starts no run and says so."""
    import os

    (tmp_path / ".gitignore").write_text("runs/\n")
    (tmp_path / ".device").mkdir()
    (tmp_path / ".device/setup.sh").write_text("sleep 2\n")  # a fresh machine's install, shortened
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    started = tmp_path / "started.txt"
    fake = bin_dir / "bigrasp-pipeline"
    fake.write_text(f'#!/usr/bin/env bash\necho "$@" >> {started}\n')
    fake.chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "OUT": str(tmp_path / "out")}

    def session(learn: str):
        return subprocess.run(
            ["bash", str(ROOT / "scripts/gpu_session.sh"), learn, "0", "cfg.toml::--set a=1"],
            cwd=tmp_path, env=env, capture_output=True, text=True,
        )

    ran = session("30")
    assert ran.returncode == 0, ran.stderr
    left = re.search(r"(\d+) s of LEARN_SECONDS=30 left to learn after (\d+) s of set-up", ran.stderr)
    assert left, ran.stderr
    assert int(left.group(2)) >= 2 and int(left.group(1)) == 30 - int(left.group(2))
    run_dir = f"{tmp_path}/out/runs/cfg-0"
    assert started.read_text().split() == ["--quiet", "run", "cfg.toml", "--out", run_dir, "--set", "a=1"]

    started.unlink()
    out_of_time = session("1")
    assert out_of_time.returncode == 3 and "no time is left to learn" in out_of_time.stderr, out_of_time.stderr
    assert not started.exists()
