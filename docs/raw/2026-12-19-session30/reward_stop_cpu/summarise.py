"""Per-round host time and epochs of the two CPU runs (python summarise.py, from this folder).
Host work after iteration i (query round, checkpoint) is wall[i+1] - wall[i] - t[i+1]."""
import csv

import numpy as np

for v in ["0.97", "1.0"]:
    rows = list(csv.DictReader(open(f"metrics_stop{v}.csv")))
    col = lambda k: np.array([float(r[k]) if r[k] not in ("", "nan") else np.nan for r in rows])  # noqa: E731
    it, w, t, ep = col("iteration"), col("wall_time_s"), col("iteration_time_s"), col("reward_epochs_run")
    host = np.append(np.diff(w) - t[1:], np.nan)
    rnd, ck = it % 4 == 0, it % 20 == 0
    print(f"reward_stop_accuracy {v}: kernel iteration {np.median(t[~rnd & ~ck & (it > 2)]):.2f} s,",
          f"host time of a round (no checkpoint) {np.nanmedian(host[rnd & ~ck]):.2f} s,",
          f"epochs per round median {np.nanmedian(ep[rnd]):.1f} (last 6: {ep[rnd][-6:]}), wall {w[-1]:.0f} s")
