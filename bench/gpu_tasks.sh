#!/usr/bin/env bash
# On the GPU machine, from the repo root, after `scripts/device_bundle.sh` here:
#   bash bench/gpu_tasks.sh [ENVS...]        (default: 4096 8192)
# Physics-only env-steps/s of every task (random actions, randomisation at full
# ramp) and, with BENCH_DEPTH=1, also with both wrist depth cameras on. One JSON
# line each, appended to $OUT/bench_tasks.jsonl. BENCH_DEADLINE (seconds, default
# 540) stops launching new benchmarks so a time-limited call still returns.
set -uo pipefail
source .device/setup.sh || exit 1
envs=("$@"); [ ${#envs[@]} -gt 0 ] || envs=(4096 8192)
deadline=${BENCH_DEADLINE:-540}
tasks=${BENCH_TASKS:-"two_robot_pick_cube two_robot_pick_ycb two_robot_lift_ycb two_robot_stack_cube two_robot_lift_ycb_drawer two_robot_push_box"}
depth_opts=("")
[ "${BENCH_DEPTH:-0}" = 1 ] && depth_opts+=("--set task.depth_cameras=true")
for n in "${envs[@]}"; do
  for task in $tasks; do
    for extra in "${depth_opts[@]}"; do
      if [ "$SECONDS" -ge "$deadline" ]; then echo "deadline reached, stopping" >&2; exit 0; fi
      # shellcheck disable=SC2086
      bigrasp-pipeline --quiet --json bench --physics-only --task "$task" --envs "$n" --iters "${BENCH_ITERS:-5}" \
        --set run.platform=gpu --set randomization.enabled=true --set randomization.end_step=1 $extra \
        | tee -a "${OUT:-/tmp}/bench_tasks.jsonl"
    done
  done
done
