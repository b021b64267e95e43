"""Can MJX carry the Pick Cube cube at all? A scripted carry from the held start.

  python bench/pick_cube_carry.py [--envs 32] [--steps 20] [--platform cpu|gpu]

Every env starts as the held curriculum (`task.held_start_fraction`) starts its share of
training episodes: the cube lifted 5-25 cm in the closed right hand. Then one right-arm
joint moves at a constant action (a fraction of the +-0.1 rad per control step of
`pd_joint_delta_pos`) while the right gripper stays shut and every other joint holds. One
JSON line per motion: the share of envs whose right hand still grasps the cube (the reward's
grasp flag) after 5 steps and at the end, the share grasped throughout, the cube's median
height at the end and the share resting on the table (< 3 cm). It tells whether a policy
that drops the cube meets a physics limit (a grasp that no speed keeps) or a learning one.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

# (right-arm joint index 0..6 or None for a hold, action in [-1, 1])
MOTIONS = [(None, 0.0), (0, 0.25), (0, 0.5), (0, 1.0), (1, -0.5), (1, 0.5), (3, 0.5), (5, 0.5), (6, 1.0)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", type=int, default=32)
    parser.add_argument("--steps", type=int, default=20, help="control steps per motion")
    parser.add_argument("--platform", default="cpu", choices=["cpu", "gpu"])
    args = parser.parse_args()

    from jax_kernels.runtime import configure

    configure(args.platform)
    import jax
    import jax.numpy as jnp

    from jax_kernels.envs import batched_reset, batched_step, make_env
    from jax_kernels.envs.two_panda import ACTION_PER_ARM, GRIPPER_ACTIONS

    env = make_env("two_robot_pick_cube", held_start_fraction=1.0)
    n = args.envs
    start = batched_reset(env)(jax.random.split(jax.random.PRNGKey(0), n), jnp.zeros(n))
    step = jax.jit(batched_step(env))
    grasping = jax.jit(jax.vmap(env.right_grasping))
    cube_z = env.cube_qpos + 2
    left_grip, right_grip = GRIPPER_ACTIONS
    for joint, action in MOTIONS:
        actions = np.zeros((n, env.spec.action_size), np.float32)
        actions[:, left_grip], actions[:, right_grip] = 1.0, -1.0  # left hand open, right shut
        if joint is not None:
            actions[:, ACTION_PER_ARM + joint] = action  # the right arm's joints follow the left's 8
        actions = jnp.asarray(actions)  # on the device once per motion, not per step
        state, grasped, heights = start, [], []
        for _ in range(args.steps):
            state = step(state, actions)
            grasped.append(np.asarray(grasping(state.data)))
            heights.append(np.asarray(state.data.qpos[:, cube_z]))
        grasped, heights = np.stack(grasped), np.stack(heights)
        line = dict(
            right_joint=joint,
            action=action,
            grasped_after_5=float(grasped[min(4, args.steps - 1)].mean()),
            grasped_at_end=float(grasped[-1].mean()),
            grasped_throughout=float(grasped.all(0).mean()),
            cube_height_start=float(np.median(heights[0])),
            cube_height_end_median=float(np.median(heights[-1])),
            on_table_at_end=float((heights[-1] < 0.03).mean()),
        )
        print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
