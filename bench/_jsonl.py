"""The bench scripts' output: one JSON line per result, printed and appended to `--out`."""

from __future__ import annotations

import json


def emit(row: dict, out: str | None) -> None:
    line = json.dumps(row)
    print(line, flush=True)
    if out:
        with open(out, "a") as f:
            f.write(line + "\n")
