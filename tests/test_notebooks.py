"""Executes every notebook in notebooks/ headlessly (nbclient, the venv's python3 kernel)
against the shared smoke Bi-GRASP run plus two derived run directories: a second seed of
the same method, whose preferences carry PNG images, and a run cut short (config and a
footer-less metrics.arrow only). Any cell that raises fails the test."""

from __future__ import annotations

import io
import os
import pathlib
import shutil
import sys

import nbformat
import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc
import pytest
from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import KernelManager
from nbclient import NotebookClient

ROOT = pathlib.Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
TASK = "two_robot_push_box"


def _png(seed: int) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    plt.imsave(buf, np.random.default_rng(seed).integers(0, 255, (16, 16, 3), dtype=np.uint8), format="png")
    return buf.getvalue()


def _stream(batches: list[pa.RecordBatch]) -> bytes:
    sink = pa.BufferOutputStream()
    with ipc.new_stream(sink, batches[0].schema) as writer:
        for batch in batches:
            writer.write_batch(batch)
    return sink.getvalue().to_pybytes()


def _write(path: pathlib.Path, table: pa.Table) -> None:
    with ipc.new_file(str(path), table.schema) as writer:
        writer.write_table(table)


@pytest.fixture(scope="module")
def runs(smoke_bigrasp_run, tmp_path_factory):
    """The smoke run, `seed1` (a copy with run.seed = 1, images in its preferences, no
    pretraining or adaptation-metrics tables) and `partial` (config.toml and the first
    rows of metrics.arrow without the footer, as a running or killed writer leaves it)."""
    run, _ = smoke_bigrasp_run
    base = tmp_path_factory.mktemp("notebook_runs")
    seed1 = base / "seed1"
    seed1.mkdir()
    config = (run / "config.toml").read_text()
    assert "seed = 0" in config
    (seed1 / "config.toml").write_text(config.replace("seed = 0", "seed = 1", 1))
    for name in ("metrics.arrow", "eval.arrow", "adaptation_eval.arrow", "summary.json"):
        shutil.copy(run / name, seed1 / name)
    prefs = ipc.open_file(run / "preferences.arrow").read_all()
    n = prefs.num_rows
    images = {
        "first_image": pa.array([_png(2 * i) for i in range(n)], pa.binary()),
        "second_image": pa.array([_png(2 * i + 1) for i in range(n)], pa.binary()),
    }
    for name, column in images.items():
        prefs = prefs.set_column(prefs.column_names.index(name), pa.field(name, pa.binary(), nullable=False), column)
    _write(seed1 / "preferences.arrow", prefs)

    partial = base / "partial"
    partial.mkdir()
    (partial / "config.toml").write_text(config.replace('name = "smoke_bigrasp"', 'name = "partial"', 1))
    # What a writer that is still running (or was killed) leaves: the file magic and the
    # IPC stream of the schema, two complete rows and half of the third, no footer.
    batches = ipc.open_file(run / "metrics.arrow").read_all().to_batches(max_chunksize=1)
    two, three = (_stream(batches[:k]) for k in (2, 3))
    two = two[:-8]  # the end-of-stream marker
    assert three.startswith(two)
    (partial / "metrics.arrow").write_bytes(b"ARROW1\0\0" + three[: len(two) + (len(three) - 8 - len(two)) // 2])
    with pytest.raises(pa.ArrowInvalid):
        ipc.open_file(partial / "metrics.arrow")
    return [run, seed1, partial]


def test_python3_kernel_runs_this_python():
    """ipykernel installs its `python3` spec into the venv (sys.prefix/share/jupyter), found
    without any user-level spec; its argv starts `python`, which jupyter_client replaces
    by sys.executable, so the kernel runs this interpreter."""
    spec = KernelSpecManager().get_kernel_spec("python3")
    assert pathlib.Path(spec.resource_dir).is_relative_to(sys.prefix) or spec.resource_dir.endswith("resources"), spec.resource_dir
    assert KernelManager(kernel_name="python3").format_kernel_cmd()[0] == sys.executable


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_saved_clean(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata["kernelspec"]["name"] == "python3"
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{path.name} saved with outputs"
    assert nb.cells[0].cell_type == "markdown" and "BIGRASP_RUNS" in "".join(c.source for c in nb.cells[:2])


def _execute(path: pathlib.Path, runs, monkeypatch) -> list[list[dict]]:
    """Run the notebook; returns each code cell's outputs (the last cell, appended here,
    reports the kernel's sys.prefix)."""
    monkeypatch.setenv("BIGRASP_RUNS", os.pathsep.join(str(r) for r in runs))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    nb.cells.append(nbformat.v4.new_code_cell("import sys; print('KERNEL_PREFIX=' + sys.prefix)"))
    NotebookClient(nb, timeout=180, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
    outputs = [c.outputs for c in nb.cells if c.cell_type == "code"]
    assert f"KERNEL_PREFIX={sys.prefix}" in _text(outputs[-1])
    return outputs[:-1]


def _text(outputs: list[dict]) -> str:
    parts = []
    for o in outputs:
        if o.output_type == "stream":
            parts.append(o.text)
        elif o.output_type in ("execute_result", "display_data"):
            parts.append(o.data.get("text/markdown") or o.data.get("text/plain", ""))
        elif o.output_type == "error":
            parts.append("\n".join(o.traceback))
    return "\n".join(parts)


def _images(outputs: list[dict]) -> int:
    return sum("image/png" in o.get("data", {}) for o in outputs)


def test_learning_curves(runs, monkeypatch):
    cells = _execute(ROOT / "notebooks" / "learning_curves.ipynb", runs, monkeypatch)
    assert "3 run directories" in _text(cells[0])
    assert _images(cells[1]) == 1  # success and return
    assert _images(cells[2]) == 1  # losses
    text = "".join(_text(c) for c in cells)
    assert "seed1: no pretrain_metrics.arrow" in text and "partial: no eval.arrow" in text
    assert "partial s0 (partial): 2 iterations" in text  # the footer-less table's complete rows
    assert _images(cells[4]) == 1  # pretraining, from the smoke run


def test_adaptation(runs, monkeypatch):
    cells = _execute(ROOT / "notebooks" / "adaptation.ipynb", runs, monkeypatch)
    text = "".join(_text(c) for c in cells)
    assert "seed1: no adaptation_metrics.arrow" in text and "partial: no adaptation_eval.arrow" in text
    assert _images(cells[1]) == 1  # adaptation loss of the smoke run
    assert _images(cells[2]) == 1 and "smoke_bigrasp s1 (seed1)" in _text(cells[2])  # deployment bars


def test_preferences(runs, monkeypatch):
    cells = _execute(ROOT / "notebooks" / "preferences.ipynb", runs, monkeypatch)
    text = "".join(_text(c) for c in cells)
    assert "partial: no preferences.arrow" in text
    assert "teacher {'scripted:oracle'}" in text
    assert _images(cells[2]) == 1 and _images(cells[3]) == 1 and _images(cells[4]) == 1
    pairs = cells[5]
    if any(ipc.open_file(runs[0] / "preferences.arrow").read_all().column("first_image").to_pylist()):
        assert _images(pairs) == 2
    else:  # the scripted teacher judges returns: its pairs are listed as text
        assert "no images stored (teacher scripted:oracle)" in _text(pairs) and "query    0: returns" in _text(pairs)
        assert _images(pairs) == 1  # seed1's PNG pairs


def test_results_table(runs, smoke_bigrasp_run, monkeypatch):
    _, summary = smoke_bigrasp_run
    steps = summary["pretraining"]["env_steps"] + summary["env_steps"] + summary["adaptation"]["env_steps"]
    cells = _execute(ROOT / "notebooks" / "results_table.ipynb", runs, monkeypatch)
    assert "partial s0 (partial): no evaluation yet" in _text(cells[1])
    table = _text(cells[2])
    rows = [line for line in table.splitlines() if line.startswith(f"| {TASK} |")]
    assert len(rows) == 1, table  # both seeds in one (task, method) row
    assert "Bi-GRASP SAC (scripted:oracle)" in rows[0] and "| 0, 1 |" in rows[0] and "±" in rows[0]
    assert rows[0].endswith(f"| {steps:,} |")  # pretraining + base + adaptation, per seed
    assert _images(cells[3]) == 1
