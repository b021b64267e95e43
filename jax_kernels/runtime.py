"""Process-wide JAX set-up, done once before any kernel is built.

Kept free of a top-level `import jax` so the platform can still be chosen.
"""

from __future__ import annotations

import contextlib
import io
import os

# Overrides the config's `run.platform` for every command, e.g. BIGRASP_PLATFORM=cpu to
# evaluate, report or export a GPU run on a laptop.
PLATFORM_ENV = "BIGRASP_PLATFORM"
# 1: trainers compile their evaluation beside their first training iteration on every
# backend; 0: never; unset: on every backend but the CPU (`jax_kernels.api._Trainer`).
BACKGROUND_COMPILE_ENV = "BIGRASP_BACKGROUND_COMPILE"

_configured = False
_stop_requested = False
_barriers = 0


def install_stop_handlers() -> int:
    """SIGINT and SIGTERM ask a run to stop: the orchestrator finishes the current
    iteration, checkpoints and exits with code 130. A second SIGINT aborts at once.
    (Only the CLI calls this, from the main thread.)

    Python runs these handlers only when the main thread next runs Python code, which a
    long compile or a CPU iteration can put off for minutes. So the signal number is also
    written, at once, to a pipe (`signal.set_wakeup_fd`), and the read end is returned:
    the CLI acknowledges the signal from its own thread while the iteration goes on."""
    import signal

    def ask_to_stop(signum, _frame):
        global _stop_requested
        if _stop_requested and signum == signal.SIGINT:
            # Signals that arrive together reach this handler once (CPython keeps one
            # pending flag per signal), so this is a second Ctrl-C the user meant.
            raise KeyboardInterrupt("second SIGINT: aborted without a checkpoint of the iteration under way")
        _stop_requested = True

    signal.signal(signal.SIGINT, ask_to_stop)
    signal.signal(signal.SIGTERM, ask_to_stop)
    read_end, write_end = os.pipe()
    os.set_blocking(write_end, False)
    signal.set_wakeup_fd(write_end, warn_on_full_buffer=False)
    return read_end


def stop_requested() -> bool:
    return _stop_requested


# XLA:CPU (jaxlib 0.10) can wedge for good when it runs an MJX step of 128 or more envs:
# compiled and dispatched, then every worker thread idle and `block_until_ready` waiting
# forever (a 128- or 256-env Push Box or Pick Cube step on a 2-core machine, 5 runs in 6). Its
# concurrency-optimised HLO scheduler is the trigger: with it off the same step runs in
# 0.3 s (docs/reliability.md). Only the CPU backend reads it.
CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"


def _xla_flags_with_cpu_workaround(flags: str) -> str:
    """`flags` plus CPU_SCHEDULER_FLAG, unless the user already chose that setting."""
    if "xla_cpu_enable_concurrency_optimized_scheduler" in flags:
        return flags
    return f"{flags} {CPU_SCHEDULER_FLAG}".strip()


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

    platform = os.environ.get(PLATFORM_ENV) or platform
    if platform not in ("auto", "cpu", "gpu"):
        raise ValueError(f'{PLATFORM_ENV}={platform!r}: expected "auto", "cpu" or "gpu"')
    _background_compile_setting()  # a bad value stops the command before it writes anything
    if platform != "auto":
        jax.config.update("jax_platforms", "cuda" if platform == "gpu" else platform)
    _initialize_distributed(jax, platform)
    if platform == "gpu":
        _require_gpu(jax)
    cache = compilation_cache_dir or os.environ.get("BIGRASP_JAX_CACHE")
    if cache is None:
        cache = os.path.join(os.path.expanduser("~"), ".cache", "bigrasp", "jax")
    if cache:
        os.makedirs(cache, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    _configured = True


def _background_compile_setting() -> bool | None:
    """`BACKGROUND_COMPILE_ENV` as set: True, False, or None where unset."""
    setting = os.environ.get(BACKGROUND_COMPILE_ENV, "")
    if setting not in ("", "0", "1"):
        raise ValueError(f"{BACKGROUND_COMPILE_ENV}={setting!r}: expected 0 or 1 (unset: on except on the CPU)")
    return None if setting == "" else setting == "1"


def background_compile_enabled() -> bool:
    """Whether trainers compile their evaluation beside their first training iteration:
    as `BACKGROUND_COMPILE_ENV` says, else on every backend but the CPU, where the compile
    would take cores from the iteration it runs beside."""
    setting = _background_compile_setting()
    if setting is not None:
        return setting
    import jax

    return jax.default_backend() != "cpu"


def _require_gpu(jax) -> None:
    """Start the CUDA backend now, so that a GPU run directory opened on a machine without
    one fails with what to do instead of an assertion deep inside the first array op."""
    try:
        # jax_platforms is "cuda" by now, so the default backend is the only one started.
        platforms = {d.platform for d in jax.devices()}
        if platforms != {"gpu"}:
            raise RuntimeError(f"devices on platform(s) {sorted(platforms)}")
    except Exception as err:  # jaxlib raises RuntimeError or AssertionError here
        raise RuntimeError(
            f'run.platform is "gpu" but JAX has no usable CUDA backend here ({type(err).__name__}: {err}). '
            f'Use the CPU with `--set run.platform="cpu"` (run, eval) or {PLATFORM_ENV}=cpu (any command), '
            'or install CUDA JAX (README, "GPU").'
        ) from err


def _initialize_distributed(jax, platform: str) -> None:
    """Join a multi-process (multi-host) run when one is configured, before any backend starts:
    - `BIGRASP_COORDINATOR=host:port` with `BIGRASP_NUM_PROCESSES` and `BIGRASP_PROCESS_ID`;
    - or under SLURM with more than one task (`SLURM_NTASKS` > 1), where
      `jax.distributed.initialize()` reads the job's environment itself.
    `BIGRASP_DISTRIBUTED=0` turns both off. Afterwards `jax.devices()` lists every process's
    devices, so `data_shardings` spans all hosts."""
    if os.environ.get("BIGRASP_DISTRIBUTED") == "0":
        return
    coordinator = os.environ.get("BIGRASP_COORDINATOR")
    under_slurm = int(os.environ.get("SLURM_NTASKS", "1") or "1") > 1
    if not coordinator and not under_slurm:
        return
    if platform == "cpu":
        # CPU devices of different processes talk through gloo (tests, CPU clusters).
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if coordinator:
        try:
            count = int(os.environ["BIGRASP_NUM_PROCESSES"])
            index = int(os.environ["BIGRASP_PROCESS_ID"])
        except (KeyError, ValueError) as e:
            raise ValueError(
                "BIGRASP_COORDINATOR is set: BIGRASP_NUM_PROCESSES and BIGRASP_PROCESS_ID must be integers too"
            ) from e
        jax.distributed.initialize(coordinator, num_processes=count, process_id=index)
    else:
        jax.distributed.initialize()


def local_device():
    """This process's first device: where MJX models and data templates go and whose memory
    bounds a run. `jax.devices()[0]` belongs to process 0 in a multi-process run."""
    import jax

    return jax.local_devices()[0]


def process_info() -> tuple[int, int]:
    """(this process's index, number of processes); (0, 1) outside a multi-process run."""
    import jax

    return jax.process_index(), jax.process_count()


def barrier(name: str, timeout_s: float = 1800.0) -> None:
    """Wait until every process of a multi-process run gets here (no-op in a single one).

    Used before the first collective: CPU collectives (gloo) give a peer only 30 s to join,
    which a process still compiling its first program can miss."""
    import jax
    from jax._src import distributed

    global _barriers
    client = distributed.global_state.client
    if jax.process_count() > 1 and client is not None:
        # Barrier ids are single-use: number them (every process passes the same sequence).
        _barriers += 1
        client.wait_at_barrier(f"bigrasp {_barriers}: {name}", int(timeout_s * 1000))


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


def env_batch_shardings(tree):
    """A sharding per leaf of a per-env tree (arrays or shapes) in the data-parallel
    layout: arrays split along their env axis, scalars replicated."""
    import jax

    batch, replicated = data_shardings()
    return jax.tree.map(lambda x: batch if x.ndim else replicated, tree)


def device_memory_bytes() -> int:
    """Memory the first device can give this process: the accelerator allocator's limit
    (after XLA_PYTHON_CLIENT_MEM_FRACTION), or the host's available memory on CPU."""
    stats = local_device().memory_stats() or {}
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
