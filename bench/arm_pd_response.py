"""How far does one full action move each arm joint within a control step, per arm PD?

  python bench/arm_pd_response.py [--steps 1 3]

For Pick Cube's right arm at its home pose, in CPU MuJoCo: per joint, the share of the
0.1 rad delta that a +1 action on that joint alone realises after 1 (and 3) control steps of
50 ms, with mjx_panda's gains (every task's default) and with ManiSkill's
(`task.maniskill_arm_gains`). With `pd_joint_delta_pos` the target is re-based on the current
joint position every step, so this share is also how far the policy's action noise moves
the joint. Prints one JSON line per gain set.
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

from jax_kernels.envs import make_env
from jax_kernels.envs.two_panda import joint_step_response


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, nargs="+", default=[1, 3])
    args = parser.parse_args()
    for maniskill in (False, True):
        env = make_env("two_robot_pick_cube", maniskill_arm_gains=maniskill)
        qpos = np.asarray(env.reset(jax.random.PRNGKey(0)).data.qpos)
        row = {"arm_gains": "maniskill" if maniskill else "mjx_panda"}
        for steps in args.steps:
            row[f"share_after_{steps}_steps"] = [
                round(joint_step_response(env.model, 1, qpos, j, steps), 3) for j in range(7)
            ]
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
