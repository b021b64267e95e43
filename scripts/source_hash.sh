#!/usr/bin/env bash
# One hash of everything the bigrasp wheel is built from (Rust crates, Cargo files,
# pyproject.toml and the Python packages it carries), for the tree at ROOT (default .):
#   bash scripts/source_hash.sh [ROOT]
# device_bundle.sh records it next to the wheel; .device/setup.sh recomputes it on the GPU
# machine and refuses a wheel built from other sources (the wheel's jax_kernels shadow
# the working tree's there).
set -euo pipefail
cd "${1:-.}"
{
  find rust jax_kernels mjx_scenes -type f \( -name '*.py' -o -name '*.rs' -o -name '*.toml' \) -not -path '*/target/*'
  ls Cargo.toml Cargo.lock pyproject.toml
} | LC_ALL=C sort | xargs -d '\n' sha256sum | sha256sum | cut -c1-64
