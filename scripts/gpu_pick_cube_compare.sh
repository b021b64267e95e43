#!/usr/bin/env bash
# One GPU call comparing Pick Cube PPO without and with `task.grasp_shaping` (on the GPU
# machine from the repo root, `.device` carried):
#   bash scripts/gpu_pick_cube_compare.sh BASELINE_STEPS SHAPED_SECONDS
# Trains both side by side at 4,096 envs (the baseline for BASELINE_STEPS env steps or until
# SHAPED_SECONDS pass, the shaped run until SHAPED_SECONDS pass), rolls each final policy out with
# bench/pick_cube_stages.py (mean actions, 512 envs) and returns, under $OUT, the run
# directories with portable checkpoints only (scripts/pack_runs.sh: the full ones hold
# the 4,096 env states, over the device's 16 MiB a file) and stages.jsonl.
# BASELINE_STEPS 0: the shaped run alone (the whole GPU), for a short call.
# PICK_CUBE_ENVS (default 4096) and PICK_CUBE_SET (more `--set key=value` words for both
# runs, e.g. "--set ppo.ent_coef=0.001") vary the PPO settings of both runs alike.
# PICK_CUBE_VARIANT (with BASELINE_STEPS 0): `--set` words of a second shaped run,
# "variant", trained beside the shaped one for the same SHAPED_SECONDS (an A/B of a change),
# e.g. PICK_CUBE_VARIANT="--set ppo.gripper_init_log_std=0.0".
# PICK_CUBE_MEM_FRACTION: the shaped run's share of GPU memory (default 0.9 alone, else 0.45).
set -uo pipefail
base_steps=${1:?BASELINE_STEPS}; shaped_s=${2:?SHAPED_SECONDS}
source .device/setup.sh >/dev/null || exit 1
nvidia-smi --query-gpu=name --format=csv,noheader
out=${OUT:-/tmp/out}; runs=runs; mkdir -p "$runs"
cfg=pipelines/two_robot_pick_cube_ppo.toml
# grasp_shaping is explicit on both sides: the committed config turns it on.
common=(--set task.num_envs="${PICK_CUBE_ENVS:-4096}")
# shellcheck disable=SC2206
extra=(${PICK_CUBE_SET:-})
common+=("${extra[@]}")
# mujoco prints an import note on stdout: keep the JSON line only.
# No preallocation: the other run may still hold its share of the GPU.
stages() { XLA_PYTHON_CLIENT_PREALLOCATE=false python bench/pick_cube_stages.py "$runs/$1" --checkpoint latest 2>>"$out/stages.err" | grep "^{" >>"$out/stages.jsonl"; }
# shellcheck disable=SC2206
variant=(${PICK_CUBE_VARIANT:-})
if [ ${#variant[@]} -gt 0 ] && [ "$base_steps" -gt 0 ]; then echo "PICK_CUBE_VARIANT needs BASELINE_STEPS 0" >&2; exit 2; fi
frac=0.45; [ "$base_steps" -gt 0 ] || [ ${#variant[@]} -gt 0 ] || frac=0.9
frac=${PICK_CUBE_MEM_FRACTION:-$frac}  # less when something else shares the GPU
# train NAME MEM_FRACTION [--set ...]: one run, stopped (checkpointed) at SHAPED_SECONDS.
train() {
  XLA_PYTHON_CLIENT_MEM_FRACTION=$2 timeout --signal=TERM "$shaped_s" bigrasp-pipeline --quiet run "$cfg" \
    --out "$runs/$1" "${common[@]}" "${@:3}" >"$out/$1.log" 2>&1
}
train shaped "$frac" --set task.grasp_shaping=true &
shaped=$!
done_runs=(shaped)
if [ ${#variant[@]} -gt 0 ]; then
  train variant 0.45 --set task.grasp_shaping=true "${variant[@]}"
  stages variant
  done_runs+=(variant)
fi
if [ "$base_steps" -gt 0 ]; then
  # Also stopped at SHAPED_SECONDS, so a long baseline ends with the shaped run (resume both).
  train baseline 0.45 --set task.grasp_shaping=false --set train.total_env_steps="$base_steps"
  stages baseline
  done_runs+=(baseline)
fi
wait $shaped
stages shaped
cat "$out/stages.jsonl"
bash scripts/pack_runs.sh "$out/runs.tgz" "$runs" "${done_runs[@]}"
