"""Does fine-tuning for the asynchronous deployment close its gap? From one finished RMA
PPO run's base and adapter checkpoints, fine-tune the policy once per `--refresh` value
(`finetune.refresh_every`: 1 = z_hat every step, k = held for k episode steps, as the
`async_` deployment evaluation acts) and print each one's deployment evaluations as JSON
lines: z_hat every step (`success_once`, ...), every `adaptation.refresh_every` steps
(`async_...`), and the policy before fine-tuning with the privileged z (`base_...`).

  python bench/finetune_refresh.py RUN_DIR [--refresh 1 10] [--env-steps N] [--evals K]
      [--platform cpu|gpu] [--out FILE.jsonl]

RUN_DIR's `config.toml` sets everything else (its `[finetune]` learning rate, `[ppo]`,
`eval.num_envs`); `--env-steps` defaults to its `finetune.total_env_steps`. Each variant
starts from the same checkpoints and seed, so they differ only in the refresh interval.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import time

import numpy as np

from bigrasp import resolve_config
from _jsonl import emit
from jax_kernels.runtime import configure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=pathlib.Path)
    parser.add_argument("--refresh", type=int, nargs="+", default=[1, 10])
    parser.add_argument("--env-steps", type=int)
    parser.add_argument("--evals", type=int, default=3, help="evaluations per variant, evenly spaced, the last at the end")
    parser.add_argument("--platform", default="auto", choices=["auto", "cpu", "gpu"])
    parser.add_argument("--out", help="append the JSON lines to this file")
    args = parser.parse_args()
    configure(args.platform)
    from jax_kernels.api import FinetuneTrainer

    # Resolved as `run` resolves it: an older run directory's config lacks newer keys.
    cfg = resolve_config(args.run_dir / "config.toml")
    summary = json.loads((args.run_dir / "summary.json").read_text())
    base = args.run_dir / "checkpoints" / (summary.get("best_checkpoint") or "latest")
    adapter = args.run_dir / "checkpoints" / (summary["adaptation"].get("best_checkpoint") or "adapter_latest")
    env_steps = args.env_steps or int(cfg["finetune"]["total_env_steps"])
    for refresh in args.refresh:
        cfg["finetune"]["refresh_every"] = refresh
        trainer = FinetuneTrainer(json.dumps(cfg), str(base), str(adapter))
        iterations = max(1, math.ceil(env_steps / trainer.env_steps_per_iteration))
        eval_at = {round(iterations * (i + 1) / args.evals) for i in range(args.evals)}
        start = time.perf_counter()
        for it in range(1, iterations + 1):
            metrics = trainer.train_iteration()
            if it in eval_at:
                out = trainer.evaluate()
                row = dict(
                    refresh_every=refresh,
                    deployment_refresh_every=trainer.refresh_every,
                    iteration=it,
                    env_steps=it * trainer.env_steps_per_iteration,
                    eval_envs=trainer.eval_envs,
                    z_hat_refresh_fraction=float(metrics["z_hat_refresh_fraction"]),
                    wall_s=round(time.perf_counter() - start, 1),
                    base_checkpoint=str(base),
                    adapter_checkpoint=str(adapter),
                )
                for prefix in ("", "async_", "base_"):
                    for key in ("success_once", "success_at_end", "episode_return"):
                        row[prefix + key] = round(float(np.mean(out[prefix + key])), 4)
                emit(row, args.out)


if __name__ == "__main__":
    main()
