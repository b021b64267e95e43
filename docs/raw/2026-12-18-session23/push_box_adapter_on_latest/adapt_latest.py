"""Adaptation over a run's `latest` base checkpoint, in process, and its deployment evaluation."""
import json, sys, time, tomllib
import numpy as np
from jax_kernels.api import AdaptTrainer

run, ckpt, iters = sys.argv[1], sys.argv[2], int(sys.argv[3])
cfg_json = json.dumps(tomllib.loads(open(f"{run}/config.toml").read()))
t = AdaptTrainer(cfg_json, f"{run}/checkpoints/{ckpt}")
t0 = time.time()
for i in range(iters):
    m = t.train_iteration()
    print(i + 1, {k: round(float(np.asarray(v)), 4) for k, v in m.items()}, f"{time.time()-t0:.0f}s", flush=True)
out = t.evaluate()
print(json.dumps({k: float(np.mean(v)) for k, v in out.items()}))
t.save_checkpoint(f"/tmp/diag/adapter_from_{ckpt}")
