"""Process-wide JAX set-up, done once before any kernel is built.

Kept free of a top-level `import jax` so the platform can still be chosen.
"""

from __future__ import annotations

import contextlib
import io
import os

_configured = False
_stop_requested = False


def install_stop_handlers() -> None:
    """SIGINT and SIGTERM ask a run to stop: the orchestrator finishes the current
    iteration, checkpoints and exits with code 130. A second SIGINT aborts at once.
    (Only the CLI calls this, from the main thread.)"""
    import signal

    def ask_to_stop(signum, _frame):
        global _stop_requested
        if _stop_requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        _stop_requested = True

    signal.signal(signal.SIGINT, ask_to_stop)
    signal.signal(signal.SIGTERM, ask_to_stop)


def stop_requested() -> bool:
    return _stop_requested


def configure(platform: str = "auto", compilation_cache_dir: str | None = None) -> None:
    """Pick the JAX platform ("cpu", "gpu" or "auto") and enable the persistent compile cache.

    The cache makes a second process (a resumed run, `eval`, the test suite) skip
    the tens of seconds XLA needs to compile an MJX step.
    """
    global _configured
    if _configured:
        return
    # mujoco.mjx probes for the optional Warp backend and prints when it is absent.
    with contextlib.redirect_stdout(io.StringIO()):
        import mujoco.mjx  # noqa: F401
    import jax

    if platform != "auto":
        jax.config.update("jax_platforms", "cuda" if platform == "gpu" else platform)
    cache = compilation_cache_dir or os.environ.get("BIGRASP_JAX_CACHE")
    if cache is None:
        cache = os.path.join(os.path.expanduser("~"), ".cache", "bigrasp", "jax")
    if cache:
        os.makedirs(cache, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    _configured = True


def data_shardings():
    """(per-env batch, replicated) shardings of the data-parallel layout: one mesh axis
    "data" over every device. Env batches split along their first axis; parameters,
    optimiser states and keys are replicated, so under `jit` XLA partitions the env
    steps and all-reduces the gradients (the algorithms have no device branches; on one
    device both shardings are that device)."""
    import jax
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(jax.devices()), ("data",))
    return NamedSharding(mesh, PartitionSpec("data")), NamedSharding(mesh, PartitionSpec())


def device_memory_bytes() -> int:
    """Memory the first device can give this process: the accelerator allocator's limit
    (after XLA_PYTHON_CLIENT_MEM_FRACTION), or the host's available memory on CPU."""
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"])
    with contextlib.suppress(OSError, ValueError, StopIteration):
        with open("/proc/meminfo") as f:
            line = next(ln for ln in f if ln.startswith("MemAvailable:"))
            return int(line.split()[1]) * 1024
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def device_description() -> str:
    import jax

    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", dev.platform)
    return f"{dev.platform}:{kind} x{jax.device_count()}"
