#!/usr/bin/env bash
# Pack run directories for the trip back from the GPU machine:
#   bash scripts/pack_runs.sh OUT.tgz PARENT_DIR RUN_NAME...
# Leaves out each checkpoint's state.npz (every env state: hundreds of MB at 4,096 envs)
# and the previous checkpoint versions, keeping portable.npz (networks, optimisers, keys,
# counters), so `run --resume` can go on with the run on another machine (fresh envs).
# An archive over 15 MiB (a returned file may have 16) is split into OUT.tgz.00, .01, ...;
# `cat OUT.tgz.* > OUT.tgz` joins them.
set -euo pipefail
tgz=${1:?OUT.tgz}; parent=${2:?PARENT_DIR}; shift 2
tar czf "$tgz" --exclude=state.npz --exclude='.*.prev' --exclude='.*.partial' -C "$parent" "$@"
if [ "$(stat -c %s "$tgz")" -gt $((15 * 1024 * 1024)) ]; then
  split -b 15m -d "$tgz" "$tgz."
  rm "$tgz"
fi
ls -l "$tgz"* >&2
