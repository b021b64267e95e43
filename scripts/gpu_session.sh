#!/usr/bin/env bash
# One GPU call that does the most when starts are scarce (on the GPU machine, from the
# repo root, after `scripts/device_bundle.sh` here):
#   bash scripts/gpu_session.sh LEARN_SECONDS BENCH_SECONDS CONFIG[::--set ...] ...
# Trains the given pipelines concurrently (each killed after LEARN_SECONDS; run
# directories land in $OUT/runs as they are written, so a cut run still comes back),
# then benchmarks physics of every task at 4096 envs until BENCH_SECONDS more have
# passed (nothing else on the GPU by then, so the numbers are clean).
set -uo pipefail
learn=${1:?LEARN_SECONDS}; bench=${2:?BENCH_SECONDS}; shift 2
source .device/setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
n=$#
frac=$(python3 -c "print(round(0.9 / max($n, 1), 2))")
out=${OUT:-/tmp/out}/runs
mkdir -p "$out"
pids=()
i=0
for spec in "$@"; do
  cfg=${spec%%::*}
  extra=()
  [[ "$spec" == *::* ]] && read -r -a extra <<<"${spec#*::}"
  XLA_PYTHON_CLIENT_MEM_FRACTION=$frac timeout --signal=INT "$learn" \
    bigrasp-pipeline --quiet run "$cfg" --out "$out/$(basename "$cfg" .toml)-$i" "${extra[@]}" \
    >"$out/stdout-$i.log" 2>&1 &
  pids+=($!)
  i=$((i + 1))
done
for p in "${pids[@]}"; do wait "$p"; done
tail -n 3 "$out"/stdout-*.log
BENCH_DEADLINE=$bench bash bench/gpu_tasks.sh 4096
