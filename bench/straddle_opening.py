"""How far off-centre can an open right hand come down on a Pick Cube cube and still grasp it?

  python bench/straddle_opening.py [OPENING_M ...]   (default: 0.054 0.061 0.07 0.08)

For each finger opening (the distance between the finger frames, what Pick Cube's
finger-alignment term reads), the scripted right arm (jax_kernels/envs/scripted.py) goes
above the cube position and straight down to it with the gripper held at that opening,
then closes and carries to the goal. The cube lies off that position by 0, 5, 10 or 15 mm
along world x or world y, at yaw 0 or 30 deg. Prints one JSON line per opening with the
hand's closing axis (xy unit vector at the end of the descent) and, per case, how far the
descent pushed the cube (m), whether the pads held it after closing and whether the carry
succeeded.

0.054 is the opening the reward paid until the thirteenth session (0.07 between the pad
centres), 0.061 what that session's 20M-step policy held, 0.07 what it pays now.
"""

from __future__ import annotations

import itertools
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jax_kernels.envs import make_env
from jax_kernels.envs.scripted import GRASP_CUBE, GRASP_GOAL, scripted_grasp
from jax_kernels.envs.two_panda import GRIPPER_HIGH, GRIPPER_LOW

OFFSETS_MM = (0, 5, 10, 15)
YAWS = (0.0, 30.0)
ABOVE, DOWN, CLOSE, CARRY = 25, 20, 10, 35


def grip_action(opening: float) -> float:
    """The gripper action whose absolute finger target gives `opening` (two fingers)."""
    return 2.0 * (opening / 2 - GRIPPER_LOW) / (GRIPPER_HIGH - GRIPPER_LOW) - 1.0


def main() -> None:
    openings = [float(a) for a in sys.argv[1:]] or [0.054, 0.061, 0.07, 0.08]
    cases = [(axis, mm, yaw) for axis, mm, yaw in itertools.product("xy", OFFSETS_MM, YAWS) if mm or axis == "x"]
    offsets = np.array([[mm / 1000 * (axis == "x"), mm / 1000 * (axis == "y"), 0.0] for axis, mm, _ in cases])
    env = make_env("two_robot_pick_cube", episode_length=1000)
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    c = env.cube_qpos
    for opening in openings:
        grip = grip_action(opening)
        plan = (
            (GRASP_CUBE + [0, 0, 0.08], grip, ABOVE),
            (GRASP_CUBE, grip, DOWN),
            (GRASP_CUBE, -1.0, CLOSE),
            (GRASP_GOAL, -1.0, CARRY),
        )
        states = []

        def recording_step(state, action):
            states.append(step(state, action))
            return states[-1]

        out = scripted_grasp(env, reset, recording_step, [yaw for *_, yaw in cases], plan=plan, cube_offsets=offsets)
        down = states[ABOVE + DOWN - 1]
        start = GRASP_CUBE[:2] + offsets[:, :2]
        pushed = np.linalg.norm(np.asarray(down.data.qpos[:, c : c + 2]) - start, axis=1)
        pads = np.asarray(down.data.geom_xpos[:, list(env.right.pad_geoms)])
        closing = (pads[:, 1] - pads[:, 0])[:, :2]
        closing = closing / np.linalg.norm(closing, axis=1, keepdims=True)
        held = out["grasped"][ABOVE + DOWN + CLOSE - 1]
        success = out["success"].any(axis=0)
        rows = [
            dict(offset=f"{axis} {mm} mm", yaw_deg=yaw, pushed_m=round(float(p), 4), held=bool(h), success=bool(s))
            for (axis, mm, yaw), p, h, s in zip(cases, pushed, held, success)
        ]
        line = dict(
            opening_m=opening,
            grip_action=round(grip, 3),
            closing_axis_xy=[round(float(v), 3) for v in closing.mean(axis=0)],
            cases=rows,
        )
        print(json.dumps(line), flush=True)


if __name__ == "__main__":
    jnp.zeros(1)  # start the backend before the first scene is built
    main()
