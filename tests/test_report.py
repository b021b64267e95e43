"""`bigrasp-pipeline report`: plots, report.md and the episode GIF of the shared smoke
Bi-GRASP run (made once per session by the `smoke_bigrasp_run` fixture)."""

from __future__ import annotations

import json
import re
import shutil
import struct

from test_cli_e2e import cli

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data.startswith(PNG_MAGIC), f"{path} is not a PNG"
    assert data[12:16] == b"IHDR", path
    return struct.unpack(">II", data[16:24])


def embedded(markdown: str) -> list[str]:
    return re.findall(r"!\[[^\]]*\]\(\./([^)]+)\)", markdown)


def test_report_writes_plots_numbers_and_an_episode_gif(smoke_bigrasp_run, tmp_path):
    run, run_summary = smoke_bigrasp_run
    out = tmp_path / "report"
    # One env at 32 x 32 px: the video costs one compile (reset, policy, step and camera in one scan).
    proc = cli("--quiet", "--json", "report", str(run), "--out", str(out), "--video", "1", "--video-size", "32")
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert (summary["plot_width"], summary["plot_height"]) == (900, 540)
    markdown = (out / "report.md").read_text()
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == sorted(p["file"] for p in summary["plots"])
    # A Bi-GRASP + RMA run has every kind of plot.
    for name in [
        "pretrain_success_once.png",
        "base_success_once.png",
        "base_episode_return.png",
        "adaptation_success_once.png",
        "adaptation_loss.png",
        "teacher_accuracy.png",
        "reward_correlation.png",
        "preference_agreement.png",
    ]:
        assert name in pngs, name
    for name in pngs:
        assert (out / name).stat().st_size > 1000, name
        assert png_size(out / name) == (900, 540), name
    assert set(embedded(markdown)) == set(pngs) | {"episode.gif"}
    gif = (out / "episode.gif").read_bytes()
    assert gif.startswith(b"GIF89a")
    assert struct.unpack("<HH", gif[6:10]) == (32, 32)
    video = summary["video"]
    assert video["num_envs"] == 1 and video["checkpoint"] in ("best", "latest") and video["frames"] >= 1
    # The final numbers come from summary.json and the last evaluation rows.
    numbers = {n["name"]: n["mean"] for n in summary["numbers"]}
    assert numbers["base: env steps"] == run_summary["env_steps"]
    assert numbers["base: final eval success_once"] == run_summary["final_eval"]["success_once"]
    assert numbers["Bi-GRASP: queries"] == run_summary["preference"]["queries"]
    assert numbers["Bi-GRASP: teacher accuracy"] == run_summary["preference"]["teacher_accuracy"]
    assert "deployment: async_success_once" in numbers
    assert "| base: env steps | {} |".format(run_summary["env_steps"]) in markdown


def test_report_of_several_runs_has_mean_and_std_and_says_what_is_skipped(smoke_bigrasp_run, tmp_path):
    run, run_summary = smoke_bigrasp_run
    # A second "seed": the same tables without preferences.arrow.
    copy = tmp_path / "seed1"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("checkpoints", "report"))
    (copy / "preferences.arrow").unlink()
    # The copy first: the default output is <first run-dir>/report, and the shared run stays as it is.
    proc = cli("--quiet", "--json", "report", str(copy), str(run))
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["out_dir"] == str(copy / "report")
    markdown = (copy / "report" / "report.md").read_text()
    assert "mean ± std" in markdown and "## Not plotted" in markdown
    assert set(embedded(markdown)) == {p.name for p in (copy / "report").glob("*.png")}
    number = next(n for n in summary["numbers"] if n["name"] == "base: env steps")
    assert number["values"] == [run_summary["env_steps"]] * 2 and number["std"] == 0.0
    skipped = {s["file"]: s["reason"] for s in summary["skipped"]}
    assert "seed1" in skipped["preference_agreement.png"] and "preferences.arrow" in skipped["preference_agreement.png"]


def test_report_bad_input_exits_2_naming_the_path(smoke_bigrasp_run, tmp_path):
    run, _ = smoke_bigrasp_run
    copy = tmp_path / "copy"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("checkpoints", "report"))
    missing = tmp_path / "no_such_run"
    proc = cli("report", str(missing), check=False)
    assert proc.returncode == 2 and str(missing) in proc.stderr, proc.stderr
    # --video needs a base checkpoint: the copy has none.
    proc = cli("report", str(copy), "--video", "1", check=False)
    assert proc.returncode == 2 and "checkpoint" in proc.stderr, proc.stderr
    proc = cli("report", str(copy), "--video", "1", "--video-size", "4", check=False)
    assert proc.returncode == 2 and "--video-size 4" in proc.stderr, proc.stderr
