"""Two Robot Lift YCB: both arms lift a round YCB object too large for one gripper.

Round objects (balls and round fruit) are enlarged to a nominal diameter of 18 cm
(the gripper opens 8 cm), then drawn with the usual scale / density / friction
ranges. The object starts on the midline (x, y in [-0.05, 0.05], random yaw); the
goal is above it at the object's resting height + [0.05, 0.15] m.

Reward: the report's Algorithm 3, exactly (max 12, normalised by 12):
  contact b_arm = a finger pad of that arm touches the object (the report thresholds
  the finger-object contact impulse); under = both in contact and both TCPs more
  than 3 cm below the object's centre; r = 2 * under + under * 3 (1 - tanh(5 d_goal))
  + above * static, where above = object higher than the goal and both in contact,
  static = mean over arms of 1 - tanh(5 ||qvel[1:-2]||); on success + 5 + static.
Success: above, and every arm joint of both arms slower than 0.2 rad/s.

Approach stage (`approach_reward`, on by default; a documented deviation): Algorithm 3
alone pays exactly 0 until both pads touch the object with both TCPs under it, and a
GPU run of 5M steps never left that plateau (docs/results.md). Before under-contact
(and not above), each TCP is drawn to a point on its own side of the object, 30 deg
below the equator, and each touching pad adds 0.25: in [0, 1.5], below the 2 of
under-contact, so the stages stay ordered and the maximum stays 12. `approach_reward
= False` (config `task.approach_reward = false`) gives Algorithm 3 exactly.
Observation, privileged vector and action: as Two Robot Pick YCB.
"""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from jax_kernels.envs.objects import ObjectTable
from jax_kernels.envs.pick_cube import STATIC_QVEL
from jax_kernels.envs.pick_ycb import PickYcbEnv, PickYcbTask
from jax_kernels.envs.two_panda import contact_touching, quat_from_yaw
from mjx_scenes.ycb import CATALOG, ROUND_OBJECT_IDS

LIFT_DIAMETER = 0.18
MAX_REWARD = 12.0
SPAWN_XY = 0.05
GOAL_LIFT = (0.05, 0.15)
UNDER_MARGIN = 0.03
APPROACH_MAX = 1.5
# Approach points on the object's surface, 30 deg below its equator on each arm's side.
_APPROACH_SIDE, _APPROACH_DOWN = float(np.cos(np.pi / 6)), float(np.sin(np.pi / 6))


def reach(d):
    return 1.0 - jnp.tanh(5.0 * d)


def approach_reward(obj_pos, radius, left_tcp, right_tcp, left_contact, right_contact):
    """The approach stage (module docstring), in [0, APPROACH_MAX]. The left arm stands at -y."""
    offset = radius * jnp.array([0.0, _APPROACH_SIDE, -_APPROACH_DOWN])
    left_target = obj_pos + offset * jnp.array([1.0, -1.0, 1.0])
    right_target = obj_pos + offset
    near = 0.5 * (reach(jnp.linalg.norm(left_tcp - left_target)) + reach(jnp.linalg.norm(right_tcp - right_target)))
    return near + 0.25 * (left_contact.astype(jnp.float32) + right_contact.astype(jnp.float32))


def lift_ycb_reward(
    obj_pos, goal, left_tcp, right_tcp, left_contact, right_contact, left_qvel, right_qvel, radius=None
):
    """Algorithm 3 on one env; qvel are the arms' 9 joint velocities. Returns (r / 12, stage, success).

    With the object's `radius`, the approach stage is added before under-contact."""
    both = left_contact & right_contact
    under = both & (left_tcp[2] < obj_pos[2] - UNDER_MARGIN) & (right_tcp[2] < obj_pos[2] - UNDER_MARGIN)
    r_lift = 3.0 * reach(jnp.linalg.norm(goal - obj_pos))
    above = (obj_pos[2] > goal[2]) & both
    static = 0.5 * (reach(jnp.linalg.norm(left_qvel[1:-2])) + reach(jnp.linalg.norm(right_qvel[1:-2])))
    arms_static = jnp.all(jnp.abs(left_qvel[:7]) <= STATIC_QVEL) & jnp.all(jnp.abs(right_qvel[:7]) <= STATIC_QVEL)
    success = above & arms_static
    r = 2.0 * under + jnp.where(under, r_lift, 0.0) + jnp.where(above, static, 0.0)
    r = r + jnp.where(success, 5.0 + static, 0.0)
    if radius is not None:
        approach = approach_reward(obj_pos, radius, left_tcp, right_tcp, left_contact, right_contact)
        r = r + jnp.where(under | above, 0.0, approach)
    stage = jnp.select([success, above, under], [3, 2, 1], 0)
    return r / MAX_REWARD, stage, success


class LiftYcbEnv(PickYcbEnv):
    name = "two_robot_lift_ycb"

    def __init__(
        self,
        episode_length: int = 50,
        object_ids=ROUND_OBJECT_IDS,
        randomization: dict | None = None,
        depth_size: int = 0,
        history_length: int = 0,
        approach_reward: bool = True,
        maniskill_arm_gains: bool = False,
    ):
        self.approach_reward = approach_reward
        super().__init__(
            episode_length=episode_length,
            object_ids=object_ids,
            randomization=randomization,
            depth_size=depth_size,
            history_length=history_length,
            maniskill_arm_gains=maniskill_arm_gains,
        )
        base_scale = [LIFT_DIAMETER / (2 * CATALOG[i].size[0]) for i in object_ids]
        self.objects = ObjectTable(self.model, list(object_ids), base_scale=base_scale, **self._object_ranges())
        self.spec = replace(
            self.spec,
            name=self.name,
            description="Both arms lift a round YCB object too large for one gripper above a goal height.",
        )

    def _initial_data(self, key, rand_beta):
        k_arm, k_obj, k_xy, k_yaw, k_lift = jax.random.split(key, 5)
        obj = self.objects.draw(k_obj, rand_beta)
        qpos, ctrl = self._arms_at_home(k_arm)
        xy = jax.random.uniform(k_xy, (2,), minval=-SPAWN_XY, maxval=SPAWN_XY)
        yaw = jax.random.uniform(k_yaw, (), minval=0.0, maxval=2 * jnp.pi)
        c = self.cube_qpos
        qpos = qpos.at[c : c + 3].set(jnp.array([xy[0], xy[1], obj.half_height + 1e-3]))
        qpos = qpos.at[c + 3 : c + 7].set(quat_from_yaw(yaw))
        lift = jax.random.uniform(k_lift, (), minval=GOAL_LIFT[0], maxval=GOAL_LIFT[1])
        goal = jnp.array([xy[0], xy[1], obj.half_height + lift])
        data = mjx.kinematics(self.model.mjx_model, self._data_template.replace(qpos=qpos, ctrl=ctrl))
        return data, PickYcbTask(goal=goal, left_arm_init=qpos[self.left.qpos[:7]], obj=obj)

    def object_grasped(self, data, task: PickYcbTask) -> jax.Array:
        return self.touching(data, task, self.left) & self.touching(data, task, self.right)

    def touching(self, data, task: PickYcbTask, arm) -> jax.Array:
        """Either finger pad of `arm` touches the object."""
        geom = task.obj.active_geom
        return contact_touching(data, int(arm.pad_geoms[0]), geom) | contact_touching(data, int(arm.pad_geoms[1]), geom)

    def _approach_radius(self, task: PickYcbTask):
        return task.obj.half_height if self.approach_reward else None

    def reward(self, data, task: PickYcbTask):
        return lift_ycb_reward(
            obj_pos=data.xpos[self.object_body],
            goal=task.goal,
            left_tcp=data.site_xpos[self.left.tcp_site],
            right_tcp=data.site_xpos[self.right.tcp_site],
            left_contact=self.touching(data, task, self.left),
            right_contact=self.touching(data, task, self.right),
            left_qvel=data.qvel[self.left.qvel],
            right_qvel=data.qvel[self.right.qvel],
            radius=self._approach_radius(task),
        )
