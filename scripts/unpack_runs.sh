#!/usr/bin/env bash
# Unpack what scripts/pack_runs.sh packed, for a resume on a fresh machine:
#   bash scripts/unpack_runs.sh ARCHIVE.tgz DEST
# ARCHIVE.tgz may also be given as the parts pack_runs.sh splits a large archive into
# (ARCHIVE.tgz.00, .01, ...: name the archive, the parts are found). Each top-level entry
# of the archive (a run directory, or the folder of run directories gpu_session.sh packs)
# lands under DEST, except run directories that already hold a checkpoint there: on a
# still-warm machine those are the same run, with its env states too, and stay as they are.
set -euo pipefail
archive=${1:?ARCHIVE.tgz}; dest=${2:?DEST}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
if [ -f "$archive" ]; then
  tar xzf "$archive" -C "$tmp"
elif compgen -G "$archive.[0-9]*" >/dev/null; then
  cat "$archive".[0-9]* | tar xz -C "$tmp"
else
  echo "unpack_runs.sh: no archive $archive (nor its parts $archive.00, ...)" >&2
  exit 1
fi
mkdir -p "$dest"
kept=0
unpacked=0
# Every run directory in the archive: the folder holding a checkpoints/ folder.
while IFS= read -r checkpoints; do
  run=${checkpoints%/checkpoints}
  rel=${run#"$tmp"/}
  if compgen -G "$dest/$rel/checkpoints/*/manifest.json" >/dev/null; then
    echo "unpack_runs.sh: $dest/$rel already holds a checkpoint; left as it is" >&2
    rm -rf "$run"
    kept=$((kept + 1))
  else
    unpacked=$((unpacked + 1))
  fi
done < <(find "$tmp" -mindepth 2 -maxdepth 3 -type d -name checkpoints)
# What is left (new run directories, logs beside them) goes over, merging folders and
# never replacing a file already there.
tar cf - -C "$tmp" . | tar xf - -C "$dest" --skip-old-files
echo "unpack_runs.sh: $unpacked run(s) unpacked into $dest, $kept left as they were" >&2
