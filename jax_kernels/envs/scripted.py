"""A scripted right-arm grasp on Two Robot Pick Cube: IK-driven joint deltas in CPU MuJoCo,
physics in MJX. It shows that the physics can hold and carry the cube (the test suite) and
how matmul precision changes that on a GPU (bench/physics_precision.py)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jax_kernels.envs.two_panda import contact_impulse, quat_from_yaw, tcp_down_ik_step
from mjx_scenes.two_panda import PHYSICS_DT

GRASP_CUBE = np.array([0.0, 0.05, 0.02])
GRASP_GOAL = np.array([0.0, 0.15, 0.2])
# (TCP target, gripper action, control steps): above the cube, down, close, carry to the goal.
GRASP_PLAN = (
    (GRASP_CUBE + [0, 0, 0.08], 1.0, 25),
    (GRASP_CUBE, 1.0, 20),
    (GRASP_CUBE, -1.0, 10),
    (GRASP_GOAL, -1.0, 35),
)


def right_arm_ik_action(m: mujoco.MjModel, d: mujoco.MjData, qpos, target, grip) -> np.ndarray:
    """One pd_joint_delta_pos action moving the right TCP toward `target`, hand pointing down."""
    d.qpos[:] = qpos
    dq = tcp_down_ik_step(m, d, m.site("r_tcp").id, np.arange(9, 16), target, rot_gain=0.5)
    action = np.zeros(16)
    action[8:15] = np.clip(dq / 0.1, -1.0, 1.0)
    action[15] = grip
    return action


def scripted_grasp(env, reset, step, yaw_degrees, key=None, plan=GRASP_PLAN, cube_offsets=None) -> dict:
    """Run `plan` (default GRASP_PLAN) on len(yaw_degrees) envs (batched `reset`/`step` of `env`), one cube yaw each.

    `cube_offsets` ((n, 3) m, optional) moves each env's cube away from GRASP_CUBE while the
    plan's targets stay: the hand then comes down off-centre.

    Returns per control step and env: `grasped` (both right pads touch the cube), `success`,
    `squeeze` (pad-cube normal impulse per physics step, N s), `tcp_distance` (cube to right
    TCP, m); and `final_cube` positions.
    """
    n = len(yaw_degrees)
    m = env.model.mj_model
    d = mujoco.MjData(m)
    key = jax.random.PRNGKey(4) if key is None else key
    state = reset(jax.random.split(key, n))
    yaw = jnp.radians(jnp.asarray(yaw_degrees, jnp.float32))
    c = env.cube_qpos
    cube = np.broadcast_to(GRASP_CUBE, (n, 3)) + (0.0 if cube_offsets is None else np.asarray(cube_offsets))
    qpos = state.data.qpos.at[:, c : c + 3].set(jnp.asarray(cube, jnp.float32))
    qpos = qpos.at[:, c + 3 : c + 7].set(jax.vmap(quat_from_yaw)(yaw))
    goal = jnp.broadcast_to(jnp.asarray(GRASP_GOAL, jnp.float32), (n, 3))
    state = state.replace(data=state.data.replace(qpos=qpos), task=state.task.replace(goal=goal))
    impulse = jax.vmap(lambda data: contact_impulse(data, env.right.pad_geoms, env.cube_geom, PHYSICS_DT))
    grasping = jax.vmap(env.right_grasping)
    grasped, success, squeeze, tcp_distance = [], [], [], []
    for target, grip, steps in plan:
        for _ in range(steps):
            qpos = np.asarray(state.data.qpos)
            action = np.stack([right_arm_ik_action(m, d, qpos[i], target, grip) for i in range(n)])
            # step_count held at 0: the plan outlasts any episode length, with no auto-reset.
            state = step(state.replace(step_count=jnp.zeros(n, jnp.int32)), jnp.asarray(action, jnp.float32))
            grasped.append(np.asarray(grasping(state.data)))
            success.append(np.asarray(state.success))
            squeeze.append(np.asarray(impulse(state.data)))
            cube = state.data.qpos[:, c : c + 3]
            tcp_distance.append(np.asarray(jnp.linalg.norm(cube - state.data.site_xpos[:, env.right.tcp_site], axis=1)))
    return dict(
        grasped=np.array(grasped),
        success=np.array(success),
        squeeze=np.array(squeeze),
        tcp_distance=np.array(tcp_distance),
        final_cube=np.asarray(state.data.qpos[:, c : c + 3]),
    )
