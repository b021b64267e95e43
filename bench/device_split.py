"""How far one env batch drifts when it is split over devices: the same envs (same reset
keys, same random actions) stepped by one unsplit program and by one split over D
devices, as a data-parallel run lays them out. Prints one JSON line per control step with
the largest difference in the observation and the reward, the env and observation index
where the observation moved most, that env's penetrating contacts (dist < 0) before and
after the step, and the number of envs whose two copies disagree on which contacts
penetrate.

  python bench/device_split.py [--task T] [--envs N] [--devices D] [--steps K] [--platform cpu] [--out FILE.jsonl]

On CPU, D host devices are made with XLA_FLAGS (set here, before JAX starts). The two
programs are compiled for different shapes and round differently (a few 1e-7); contacts
amplify that: rounding flips whether a contact penetrates (Pick YCB, step 2), or an object
tips over an edge (Pick Cube, step 12). Hence a data-parallel run matches the one-device
run statistically, not digit for digit (docs/results.md, 28th and 29th sessions).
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

    def penetrating(state) -> np.ndarray:
        return np.asarray(state.data._impl.contact.dist) < 0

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
        prev_pen = penetrating(whole_state)
        whole_state, split_state = step_whole(whole_state, actions[t]), step_split(split_state, actions[t])
        # Where the drift sits: the env whose observation moved most, its penetrating contacts
        # (dist < 0) before and after the step, and in how many envs the two programs
        # disagree on which contacts penetrate (a discrete branch that rounding flipped).
        obs_diff = np.abs(np.asarray(whole_state.obs, np.float64) - np.asarray(split_state.obs, np.float64))
        worst = int(np.argmax(obs_diff.max(axis=-1)))
        whole_pen, split_pen = penetrating(whole_state), penetrating(split_state)
        row = {
            "step": t + 1,
            "obs": float(obs_diff.max()),
            "reward": max_diff(whole_state.reward, split_state.reward),
            "worst_env": worst,
            "worst_obs_index": int(np.argmax(obs_diff[worst])),
            "worst_env_contacts_before": int(prev_pen[worst].sum()),
            "worst_env_contacts_after": int(whole_pen[worst].sum()),
            "envs_contact_sets_differ": int(np.sum(np.any(whole_pen != split_pen, axis=-1))),
        }
        emit(row, args.out)


if __name__ == "__main__":
    main()
