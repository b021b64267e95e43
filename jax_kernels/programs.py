"""Traced programs kept across processes.

Tracing a batched MJX step is most of what a process spends building a trainer: on a 2-core
CPU about 10 s of Pick Cube's first iteration, paid again by every resumed run, `eval` and
test process. JAX's persistent compilation cache cannot help with it, as it keys compiled
code on the program that tracing produces. `PersistentProgram` traces a function once per
signature, exports it (`jax.export`: serialized StableHLO) and keeps it under
`<compile cache>/programs/`; a later process with the same fingerprint (what the function
closes over: the env's build arguments), the same sources, versions and signature
deserializes the program instead. The compilation cache then finds its compiled code.

Every process calls through the export, the one that traced included, so a run computes the
same bits whether its program was traced or loaded. Not used across several devices (an
export is lowered for one) or with BIGRASP_PROGRAM_CACHE=0: then the function is jitted as is.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.metadata
import json
import os
import pathlib
import pickle
import re
import tempfile
import threading
import time
import warnings

import jax

# Set to 0 to trace every program in every process (no exports, nothing written).
CACHE_ENV = "BIGRASP_PROGRAM_CACHE"
# Bumped when what a program file holds changes.
FORMAT = 1
# Program files unused this long are deleted when a new one is written: every change to the
# sources keys new files, and nothing else would ever remove the old ones.
STALE_AFTER_S = 14 * 24 * 3600
# The JAX settings that change what a traced function lowers to.
_TRACE_SETTINGS = (
    "jax_enable_x64",
    "jax_default_matmul_precision",
    "jax_threefry_partitionable",
    "jax_default_prng_impl",
    "jax_numpy_rank_promotion",
    "jax_numpy_dtype_promotion",
    "jax_use_shardy_partitioner",
)
_PACKAGES = ("jax_kernels", "mjx_scenes")
_DISTRIBUTIONS = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "numpy")
_lock = threading.Lock()
_warned: set[str] = set()


@functools.cache
def source_digest() -> str:
    """sha256 over every file of the packages programs are traced from, as imported."""
    h = hashlib.sha256()
    for package in _PACKAGES:
        root = pathlib.Path(__import__(package).__file__).parent
        for path in sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
            h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


@functools.cache
def _environment() -> str:
    versions = []
    for name in _DISTRIBUTIONS:
        try:
            versions.append(f"{name}=={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            versions.append(f"{name}==?")
    return "\n".join([f"format {FORMAT}", *versions, source_digest()])


def _settings() -> str:
    return "\n".join(f"{name}={getattr(jax.config, name, None)!r}" for name in _TRACE_SETTINGS)


def cache_directory() -> pathlib.Path | None:
    """Where exported programs are kept: `programs/` beside the compilation cache (None:
    the cache is off)."""
    cache = jax.config.jax_compilation_cache_dir
    return pathlib.Path(cache) / "programs" if cache else None


def enabled() -> bool:
    return os.environ.get(CACHE_ENV, "1") != "0" and jax.device_count() == 1


def _warn_once(message: str) -> None:
    if message not in _warned:
        _warned.add(message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


class PersistentProgram:
    """`fn(*args)` (pytrees of arrays in and out) as a program traced once per signature
    across processes. `name` and `fingerprint` identify what `fn` computes besides its
    arguments: two functions given the same ones must compute the same thing (None: nothing
    identifies it, so it is jitted as is and never persisted). `context` (a
    context-manager factory, e.g. a matmul precision) is entered around tracing and, where
    nothing is exported, around calling."""

    def __init__(self, fn, name: str, fingerprint: str | None, context=None):
        self.fn = fn
        self.name = name
        self.fingerprint = fingerprint
        self._context = context or contextlib.nullcontext
        self._programs: dict[str, tuple[object, object]] = {}
        self._jitted = jax.jit(fn)
        self.traced = 0  # programs this process traced (the others it loaded or reused)

    def __call__(self, *args):
        if self.fingerprint is None or not enabled():
            with self._context():
                return self._jitted(*args)
        leaves, in_tree = jax.tree.flatten(args)
        avals = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in map(jax.typeof, leaves)]
        # Static fields print with their object's address (MJX's contact arrays); what
        # they hold follows from the fingerprint.
        structure = re.sub(r" at 0x[0-9a-fA-F]+", "", str(in_tree))
        signature = "\n".join([structure, *(f"{a.shape} {a.dtype} {a.weak_type}" for a in avals)])
        with _lock:
            if signature not in self._programs:
                self._programs[signature] = self._load_or_export(in_tree, avals, signature)
        exported, out_tree = self._programs[signature]
        if exported is None:  # this signature could not be exported: jitted as is
            with self._context():
                return self._jitted(*args)
        return jax.tree.unflatten(out_tree, exported.call(*leaves))

    def _key(self, signature: str) -> str:
        text = "\n".join([self.name, self.fingerprint, _environment(), _settings(), jax.default_backend(), signature])
        return hashlib.sha256(text.encode()).hexdigest()

    def _load_or_export(self, in_tree, avals, signature: str):
        from jax import export

        directory = cache_directory()
        path = directory / f"{self.name}-{self._key(signature)[:32]}.program" if directory else None
        if path is not None and path.is_file():
            try:
                # Pickled by this module (below) into the user's own cache directory.
                stored = pickle.loads(path.read_bytes())
                program = export.deserialize(bytearray(stored["exported"])), stored["out_tree"]
                os.utime(path)  # in use: not stale
                return program
            except Exception as err:  # a torn or foreign file: trace again and replace it
                _warn_once(f"program cache: {path} unreadable ({type(err).__name__}: {err}); tracing again")
        out_tree = None

        def flat(*leaves):
            nonlocal out_tree
            out_leaves, out_tree = jax.tree.flatten(self.fn(*jax.tree.unflatten(in_tree, leaves)))
            return out_leaves

        try:
            with self._context():
                exported = export.export(jax.jit(flat))(*avals)
        except Exception as err:  # e.g. a custom call jax.export does not take: no cache
            _warn_once(f"program cache: {self.name} cannot be exported ({type(err).__name__}: {err}); tracing it in each process")
            return None, None
        self.traced += 1
        if path is not None:
            self._store(path, exported, out_tree)
        return exported, out_tree

    def _store(self, path: pathlib.Path, exported, out_tree) -> None:
        try:
            blob = pickle.dumps({"exported": bytes(exported.serialize()), "out_tree": out_tree})
        except ImportError as err:  # jax.export serializes with flatbuffers
            _warn_once(f"program cache off: {err}")
            return
        _write_whole(path, blob, "programs are traced in each process")


def _write_whole(path: pathlib.Path, data: bytes, otherwise: str) -> None:
    """`data` into `path` of the cache, then stale files removed. Written whole, then
    renamed: a concurrent process reads the old file or the new. A failure is warned about
    once (`otherwise`: what happens instead) and leaves no partial file."""
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except OSError as err:
        _warn_once(f"program cache: cannot write {path.parent} ({err}); {otherwise}")
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        return
    _remove_stale(path.parent)


def cached_json(name: str, compute):
    """`compute()` (a JSON value that follows from the sources and versions alone), kept
    beside the programs under a key of those, so a later process reads it instead of
    computing it. Computed afresh with the cache off or its file unreadable."""
    directory = cache_directory()
    if directory is None or os.environ.get(CACHE_ENV, "1") == "0":
        return compute()
    key = hashlib.sha256(f"{name}\n{_environment()}".encode()).hexdigest()[:32]
    path = directory / f"{name}-{key}.json"
    if path.is_file():
        try:
            value = json.loads(path.read_text())
            os.utime(path)  # in use: not stale
            return value
        except (OSError, ValueError) as err:  # a torn or foreign file: compute and replace it
            _warn_once(f"program cache: {path} unreadable ({type(err).__name__}: {err}); computing it again")
    value = compute()
    _write_whole(path, json.dumps(value).encode(), f"{name} is computed in each process")
    return value


def _remove_stale(directory: pathlib.Path) -> None:
    """Delete the program (and cached JSON) files of `directory` not used for STALE_AFTER_S."""
    cutoff = time.time() - STALE_AFTER_S
    for old in [*directory.glob("*.program"), *directory.glob("*.json")]:
        try:
            if old.stat().st_mtime < cutoff:
                old.unlink()
        except OSError:
            pass  # another process removed or replaced it
