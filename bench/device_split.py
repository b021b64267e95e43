"""How far one env batch drifts when it is split over devices: the same envs (same reset
keys, same random actions) stepped by one unsplit program and by one split over D
devices, as a data-parallel run lays them out. Prints one JSON line per control step with
the largest difference in the observation and the reward.

  python bench/device_split.py [--task T] [--envs N] [--devices D] [--steps K] [--platform cpu] [--out FILE.jsonl]

On CPU, D host devices are made with XLA_FLAGS (set here, before JAX starts). The two
programs are compiled for different shapes and round differently (a few 1e-7); contacts
can amplify that within a step, which is why a data-parallel run with YCB objects matches
the one-device run statistically, not digit for digit (docs/results.md, 28th session).
"""

from __future__ import annotations

import argparse
import os


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="two_robot_pick_ycb")
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--devices", type=int, default=2)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--platform", default="cpu")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    if args.envs % args.devices:
        parser.error(f"--envs {args.envs} is not a multiple of --devices {args.devices}")
    if args.platform == "cpu":
        flag = f"--xla_force_host_platform_device_count={args.devices}"
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}"

    from jax_kernels.runtime import configure

    configure(args.platform)
    import jax
    import numpy as np

    from _jsonl import emit
    from jax_kernels.envs import batched_step, make_env
    from jax_kernels.runtime import env_batch_shardings

    if jax.device_count() != args.devices:
        parser.error(f"--devices {args.devices}: JAX sees {jax.device_count()} (on GPUs, pick them with CUDA_VISIBLE_DEVICES)")

    def max_diff(a, b) -> float:
        pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
        return max((float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)))) for x, y in pairs if np.size(x)), default=0.0)

    env = make_env(args.task)
    keys = jax.random.split(jax.random.PRNGKey(0), args.envs)
    reset = jax.vmap(env.reset)
    split = env_batch_shardings(jax.eval_shape(reset, keys))
    whole_state = jax.jit(reset)(keys)
    split_state = jax.jit(reset, out_shardings=split)(keys)
    emit({"task": args.task, "envs": args.envs, "devices": args.devices, "step": 0, "state": max_diff(whole_state, split_state)}, args.out)
    step = batched_step(env)
    step_whole, step_split = jax.jit(step), jax.jit(step, out_shardings=split)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (args.steps, args.envs, env.spec.action_size), minval=-1.0, maxval=1.0)
    for t in range(args.steps):
        whole_state, split_state = step_whole(whole_state, actions[t]), step_split(split_state, actions[t])
        row = {"step": t + 1, "obs": max_diff(whole_state.obs, split_state.obs), "reward": max_diff(whole_state.reward, split_state.reward)}
        emit(row, args.out)


if __name__ == "__main__":
    main()
