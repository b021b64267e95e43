#!/usr/bin/env bash
# One GPU call that does the most when starts are scarce (on the GPU machine, from the
# repo root, after `scripts/device_bundle.sh` here):
#   bash scripts/gpu_session.sh LEARN_SECONDS BENCH_SECONDS CONFIG[::--set ...] ...
# Trains the given pipelines concurrently (each killed after LEARN_SECONDS; run
# directories land in $OUT/runs as they are written, so a cut run still comes back),
# then benchmarks physics of every task at 4096 envs (BENCH_ENVS: other sizes, e.g. "8192";
# BENCH_DEPTH=1: with depth too) until BENCH_SECONDS more have passed (nothing else on the
# GPU by then, so the numbers are clean). The benchmark's compile pass, which is CPU-bound
# and fills JAX's compilation cache (bench/gpu_tasks.sh), runs beside the learning runs, so
# the GPU idles only for the measured pass. LEARN_SECONDS counts from this script's start,
# so the install on a fresh machine (a minute) comes out of it: a call's LEARN_SECONDS plus
# the packing (seconds) must fit the device's per-call limit. LEARN_SECONDS 0: no time
# limit; BENCH_SECONDS 0: no benchmark. Exit status: the first failed run's (a run stopped
# by LEARN_SECONDS at a checkpoint has not failed); 3 if the set-up left no time to learn.
# The run directories come back as $OUT/runs.tgz with portable checkpoints only
# (scripts/pack_runs.sh): the device returns only a few files per call, of 16 MiB each.
# RUNS_DIR (default $OUT/runs) keeps them elsewhere: a run directory there that holds a
# checkpoint is resumed (`run --resume`), so a second call on the still-warm machine
# with RUNS_DIR=runs (git-ignored, kept between calls) goes on where the first stopped.
# A relative RUNS_DIR outside a git-ignored folder is refused: the next call would not find it.
# On a fresh machine, carry the run instead: save the runs.tgz a call returned (or its
# .00, .01 parts) as runs/carry.tgz here, carry `runs/carry.tgz` and `.device`, and set
# CARRY_RUNS=runs/carry.tgz with the same RUNS_DIR (scripts/unpack_runs.sh: a warm machine's
# runs that hold a checkpoint stay as they are, so the same command fits either machine). The
# carry limit (64 MiB) counts the tracked files (about 40 MiB after the forty-ninth session,
# mostly docs/raw's run archives) and `.device` (21 MiB): one portable checkpoint (17 MiB for Push Box) and its labels fit, a second does
# not; pack_runs.sh leaves `checkpoints/pretrain_latest` out of a run past pretraining (a
# resume does not read it; the session-30 Push Box run packed to 11 MiB so).
# SESSION_MEM_FRACTION: each run's share of GPU memory (default 0.9 / number of runs, or
# 0.75 / number of runs beside a benchmark's compile pass), less when another script shares
# the GPU.
set -uo pipefail
started=$SECONDS
learn=${1:?LEARN_SECONDS}; bench=${2:?BENCH_SECONDS}; shift 2
out=${RUNS_DIR:-${OUT:-/tmp/out}/runs}
# The device copies the working tree afresh at every call and removes untracked paths that
# git does not ignore: a RUNS_DIR inside the repo survives to the next call only under an
# ignored folder (runs/). The forty-fifth session resumed `lift/runs` so and started afresh.
top=${out%%/*}
if [[ "$out" != /* ]] && ! grep -qxE "/?${top//./\\.}/?" .gitignore; then
  echo "gpu_session.sh: RUNS_DIR=$out is not under a git-ignored folder (runs/ is), so the next call cannot resume from it; use RUNS_DIR=runs" >&2
  exit 2
fi
# Installed here once, before any child process sources it too.
source .device/setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
n=$#
bench_envs=${BENCH_ENVS:-4096}
share=0.9
compile_pid=
mkdir -p "${OUT:-/tmp/out}"
if [ "$bench" -gt 0 ]; then
  share=0.75
  # Compile only (BENCH_DEADLINE=0 measures nothing); new compiles start until the cap.
  # shellcheck disable=SC2086
  BENCH_DEADLINE=0 BENCH_COMPILE_DEADLINE=${BENCH_COMPILE_DEADLINE:-600} \
    bash bench/gpu_tasks.sh $bench_envs >"${OUT:-/tmp/out}/bench_compile.log" 2>&1 &
  compile_pid=$!
fi
frac=${SESSION_MEM_FRACTION:-$(python3 -c "print(round($share / max($n, 1), 2))")}
mkdir -p "$out"
if [ -n "${CARRY_RUNS:-}" ]; then
  # The runs.tgz of an earlier call with the same RUNS_DIR, carried: a fresh machine
  # unpacks its runs (and resumes them below); a warm one keeps its own, env states too.
  bash scripts/unpack_runs.sh "$CARRY_RUNS" "$(dirname "$out")" || exit 1
fi
limit=()
if [ "$learn" -gt 0 ]; then
  # The forty-sixth session's first call gave its runs 540 s after a fresh machine's
  # install: the device's 600-s limit stopped the call before it packed, and nothing came back.
  setup=$((SECONDS - started)); left=$((learn - setup))
  if [ "$left" -lt 1 ]; then
    echo "gpu_session.sh: set-up took ${setup} s of LEARN_SECONDS=$learn; no time is left to learn" >&2
    exit 3
  fi
  echo "gpu_session.sh: ${left} s of LEARN_SECONDS=$learn left to learn after ${setup} s of set-up" >&2
  limit=(timeout --preserve-status --signal=TERM --kill-after=120 "$left")
fi
pids=()
i=0
for spec in "$@"; do
  cfg=${spec%%::*}
  extra=()
  [[ "$spec" == *::* ]] && read -r -a extra <<<"${spec#*::}"
  # --preserve-status: a run stopped by the limit exits 130 (checkpointed), a failed one
  # its own status; --kill-after: one that hangs after the stop is killed (137). SIGTERM,
  # not SIGINT: `timeout` signals its child and then its own process group, and a second
  # SIGINT aborts a run without its checkpoint (the forty-third session lost an iteration
  # of two runs so); a second SIGTERM changes nothing.
  dir="$out/$(basename "$cfg" .toml)-$i"
  # Any phase's checkpoint: a run cut in pretraining holds only `pretrain_latest`, one
  # carried from adaptation may hold no base `latest` (scripts/pack_runs.sh).
  if compgen -G "$dir/checkpoints/*/manifest.json" >/dev/null; then
    cmd=(run --resume "$dir")
  else
    cmd=(run "$cfg" --out "$dir" "${extra[@]}")
  fi
  XLA_PYTHON_CLIENT_MEM_FRACTION=$frac "${limit[@]}" \
    bigrasp-pipeline --quiet "${cmd[@]}" >>"$out/stdout-$i.log" 2>&1 &
  pids+=($!)
  i=$((i + 1))
done
rc=0
i=0
for p in "${pids[@]}"; do
  wait "$p"; s=$?
  if [ "$s" -eq 130 ] && [ "$learn" -gt 0 ]; then
    echo "run $i: stopped at its LEARN_SECONDS limit ($learn s) at a checkpoint; run --resume goes on" >&2
    s=0
  fi
  [ "$rc" -ne 0 ] || rc=$s
  i=$((i + 1))
done
[ "$n" -gt 0 ] && tail -n 5 "$out"/stdout-*.log
pack_runs() {
  bash scripts/pack_runs.sh "${OUT:-/tmp/out}/runs.tgz" "$(dirname "$out")" "$(basename "$out")" || return
  [ -n "${RUNS_DIR:-}" ] || rm -rf "$out"
}
[ "$n" -gt 0 ] && pack_runs
if [ "$bench" -gt 0 ]; then
  wait "$compile_pid"
  # shellcheck disable=SC2086
  BENCH_COMPILE_JOBS=0 BENCH_CACHE_FILLED=1 BENCH_DEADLINE=$bench bash bench/gpu_tasks.sh $bench_envs
fi
exit $rc
