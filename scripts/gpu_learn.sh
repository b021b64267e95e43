#!/usr/bin/env bash
# On the GPU machine, from the repo root, after `scripts/device_bundle.sh` here:
#   bash scripts/gpu_learn.sh CONFIG.toml[::--set k=v ...] [CONFIG2 ...]
# Runs each pipeline to completion, concurrently on the one GPU (each gets an equal
# share of its memory); run directories <config>-<i> come back packed in $OUT/runs.tgz. Small batches
# leave an H100 latency-bound, so two 2048-env runs side by side cost little more
# wall time than one. `gpu_session.sh` with no time limit and no benchmark.
exec bash "$(dirname "$0")/gpu_session.sh" 0 0 "$@"
