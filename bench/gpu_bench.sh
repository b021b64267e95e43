#!/usr/bin/env bash
# On the GPU machine, from the repo root, after `scripts/device_bundle.sh` here:
#   bash bench/gpu_bench.sh [ENVS...]       (default: 1024 4096 8192)
# Prints one JSON line per env count (physics-only and full PPO env-steps/s) and
# copies them to $OUT/bench.jsonl when $OUT is set.
set -uo pipefail
source .device/setup.sh || exit 1
envs=("$@"); [ ${#envs[@]} -gt 0 ] || envs=(1024 4096 8192)
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
for n in "${envs[@]}"; do
  bigrasp-pipeline --quiet --json bench --task two_robot_pick_cube --envs "$n" --iters "${BENCH_ITERS:-5}" \
    --set run.platform=gpu | tee -a "${OUT:-/tmp}/bench.jsonl"
done
