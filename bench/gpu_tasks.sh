#!/usr/bin/env bash
# On the GPU machine, from the repo root, after `scripts/device_bundle.sh` here:
#   bash bench/gpu_tasks.sh [ENVS...]        (default: 4096 8192)
# Physics-only env-steps/s of every task (random actions, randomisation at full
# ramp) and, with BENCH_DEPTH=1, also with both wrist depth cameras on (not Push Box,
# whose sticks have none). One JSON
# line each, appended to $OUT/bench_tasks.jsonl. BENCH_DEADLINE (seconds from this
# script's start, default 540) stops launching new benchmarks so a time-limited
# call still returns.
#
# Each benchmark compiles for 40-60 s and measures for a few seconds, so compiling
# them one after the other would take most of a call. First every benchmark runs
# once with one iteration, BENCH_COMPILE_JOBS (default 6) at a time and without
# GPU memory preallocation, only to fill JAX's persistent compilation cache; the
# measured pass after it, one benchmark at a time, loads the compiled programs.
# BENCH_COMPILE_JOBS=0 skips that pass (BENCH_CACHE_FILLED=1: an earlier run of this script
# with BENCH_DEADLINE=0, which compiles only, filled the cache; scripts/gpu_session.sh runs
# it beside the learning runs). BENCH_CASES picks the exact rows (see below);
# BENCH_ITERS (default 5) the timed iterations per row. BENCH_PLATFORM (default gpu) and
# BENCH_NO_SETUP=1 (use the bigrasp-pipeline on PATH) let the script run elsewhere.
# BENCH_LOOP=1 times the training loop too (no --physics-only): a row's words after the
# task may then name a config, e.g. the SAC loop of a Bi-GRASP config at 4,096 envs:
#   BENCH_LOOP=1 BENCH_CASES="4096 two_robot_push_box_y --config pipelines/push_box_bigrasp.toml
#   --set sac.steps_per_iteration=1" bash bench/gpu_tasks.sh     (one line per row)
set -uo pipefail
[ "${BENCH_NO_SETUP:-0}" = 1 ] || source .device/setup.sh || exit 1
envs=("$@"); [ ${#envs[@]} -gt 0 ] || envs=(4096 8192)
deadline=${BENCH_DEADLINE:-540}
jobs=${BENCH_COMPILE_JOBS:-6}
out=${OUT:-/tmp}
tasks=${BENCH_TASKS:-"two_robot_pick_cube two_robot_pick_ycb two_robot_lift_ycb two_robot_stack_cube two_robot_lift_ycb_drawer two_robot_push_box"}
depth_opts=("")
[ "${BENCH_DEPTH:-0}" = 1 ] && depth_opts+=("--set task.depth_cameras=true")

# One line per benchmark: envs, task, extra --set flags (possibly empty). Every task
# without cameras comes before any with them, so a deadline cuts depth rows first and
# the physics-only rows of one size (the ratio to Pick Cube) come from the same run.
cases=()
for n in "${envs[@]}"; do
  for extra in "${depth_opts[@]}"; do
    for task in $tasks; do
      # Push Box's Panda Sticks carry no wrist cameras.
      [ "$task" = two_robot_push_box ] && [ -n "$extra" ] && continue
      cases+=("$n $task${extra:+ $extra}")  # no trailing blank: xargs -L would join lines
    done
  done
done
# BENCH_CASES (lines "ENVS TASK [--set key=value ...]") replaces the list above.
if [ -n "${BENCH_CASES:-}" ]; then mapfile -t cases < <(printf '%s\n' "$BENCH_CASES" | sed '/^[[:space:]]*$/d'); fi

bench_one() {  # ENVS TASK ITERS [--set ...]
  local n=$1 task=$2 iters=$3 mode=--physics-only
  shift 3
  [ "${BENCH_LOOP:-0}" = 1 ] && mode=
  # shellcheck disable=SC2086
  bigrasp-pipeline --quiet --json bench $mode --task "$task" --envs "$n" --iters "$iters" \
    --set run.platform="${BENCH_PLATFORM:-gpu}" --set randomization.enabled=true --set randomization.start_step=0 --set randomization.end_step=1 "$@"
}
export -f bench_one

if [ "$jobs" -gt 0 ]; then
  # No compile starts after half the deadline (BENCH_COMPILE_DEADLINE), so the measured
  # pass keeps its time; a program that did not compile by then compiles in that pass.
  export COMPILE_UNTIL=$(($(date +%s) + ${BENCH_COMPILE_DEADLINE:-$((deadline / 2))} - SECONDS))
  printf '%s\n' "${cases[@]}" | XLA_PYTHON_CLIENT_PREALLOCATE=false xargs -P "$jobs" -L 1 bash -c \
    '[ "$(date +%s)" -lt "$COMPILE_UNTIL" ] || exit 0; bench_one "$1" "$2" 1 "${@:3}" >/dev/null 2>>"'"$out"'/bench_compile.err"' _
  echo "compile pass done after ${SECONDS} s" >&2
fi
compiled=$([ "$jobs" -gt 0 ] || [ "${BENCH_CACHE_FILLED:-0}" = 1 ] && echo true || echo false)
for line in "${cases[@]}"; do
  if [ "$SECONDS" -ge "$deadline" ]; then echo "deadline reached, stopping" >&2; exit 0; fi
  # shellcheck disable=SC2086
  set -- $line
  # `compile_pass`: the program was (likely) loaded from the cache, so physics_compile_s is not a compile time.
  bench_one "$1" "$2" "${BENCH_ITERS:-5}" "${@:3}" | sed "s/}\$/,\"compile_pass\":$compiled}/" | tee -a "$out/bench_tasks.jsonl"
done
