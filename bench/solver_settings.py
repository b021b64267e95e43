"""What do fewer Newton / line-search iterations buy, and what do they cost the grasp?

  python bench/solver_settings.py [--envs 4096] [--settings 4:8 4:4 ...] [--out FILE.jsonl]

Each setting is ITERATIONS:LS_ITERATIONS of the two-Panda scenes' Newton solver (the
committed scenes use 4:8). Under `vmap` MJX's line search is a `scan` of `lax.cond`s, which
become selects, so every env pays all `ls_iterations` bodies of every Newton iteration of
every substep, converged or not: the line search is a fixed share of the physics cost.
Prints one JSON line per setting with, for Two Robot Pick Cube:
  - the scripted right-arm grasp (jax_kernels/envs/scripted.py) at four cube yaws: the
    fraction of carried steps with both pads on the cube, goal reached, success;
  - the largest joint-position difference from the first setting after 50 steps of the
    same random actions on 8 envs;
  - physics-only env-steps/s at --envs envs (random actions, 20 steps after a compile).
Runs on the default device (the GPU machine's GPU; a CPU-only machine's CPU).
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

from physics_precision import grasp_and_speed, write_line
from jax_kernels.envs import make_env

TASK = "two_robot_pick_cube"


def batched(iterations: int, ls_iterations: int):
    """Pick Cube with the solver's iteration counts replaced (before anything is traced)."""
    env = make_env(TASK, episode_length=1000)
    model = env.model.mjx_model
    env.model.mjx_model = model.replace(opt=model.opt.replace(iterations=iterations, ls_iterations=ls_iterations))
    return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


def parse_setting(text: str) -> tuple[int, int]:
    try:
        iterations, ls_iterations = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ITERATIONS:LS_ITERATIONS such as 4:8, got {text!r}") from None
    if iterations < 1 or ls_iterations < 1:
        raise argparse.ArgumentTypeError(f"iteration counts must be >= 1, got {text!r}")
    return iterations, ls_iterations


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=4096)
    parser.add_argument("--settings", type=parse_setting, nargs="+", default=[(4, 8), (4, 4), (4, 2), (2, 4)])
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    key = jax.random.PRNGKey(7)
    reference = None
    for iterations, ls_iterations in args.settings:
        env, reset, step = batched(iterations, ls_iterations)
        fields, qpos = grasp_and_speed(env, reset, step, args.envs, key)
        reference = qpos if reference is None else reference
        line = dict(
            device=jax.devices()[0].device_kind,
            iterations=iterations,
            ls_iterations=ls_iterations,
            max_qpos_diff_vs_first_setting_50_steps=float(np.nanmax(np.abs(qpos - reference))),
            **fields,
        )
        write_line(line, args.out)


if __name__ == "__main__":
    main()
