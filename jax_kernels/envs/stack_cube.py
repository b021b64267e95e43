"""Two Robot Stack Cube (FACTS section 1): the right arm brings green cube B to the goal disc,
the left arm stacks blue cube A on it.

A spawns on the left (out of the right arm's reach), B on the right; the goal disc
(radius 0.06) lies on the midline between the arms (x in [-0.05, 0.05], y = 0), as
the report describes (upstream ManiSkill's code puts it at y = -0.1).
Success: A on B (xy offset <= 0.0333, height offset within 0.005 of 0.04), B within
0.06 of the goal in xy, neither cube grasped. 100-step episodes.

Observation (76), index ranges:
  [0:18]  qpos left (9), right (9)      [18:36] qvel left, right
  [36:50] TCP pose left, right (position 3 + quaternion w x y z 4 each)
  [50:57] cube A position, quaternion   [57:64] cube B position, quaternion
  [64:67] goal position                 [67:70] A - left TCP
  [70:73] B - right TCP                 [73:76] goal - B
Reward: FACTS section 1's staged reward (max 10, normalised by 10), see `stack_cube_reward`.
Randomisation (ramped like the YCB tasks): each cube draws its own density factor
(mass and inertia scale with it; the size stays, so stacking geometry is fixed)
and friction factor (on its pairs; the cube-cube pair gets the geometric mean);
per-episode observation noise on both cubes' positions; the disturbance push acts
on cube A, the one lifted onto the other.
Privileged (`privileged`, 14): density A, B; friction A, B; quaternion A, B;
left gripper contact impulse on A, right gripper contact impulse on B (N s).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from jax_kernels.envs.objects import ramp
from jax_kernels.envs.pick_cube import PickCubeEnv, reach
from jax_kernels.envs.randomization import Randomization
from jax_kernels.envs.two_panda import TwoPandaModel, arm_gains, contact_impulse, contact_touching, quat_from_yaw
from mjx_scenes.two_panda import PHYSICS_DT, build_scene_xml, stack_cube_spec

HALF = 0.02
OBS_SIZE = 76
MAX_REWARD = 10.0
GOAL_RADIUS = 0.06
A_Y = (-0.2, -0.1)
B_Y = (0.1, 0.2)
X_RANGE = (-0.05, 0.05)
STACK_XY = 0.0333
STACK_Z_TOL = 0.005
# Where the right arm pushes B from: behind it, on the right arm's side.
PUSH_OFFSET = jnp.array([0.0, 0.025, 0.0])


PRIVILEGED_SIZE = 14


@struct.dataclass
class StackCubeTask:
    goal: jax.Array
    left_arm_init: jax.Array
    density: jax.Array  # (2,) factors of cube A, B
    friction: jax.Array  # (2,)


def stack_cube_reward(cube_a, cube_b, goal, left_tcp, right_tcp, a_grasped, b_grasped, finger_open):
    """Staged reward (FACTS section 1). `finger_open`: mean gripper opening in [0, 1].

    Bands: 1 in [0, 1], 2 in [2, 3], 3 in [4, 7], 4 in [8, 9], success 10.
    """
    reach_a = reach(jnp.linalg.norm(cube_a - left_tcp))
    reach_b = reach(jnp.linalg.norm(cube_b + PUSH_OFFSET - right_tcp))
    grasp_a = a_grasped.astype(jnp.float32)
    stage1 = (0.5 * (reach_a + reach_b) + grasp_a) / 2.0
    b_to_goal = jnp.linalg.norm(cube_b[:2] - goal[:2])
    stage2 = 2.0 + (reach(b_to_goal) + grasp_a) / 2.0
    b_placed = b_to_goal <= GOAL_RADIUS
    above_b = cube_b + jnp.array([0.0, 0.0, 2 * HALF])
    right_leave = 1.0 - jnp.tanh(5.0 * jnp.abs(right_tcp[1] - 0.2))
    stage3 = 4.0 + 2.0 * reach(jnp.linalg.norm(cube_a - above_b)) + right_leave
    offset = cube_a - cube_b
    stacked = (jnp.linalg.norm(offset[:2]) <= STACK_XY) & (jnp.abs(offset[2] - 2 * HALF) <= STACK_Z_TOL)
    stage4 = 8.0 + finger_open
    success = stacked & b_placed & ~a_grasped & ~b_grasped
    reward = jnp.select(
        [success, stacked & b_placed, b_placed & a_grasped, a_grasped],
        [MAX_REWARD, stage4, stage3, stage2],
        stage1,
    )
    stage = jnp.select([success, stacked & b_placed, b_placed & a_grasped, a_grasped], [5, 4, 3, 2], 1)
    return reward / MAX_REWARD, stage, success


class StackCubeEnv(PickCubeEnv):
    name = "two_robot_stack_cube"
    noisy_objects = 2

    def __init__(
        self,
        episode_length: int = 100,
        randomization: dict | None = None,
        depth_size: int = 0,
        history_length: int = 0,
        maniskill_arm_gains: bool = False,
    ):
        self.episode_length = episode_length
        self.rand = Randomization.from_config(randomization)
        self.model = TwoPandaModel(build_scene_xml(stack_cube_spec(HALF), arm_gains=arm_gains(maniskill_arm_gains)))
        self._setup_sensors(depth_size, history_length)
        self.left, self.right = self.model.arms
        # Cube A is "the object" of the shared machinery (noise, disturbance).
        self.cube_body = self.model.body_id("cube_a")
        self.cube_geom = self.model.geom_id("cube_a_geom")
        self.cube_qpos = self.model.free_joint_qpos("cube_a")
        self.b_body = self.model.body_id("cube_b")
        self.b_geom = self.model.geom_id("cube_b_geom")
        self.b_qpos = self.model.free_joint_qpos("cube_b")
        m = self.model.mj_model
        bodies = np.array([self.cube_body, self.b_body])
        self.cube_bodies = bodies
        self.base_mass = jnp.asarray(m.body_mass[bodies], jnp.float32)
        self.base_inertia = jnp.asarray(m.body_inertia[bodies], jnp.float32)
        # Per pair: does it involve cube A / cube B (the A-B pair involves both).
        geoms = (self.cube_geom, self.b_geom)
        self.pair_has = jnp.asarray(
            [[g in (m.pair_geom1[p], m.pair_geom2[p]) for g in geoms] for p in range(m.npair)], jnp.float32
        )
        self.base_pair_friction = jnp.asarray(m.pair_friction, jnp.float32)
        self._data_template = self.model.make_data()
        self.spec = self._task_spec(
            "Right arm brings the green cube to the goal, left arm stacks the blue cube on it.", OBS_SIZE, PRIVILEGED_SIZE
        )

    def mjx_model_for(self, task: StackCubeTask) -> mjx.Model:
        m = self.model.mjx_model
        # log-friction factor of a pair: sum over the cubes it involves, / their count.
        log_f = self.pair_has @ jnp.log(task.friction) / jnp.maximum(self.pair_has.sum(axis=1), 1.0)
        return m.replace(
            body_mass=m.body_mass.at[self.cube_bodies].set(self.base_mass * task.density),
            body_inertia=m.body_inertia.at[self.cube_bodies].set(self.base_inertia * task.density[:, None]),
            pair_friction=self.base_pair_friction * jnp.exp(log_f)[:, None],
        )

    def object_mass(self, task: StackCubeTask) -> jax.Array:
        return self.base_mass[0] * task.density[0]

    def _noisy(self, data, obs_noise):
        data = super()._noisy(data, obs_noise)
        return data.replace(qpos=data.qpos.at[self.b_qpos : self.b_qpos + 3].add(obs_noise[21:24]))

    def privileged(self, data, task: StackCubeTask) -> jax.Array:
        quats = [data.xquat[self.cube_body], data.xquat[self.b_body]]
        impulse = jnp.stack(
            [
                contact_impulse(data, self.left.pad_geoms, self.cube_geom, PHYSICS_DT),
                contact_impulse(data, self.right.pad_geoms, self.b_geom, PHYSICS_DT),
            ]
        )
        return jnp.concatenate([task.density, task.friction, *quats, impulse])

    def _initial_data(self, key, rand_beta):
        key, k_density, k_friction = jax.random.split(key, 3)
        d_lo, d_hi = ramp(1.0, *self.rand.density, rand_beta)
        f_lo, f_hi = ramp(1.0, *self.rand.friction, rand_beta)
        density = jax.random.uniform(k_density, (2,), minval=d_lo, maxval=d_hi)
        friction = jax.random.uniform(k_friction, (2,), minval=f_lo, maxval=f_hi)
        k_arm, k_a, k_b, k_yaw, k_goal = jax.random.split(key, 5)
        qpos, ctrl = self._arms_at_home(k_arm)
        a_xy = jax.random.uniform(k_a, (2,), minval=jnp.array([X_RANGE[0], A_Y[0]]), maxval=jnp.array([X_RANGE[1], A_Y[1]]))
        b_xy = jax.random.uniform(k_b, (2,), minval=jnp.array([X_RANGE[0], B_Y[0]]), maxval=jnp.array([X_RANGE[1], B_Y[1]]))
        yaw = jax.random.uniform(k_yaw, (2,), minval=0.0, maxval=2 * jnp.pi)
        for adr, xy, angle in ((self.cube_qpos, a_xy, yaw[0]), (self.b_qpos, b_xy, yaw[1])):
            qpos = qpos.at[adr : adr + 3].set(jnp.array([xy[0], xy[1], HALF]))
            qpos = qpos.at[adr + 3 : adr + 7].set(quat_from_yaw(angle))
        goal_x = jax.random.uniform(k_goal, (), minval=X_RANGE[0], maxval=X_RANGE[1])
        goal = jnp.array([goal_x, 0.0, 0.0])
        data = mjx.kinematics(self.model.mjx_model, self._data_template.replace(qpos=qpos, ctrl=ctrl))
        task = StackCubeTask(goal=goal, left_arm_init=qpos[self.left.qpos[:7]], density=density, friction=friction)
        return data, task

    def observe(self, data, task: StackCubeTask):
        a = data.qpos[self.cube_qpos : self.cube_qpos + 7]
        b = data.qpos[self.b_qpos : self.b_qpos + 7]
        parts = [data.qpos[self.left.qpos], data.qpos[self.right.qpos], data.qvel[self.left.qvel], data.qvel[self.right.qvel]]
        tcps = []
        for arm in (self.left, self.right):
            pos = data.site_xpos[arm.tcp_site]
            tcps.append(pos)
            parts += [pos, data.xquat[self.model.mj_model.site_bodyid[arm.tcp_site]]]
        parts += [a, b, task.goal, a[:3] - tcps[0], b[:3] - tcps[1], task.goal - b[:3]]
        return jnp.concatenate(parts).astype(jnp.float32)

    def _grasping(self, data, arm, geom) -> jax.Array:
        pads = arm.pad_geoms
        return contact_touching(data, int(pads[0]), geom) & contact_touching(data, int(pads[1]), geom)

    def object_grasped(self, data, task) -> jax.Array:
        return self._grasping(data, self.left, self.cube_geom) | self._grasping(data, self.right, self.cube_geom)

    def reward(self, data, task: StackCubeTask):
        fingers = jnp.concatenate([data.qpos[self.left.qpos[7:]], data.qpos[self.right.qpos[7:]]])
        a_grasped = self._grasping(data, self.left, self.cube_geom) | self._grasping(data, self.right, self.cube_geom)
        b_grasped = self._grasping(data, self.left, self.b_geom) | self._grasping(data, self.right, self.b_geom)
        return stack_cube_reward(
            cube_a=data.qpos[self.cube_qpos : self.cube_qpos + 3],
            cube_b=data.qpos[self.b_qpos : self.b_qpos + 3],
            goal=task.goal,
            left_tcp=data.site_xpos[self.left.tcp_site],
            right_tcp=data.site_xpos[self.right.tcp_site],
            a_grasped=a_grasped,
            b_grasped=b_grasped,
            finger_open=jnp.clip(fingers.mean() / 0.04, 0.0, 1.0),
        )
