#!/usr/bin/env bash
# On the GPU machine, from the repo root, after `scripts/device_bundle.sh` here:
#   bash scripts/gpu_learn.sh CONFIG.toml[::--set k=v ...] [CONFIG2 ...]
# Runs each pipeline as its own process, concurrently on the one GPU (each gets
# an equal share of its memory), and copies the finished run directories to
# $OUT/runs/<config>-<i> so they come back. Small batches leave an H100 latency-bound, so two
# 2048-env runs side by side cost little more wall time than one.
set -uo pipefail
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
  XLA_PYTHON_CLIENT_MEM_FRACTION=$frac bigrasp-pipeline --quiet run "$cfg" --out "$out/$(basename "$cfg" .toml)-$i" "${extra[@]}" \
    >"$out/stdout-$i.log" 2>&1 &
  pids+=($!)
  i=$((i + 1))
done
rc=0
for p in "${pids[@]}"; do wait "$p" || rc=$?; done
tail -n 5 "$out"/stdout-*.log
exit $rc
