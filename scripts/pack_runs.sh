#!/usr/bin/env bash
# Pack run directories for the trip back from the GPU machine:
#   bash scripts/pack_runs.sh OUT.tgz PARENT_DIR RUN_NAME...
# Leaves out each checkpoint's state.npz (every env state: hundreds of MB at 4,096 envs)
# and the previous checkpoint versions, keeping portable.npz (networks, optimisers, keys,
# counters), so `run --resume` can go on with the run on another machine (fresh envs).
# Also left out: `checkpoints/pretrain_latest` of a run that has a `latest` checkpoint, the
# base `checkpoints/latest` of a run in or past adaptation whose base phase chose a `best`,
# and archives (`*.tgz`, its parts). scripts/unpack_runs.sh unpacks one on another machine.
# An archive over 15 MiB (a returned file may have 16) is split into OUT.tgz.00, .01, ...;
# `cat OUT.tgz.* > OUT.tgz` joins them.
set -euo pipefail
tgz=${1:?OUT.tgz}; parent=${2:?PARENT_DIR}; shift 2
# A run whose base phase has checkpointed never reads its pretraining checkpoint again
# (a resume goes on from `latest`), so it stays behind: 19 MB for a Bi-GRASP YCB run.
skip=()
for name in "$@"; do
  while IFS= read -r manifest; do
    run=${manifest%/checkpoints/latest/manifest.json}
    skip+=("--exclude=${run#"$parent"/}/checkpoints/pretrain_latest")
  done < <(find "$parent/$name" -maxdepth 4 -path '*/checkpoints/latest/manifest.json')
  # A run whose adaptation phase has checkpointed reads its base policy from the `best`
  # that phases.json names (the checkpoint the adaptation started from) and never its
  # base `latest` again: 4.8 MB for a Lift YCB RMA run at 4,096 envs. Without one (no
  # evaluation after the ramp), `latest` is the base policy and stays.
  while IFS= read -r manifest; do
    run=${manifest%/checkpoints/adapter_latest/manifest.json}
    if [ -f "$run/checkpoints/best/manifest.json" ] && grep -Eq '"best_checkpoint": *"best"' "$run/phases.json" 2>/dev/null; then
      skip+=("--exclude=${run#"$parent"/}/checkpoints/latest")
    fi
  done < <(find "$parent/$name" -maxdepth 4 -path '*/checkpoints/adapter_latest/manifest.json')
done
# Archives beside the runs (a carried runs/carry.tgz) are not runs: they stay behind too.
tar czf "$tgz" --exclude=state.npz --exclude='.*.prev' --exclude='.*.partial' --exclude='*.tgz' \
  --exclude='*.tgz.[0-9][0-9]' "${skip[@]}" -C "$parent" "$@"
if [ "$(stat -c %s "$tgz")" -gt $((15 * 1024 * 1024)) ]; then
  split -b 15m -d "$tgz" "$tgz."
  rm "$tgz"
fi
ls -l "$tgz"* >&2
