"""What the batched step's lazy reset saves: physics env-steps/s of `vmap(env.step)` (a
reset computed for every env on every step, then selected away) against `make_env`'s
batched step (resets computed only on steps where some env is done), in one process.

  python bench/lazy_reset.py [--platform gpu] [--case "TASK DEPTH ENVS" ...] [--out FILE.jsonl]

DEPTH is the wrist cameras' size (0: none). Each case rolls two episodes of random
actions at full randomisation under one `lax.scan`, compiles once, then prints the best
of three timed runs as one JSON line.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from _jsonl import emit
from jax_kernels.envs import batched_step, make_env
from jax_kernels.runtime import configure

DEFAULT_CASES = ["two_robot_push_box 0 4096", "two_robot_pick_ycb 0 4096", "two_robot_pick_ycb 32 4096"]


def rollout(step_fn):
    @jax.jit
    def run(state, actions):
        return jax.lax.scan(lambda s, a: (step_fn(s, a), s.reward.sum()), state, actions)

    return run


def timed(fn, *args, repeats: int = 3) -> tuple[float, float]:
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - start
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - start)
    return first, best


def measure(task: str, depth: int, envs: int) -> dict:
    env = make_env(task, **({"depth_size": depth} if depth else {}))
    steps = 2 * env.episode_length
    beta = jnp.ones(envs)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), envs), beta)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, envs, env.spec.action_size), minval=-1.0, maxval=1.0)
    row = dict(task=task, depth=depth, envs=envs, steps=steps, device=jax.devices()[0].device_kind)
    for name, fn in (("every_step", jax.vmap(env.step)), ("lazy", batched_step(env))):
        first, best = timed(rollout(fn), state, actions)
        row[f"{name}_env_steps_per_s"] = round(envs * steps / best)
        row[f"{name}_compile_and_first_s"] = round(first, 1)
    row["speedup"] = round(row["lazy_env_steps_per_s"] / row["every_step_env_steps_per_s"], 3)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--platform", default="auto", choices=["auto", "cpu", "gpu"])
    parser.add_argument("--case", action="append", help='"TASK DEPTH ENVS" (repeatable)')
    parser.add_argument("--out", help="append the JSON lines to this file")
    args = parser.parse_args()
    configure(args.platform)
    for case in args.case or DEFAULT_CASES:
        task, depth, envs = case.split()
        emit(measure(task, int(depth), int(envs)), args.out)


if __name__ == "__main__":
    main()
