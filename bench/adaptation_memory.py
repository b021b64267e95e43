"""How much device memory one adaptation iteration needs, from XLA's own buffer assignment,
without running it: pick `task.num_envs`, `adaptation.num_minibatches` and the depth adapter
for a GPU (or a share of one) before spending device time.

    python bench/adaptation_memory.py RUN_DIR [--set adaptation.num_minibatches=64 ...] [--platform cpu]

RUN_DIR holds a finished base phase (its `config.toml` and `checkpoints/best` or `latest`);
`--set` changes the adaptation's settings as `run --base-from RUN_DIR --set ...` would (the
task's too, e.g. `task.depth_cameras=true`). Prints one JSON line: XLA's temporary, argument
and output bytes of the compiled iteration, and the rollout's stored samples among them. The
compiler is the platform's: a CPU figure is an estimate of the GPU's (docs/benchmarks.md,
forty-fourth session).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

from bigrasp import resolve_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=pathlib.Path)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--platform", default="cpu", choices=["cpu", "gpu"])
    args = parser.parse_args()

    from jax_kernels import runtime

    runtime.configure(args.platform)
    import jax

    from jax_kernels import api
    from jax_kernels.rma.adaptation import make_adaptation

    try:
        cfg = resolve_config(args.run_dir / "config.toml", args.set)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    checkpoints = [args.run_dir / "checkpoints" / name for name in ("best", "latest")]
    base = next((c for c in checkpoints if (c / "manifest.json").is_file()), None)
    if base is None:
        raise SystemExit(f"{args.run_dir}: no base checkpoint (checkpoints/best or latest)")
    trainer = api.AdaptTrainer(json.dumps(cfg), str(base), abstract=True)
    _, _, train_iteration, _ = make_adaptation(
        trainer.env, trainer.actor, int(cfg["encoder"]["latent_size"]), trainer.adapt_cfg
    )
    start = time.perf_counter()
    compiled = jax.jit(train_iteration, donate_argnums=0).lower(trainer.state).compile()
    memory = compiled.memory_analysis()
    a = trainer.adapt_cfg
    env_state = trainer.state.env_state
    # What the rollout stores for the update: every step's history, depth images and
    # privileged vector (a lower bound of the temporary bytes).
    stored = (env_state.history, env_state.depth, env_state.privileged)
    per_env = sum(x.size // x.shape[0] * x.dtype.itemsize for x in stored)
    print(
        json.dumps(
            dict(
                run_dir=str(args.run_dir),
                overrides=args.set,
                device=jax.devices()[0].device_kind,
                num_envs=a.num_envs,
                rollout_steps=a.rollout_steps,
                num_minibatches=a.num_minibatches,
                use_depth=a.use_depth,
                depth_rendered=trainer.env.depth is not None,
                temp_bytes=int(memory.temp_size_in_bytes),
                rollout_sample_bytes=int(per_env * a.num_envs * a.rollout_steps),
                argument_bytes=int(memory.argument_size_in_bytes),
                output_bytes=int(memory.output_size_in_bytes),
                compile_s=round(time.perf_counter() - start, 1),
            )
        )
    )


if __name__ == "__main__":
    main()
