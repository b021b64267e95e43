"""The bench scripts' checkpoint loading: a run's base policy from its parameters only."""

from __future__ import annotations

import json
import pathlib

from bigrasp import resolve_config
from jax_kernels.api import make_trainer


def load_base_trainer(run_dir: pathlib.Path, checkpoint: str):
    """`(cfg, trainer)` for `run_dir/checkpoints/<checkpoint>`: the run's config resolved as
    `run` resolves it (an older run directory's config lacks newer keys) and an abstract
    trainer holding only the checkpoint's parameters, so a GPU-sized run loads on a small
    machine. Exits with a message where there is no such checkpoint."""
    cfg = resolve_config(run_dir / "config.toml")
    path = run_dir / "checkpoints" / checkpoint
    if not (path / "manifest.json").is_file():
        raise SystemExit(f"{path}: no checkpoint there")
    trainer = make_trainer(json.dumps(cfg), abstract=True)
    trainer.load_parameters(str(path))
    return cfg, trainer
