"""bigrasp: the `bigrasp-pipeline` command (Rust, via pyo3) over the JAX/MJX kernels."""

from __future__ import annotations

import json
import os


def resolve_config(path: str | os.PathLike, overrides: list[str] | tuple[str, ...] = ()) -> dict:
    """A pipeline config file (or a run directory's `config.toml`) resolved as `run`
    resolves it: `key=value` overrides applied, every default filled in, validated. The
    dict the kernels read (`jax_kernels.api.make_trainer(json.dumps(cfg))`), also for a
    file written by an older version without the keys added since. ValueError names the
    file, the key and the allowed values of a bad one."""
    from bigrasp._native import resolve_config as native

    return json.loads(native(os.fspath(path), list(overrides)))
