"""Does the physics' matmul precision matter on this device? (run on the GPU machine)

  python bench/physics_precision.py [--envs 4096] [--out FILE.jsonl]

For JAX's default precision (TF32 on NVIDIA cards since Ampere) and for "highest" (float32):
  - the scripted right-arm grasp of Pick Cube (jax_kernels/envs/scripted.py) at four cube
    yaws: the fraction of carried steps with both pads on the cube, goal reached, success;
  - the largest joint-position difference from the CPU after 50 steps of the same random
    actions on 8 envs;
  - Pick Cube physics-only env-steps/s at --envs envs (random actions, 20 steps).
Prints one JSON line per precision.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jax_kernels.envs import make_env
from jax_kernels.envs.pick_cube import GOAL_THRESHOLD
from jax_kernels.envs.scripted import GRASP_GOAL, scripted_grasp

TASK = "two_robot_pick_cube"
YAWS = [0.0, 15.0, 30.0, 40.0]


def batched(precision):
    env = make_env(TASK, episode_length=1000, physics_precision=precision)
    return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


def random_rollout(reset, step, n, steps, key):
    state = reset(jax.random.split(key, n))
    actions = jax.random.uniform(jax.random.fold_in(key, 1), (steps, n, 16), minval=-1.0, maxval=1.0)
    for t in range(steps):
        state = step(state, actions[t])
    return np.asarray(state.data.qpos)


def physics_speed(reset, step, n, steps=20):
    key = jax.random.PRNGKey(0)
    state = reset(jax.random.split(key, n))
    action = jax.random.uniform(key, (n, 16), minval=-1.0, maxval=1.0)
    state = step(state, action)
    jax.block_until_ready(state.obs)
    start = time.perf_counter()
    for _ in range(steps):
        state = step(state, action)
    jax.block_until_ready(state.obs)
    return n * steps / (time.perf_counter() - start)


def grasp_and_speed(env, reset, step, envs: int, key) -> tuple[dict, np.ndarray]:
    """The scripted grasp at YAWS and the physics speed at `envs` envs, as JSON fields,
    and the joint positions after 50 random steps on 8 envs (for a caller's comparison)."""
    run = scripted_grasp(env, reset, step, YAWS)
    carried = run["grasped"][-30:].mean(axis=0)
    at_goal = np.linalg.norm(run["final_cube"] - GRASP_GOAL, axis=1) < GOAL_THRESHOLD
    qpos = random_rollout(reset, step, 8, 50, key)
    fields = dict(
        grasp_yaw_deg=YAWS,
        grasp_carried_contact=[round(float(v), 3) for v in carried],
        grasp_at_goal=at_goal.tolist(),
        grasp_success=run["success"][-1].tolist(),
        physics_env_steps_per_s=round(physics_speed(reset, step, envs)),
        envs=envs,
    )
    return fields, qpos


def write_line(line: dict, out: str | None) -> None:
    print(json.dumps(line), flush=True)
    if out:
        with open(out, "a") as f:
            f.write(json.dumps(line) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=4096)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    key = jax.random.PRNGKey(7)
    with jax.default_device(jax.devices("cpu")[0]):
        _, cpu_reset, cpu_step = batched("highest")
        reference = random_rollout(cpu_reset, cpu_step, 8, 50, key)
    for precision in (None, "highest"):
        env, reset, step = batched(precision)
        fields, qpos = grasp_and_speed(env, reset, step, args.envs, key)
        line = dict(
            device=jax.devices()[0].device_kind,
            physics_precision=precision or "default",
            max_qpos_diff_vs_cpu_50_steps=float(np.nanmax(np.abs(qpos - reference))),
            **fields,
        )
        write_line(line, args.out)


if __name__ == "__main__":
    main()
