"""The VLM teacher end to end on CPU against a real loopback chat-completions server:
`vlm-check`, a Bi-GRASP run labelled by it, the key kept out of everything written,
and a dead endpoint ending the run with a clear message."""

from __future__ import annotations

import base64
import json
import os

import pyarrow.ipc as ipc

from test_cli_e2e import cli
from vlm_server import VlmServer

KEY_VAR = "BIGRASP_TEST_VLM_KEY"
SECRET = "sk-test-4f9a1c2e7b6d5a3f8e0c1b2a"


def _vlm_args(url, cache_dir):
    return [
        "--set", "preference.teacher=\"vlm\"",
        "--set", f"vlm_teacher.base_url=\"{url}\"",
        "--set", f"vlm_teacher.api_key_env=\"{KEY_VAR}\"",
        "--set", f"vlm_teacher.cache_dir=\"{cache_dir}\"",
        "--set", "vlm_teacher.max_retries=0",
        "--set", "preference.image_size=32",
        "--set", "adaptation.enabled=false",
    ]  # fmt: skip


def test_vlm_check_sends_both_images_and_the_task_and_prints_both_stages(tmp_path, monkeypatch):
    monkeypatch.setenv(KEY_VAR, SECRET)
    with VlmServer(label="1") as server:
        args = _vlm_args(server.url, tmp_path / "cache")
        proc = cli("--json", "vlm-check", "pipelines/smoke_bigrasp.toml", *args, "--save-images", str(tmp_path / "img"))
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["label"] == 1 and report["outcome"] == "preference", report
    assert report["stage1"] == "Image 2 shows the goal better achieved." and report["stage2"] == "1"
    assert len(server.requests) == 2
    parts = server.requests[0]["messages"][-1]["content"]
    kinds = [p["type"] for p in parts]
    # Documented order: text, image 1, text, image 2, the question (with the task).
    assert kinds == ["text", "image_url", "text", "image_url", "text"], kinds
    images = [p["image_url"]["url"] for p in parts if p["type"] == "image_url"]
    saved = [(tmp_path / "img" / n).read_bytes() for n in ("first.png", "second.png")]
    for url, png in zip(images, saved):
        assert url.startswith("data:image/png;base64,")
        assert base64.b64decode(url.split(",", 1)[1]) == png and png[:4] == b"\x89PNG"
    assert saved[0] != saved[1], "two seeds, two start states"
    assert "Two Panda Sticks push a long box" in parts[-1]["text"]
    assert server.requests[0]["temperature"] == 0
    assert server.headers[0]["authorization"] == f"Bearer {SECRET}"
    assert SECRET not in proc.stdout + proc.stderr


def test_async_bigrasp_run_labelled_by_the_vlm_stores_images_and_texts_but_never_the_key(tmp_path, monkeypatch):
    monkeypatch.setenv(KEY_VAR, SECRET)
    out = tmp_path / "run"
    with VlmServer(label="0") as server:
        args = [*_vlm_args(server.url, tmp_path / "cache"), "--set", "preference.asynchronous=true"]
        args += ["--set", "vlm_teacher.privileged_hint=true"]
        proc = cli("--json", "run", "pipelines/smoke_bigrasp.toml", "--out", str(out), *args)
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    queries = summary["preference"]["queries"]
    with ipc.open_file(out / "preferences.arrow") as f:
        rows = f.read_all().to_pylist()
    # Every query asked is answered and stored once; two requests (stages) each.
    assert len(rows) == queries and len(server.requests) == 2 * queries
    # Rows are written as answers arrive (concurrent requests: any order within a round).
    assert sorted(r["query_id"] for r in rows) == list(range(queries))
    # The privileged hint (report 6.2): simulator facts of both shown states in stage 1.
    stage1 = [b["messages"][-1]["content"][-1]["text"] for b in server.requests if isinstance(b["messages"][-1]["content"], list)]
    assert len(stage1) == queries
    assert all("Privileged information from the simulator" in t and t.count("m above the table") == 2 for t in stage1)
    for r in rows:
        assert r["teacher"] == "vlm:gpt-4.1-mini" and r["label"] == 0 and r["outcome"] == "preference"
        assert r["first_image"][:4] == b"\x89PNG" and r["second_image"][:4] == b"\x89PNG"
        assert r["raw_stage2"] == "0" and r["tokens"] == 210
    with ipc.open_file(out / "metrics.arrow") as f:
        metrics = f.read_all().to_pylist()
    # Asynchronous: a round is folded in after a later iteration, so the labels trail
    # the queries while one is out; the last round is collected at the end of the phase.
    assert all(m["labels_total"] <= m["queries_total"] for m in metrics)
    assert any(m["labels_pending"] for m in metrics)
    # Rounds of 8 fall due after pretraining and at iterations 2 and 4; one that falls
    # due while another is out is deferred, not stacked.
    assert queries == 8 * (3 - metrics[-1]["rounds_deferred"]) and queries >= 16
    assert metrics[-1]["vlm_failed"] == 0
    # The key is in no file of the run, the cache, or the output.
    for root in (out, tmp_path / "cache"):
        for dirpath, _, files in os.walk(root):
            for name in files:
                assert SECRET.encode() not in open(os.path.join(dirpath, name), "rb").read(), name
    assert SECRET not in proc.stdout + proc.stderr


def test_a_dead_endpoint_stops_the_run_with_a_clear_message(tmp_path, monkeypatch):
    monkeypatch.setenv(KEY_VAR, SECRET)
    with VlmServer() as server:
        url = server.url  # closed when the block ends: nothing listens there any more
    out = tmp_path / "run"
    proc = cli("run", "pipelines/smoke_bigrasp.toml", "--out", str(out), *_vlm_args(url, tmp_path / "cache"), check=False)
    assert proc.returncode == 1, proc.stderr
    assert "the VLM teacher failed on all 8 queries" in proc.stderr and "vlm-check" in proc.stderr
    assert "panicked" not in proc.stderr and SECRET not in proc.stderr


def test_a_missing_key_variable_exits_2_and_creates_nothing(tmp_path, monkeypatch):
    monkeypatch.delenv(KEY_VAR, raising=False)
    out = tmp_path / "never"
    proc = cli("run", "pipelines/smoke_bigrasp.toml", "--out", str(out), *_vlm_args("http://127.0.0.1:9/v1", tmp_path), check=False)
    assert proc.returncode == 2, proc.stderr
    assert KEY_VAR in proc.stderr and not out.exists()


def _image_pair(body) -> tuple[str, ...]:
    """The base64 PNG data URLs a chat-completions request shows, in order (none in stage 2)."""
    content = body["messages"][0]["content"]
    return tuple(p["image_url"]["url"] for p in content if p.get("type") == "image_url") if isinstance(content, list) else ()


def _data_url(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode()


def test_a_killed_vlm_run_resumes_without_buying_an_answer_twice(tmp_path, monkeypatch):
    """SIGKILL in the middle of the VLM rounds, then `run --resume`: every query is stored
    once, no query answered before the kill is sent to the endpoint again (the resumed
    run takes those answers from the cache), and the cache and the label store agree."""
    import signal

    from test_resume import read_rows, start, wait_for_rows

    monkeypatch.setenv(KEY_VAR, SECRET)
    out, cache = tmp_path / "run", tmp_path / "cache"
    with VlmServer(label="1") as server:
        proc = start("run", "pipelines/smoke_bigrasp.toml", "--out", str(out), *_vlm_args(server.url, cache))
        wait_for_rows(proc, out / "preferences.arrow", 5)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        answered = read_rows(out / "preferences.arrow")
        sent_before = len(server.requests)
        proc = start("run", "--resume", str(out))
        _, stderr = proc.communicate(timeout=900)
        assert proc.returncode == 0, stderr
    rows = read_rows(out / "preferences.arrow")
    ids = [r["query_id"] for r in rows]
    assert sorted(ids) == list(range(len(rows))) and len(rows) >= 16, ids
    # Answers stored before the kill were paid once: their images are never sent again.
    paid = {(_data_url(r["first_image"]), _data_url(r["second_image"])) for r in answered}
    resent = [b for b in server.requests[sent_before:] if _image_pair(b) in paid]
    assert len(answered) >= 5 and not resent, f"{len(resent)} paid queries sent again"
    # One cache entry per stored answer, and every stored answer's images in the store once.
    assert len(list(cache.glob("*.json"))) == len(rows)
    assert len({r["first_image"] + r["second_image"] for r in rows}) == len(rows)
    assert all(r["label"] == 1 and r["outcome"] == "preference" for r in rows)
