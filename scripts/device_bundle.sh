#!/usr/bin/env bash
# Build what the GPU machine needs into .device/ (git-ignored, < 64 MiB):
#   .device/wheels/  the bigrasp abi3 wheel + the Python 3.12 wheels the GPU image lacks
#                    (mujoco, mujoco-core, mujoco-mjx, glfw, pyopengl, trimesh)
#   .device/setup.sh installs them into /tmp/site there and exports PYTHONPATH.
# Then one device call runs e.g.:
#   source .device/setup.sh && bigrasp-pipeline bench --task two_robot_pick_cube --envs 4096
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=.device
rm -rf "$OUT/wheels" && mkdir -p "$OUT/wheels"
MUJOCO_VERSION=$("$PY" -c 'import importlib.metadata as m; print(m.version("mujoco"))')
MJX_VERSION=$("$PY" -c 'import importlib.metadata as m; print(m.version("mujoco-mjx"))')

echo "building the bigrasp wheel (release, abi3)..."
# Stripped: the symbols are two thirds of the extension (24 MB unstripped), and every MiB
# of .device is one less for carrying a run directory (the carry limit is 64 MiB).
"$PY" -m maturin build --release --strip --quiet --out "$OUT/wheels" 2>&1 | grep -v '^$' || true
ls "$OUT"/wheels/bigrasp-*.whl >/dev/null

echo "downloading Python 3.12 wheels: mujoco $MUJOCO_VERSION, mujoco-mjx $MJX_VERSION, glfw, pyopengl..."
"$PY" -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 --platform manylinux1_x86_64 --platform any \
  -d "$OUT/wheels" "mujoco==$MUJOCO_VERSION" "mujoco-core==$MUJOCO_VERSION" "mujoco-mjx==$MJX_VERSION" glfw pyopengl trimesh

# mujoco-mjx ships its own test models and meshes (16 of its 20 MB unpacked); nothing
# imports them outside its tests, so the carried wheel leaves them out.
"$PY" - "$OUT"/wheels/mujoco_mjx-*.whl <<'SLIM'
import base64, hashlib, sys, zipfile
path = sys.argv[1]
with zipfile.ZipFile(path) as src:
    entries = [(i, src.read(i)) for i in src.infolist() if "/mjx/test_data/" not in i.filename]
record_name = next(i.filename for i, _ in entries if i.filename.endswith(".dist-info/RECORD"))
lines = []
for info, data in entries:
    if info.filename == record_name:
        continue
    digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
    lines.append(f"{info.filename},sha256={digest},{len(data)}")
lines.append(f"{record_name},,")
with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as dst:
    for info, data in entries:
        if info.filename == record_name:
            data = ("\n".join(lines) + "\n").encode()
        dst.writestr(info, data)
SLIM

bash scripts/source_hash.sh >"$OUT/source_hash"
cat > "$OUT/setup.sh" <<'SETUP'
# Source on the device machine from the repo root: installs the carried wheels.
bash scripts/check_device_bundle.sh >/dev/null || return 1
# Installed once per machine: a second call on a warm machine, or a second script of the
# same call, finds them there (and does not replace files a running process imports).
if ! cmp -s .device/source_hash /tmp/site/.source_hash; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .device/wheels/*.whl || return 1
  cp .device/source_hash /tmp/site/.source_hash
fi
export PYTHONPATH=/tmp/site${PYTHONPATH:+:$PYTHONPATH}
export PATH=/tmp/site/bin:$PATH
export XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_triton_gemm_any=true"
export BIGRASP_JAX_CACHE=/tmp/jax_cache
SETUP
du -sh "$OUT"
ls -la "$OUT/wheels"
