#!/usr/bin/env bash
# Whether .device's wheel was built from this tree's sources (scripts/source_hash.sh):
#   bash scripts/check_device_bundle.sh [ROOT]
# Run it here before a device call: a stale bundle stops the call on the GPU machine at
# once, after the machine has started (minutes of device time, and a start is often
# refused). .device/setup.sh runs the same check there.
set -euo pipefail
cd "${1:-.}"
if [ ! -f .device/source_hash ]; then
  echo "error: no .device bundle here: run \`make device-bundle\` and carry .device" >&2
  exit 1
fi
if [ "$(bash scripts/source_hash.sh)" != "$(cat .device/source_hash)" ]; then
  echo "error: .device holds a wheel built from other sources than this tree (Rust or Python changed since): run \`make device-bundle\` and carry .device again" >&2
  exit 1
fi
echo ".device matches this tree"
