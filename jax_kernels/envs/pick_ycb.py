"""Two Robot Pick YCB: Pick Cube's handover with a YCB object drawn per env at every reset.

Objects come from `mjx_scenes.ycb` (those narrow enough for the gripper); each
env's object, scale, density factor and friction are drawn at reset (ranges
ramped by `EnvState.rand_beta`, report Algorithm 1 and Table 1) and applied to
the shared MJX model inside the step (`jax_kernels.envs.objects`).

Policy observation (68 = x 56 + g 12, report 4.3.4), index ranges:
  x [0:18]  qpos left (9), right (9)      [18:36] qvel left, right
    [36:50] TCP pose left, right (position 3 + quaternion w x y z 4 each)
    [50:56] object - left TCP, object - right TCP
  g [56:59] goal position                 [59:62] goal in the left TCP frame
    [62:65] goal in the right TCP frame   [65:68] goal in the object frame
Privileged (`privileged`, 11): object id, category id, object quaternion (4),
scale, density factor, friction, left / right gripper contact impulse on the object
(normal impulse of both finger pads over the last physics step, N s).
Action (16): as Pick Cube.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from jax_kernels.envs.objects import ObjectDraw, ObjectTable
from jax_kernels.envs.randomization import Randomization
from jax_kernels.envs.pick_cube import (
    GOAL_X,
    GOAL_Y,
    PickCubeEnv,
    pick_cube_reward,
)
from jax_kernels.envs.two_panda import TwoPandaModel, arm_gains, contact_impulse, quat_from_yaw
from mjx_scenes.two_panda import PHYSICS_DT, build_scene_xml, ycb_object_spec
from mjx_scenes.ycb import CATALOG

OBS_SIZE = 68
PRIVILEGED_SIZE = 11
GOAL_LIFT = (0.0, 0.3)
# Objects whose narrowest grasp width at scale 1 fits the 8 cm gripper opening with room to
# spare (the largest draws, at scale 1.2, can exceed it: hard samples, as in the report).
MAX_GRASP_WIDTH = 0.07


def grasp_width(obj) -> float:
    s = obj.size
    if obj.primitive == "box":
        return 2 * min(s[0], s[1])
    return 2 * s[0]


PICK_OBJECT_IDS = tuple(o.object_id for o in CATALOG if grasp_width(o) <= MAX_GRASP_WIDTH)


@struct.dataclass
class PickYcbTask:
    goal: jax.Array
    left_arm_init: jax.Array
    obj: ObjectDraw


class PickYcbEnv(PickCubeEnv):
    name = "two_robot_pick_ycb"
    proprio_size = 56  # x of report 4.3.4; the goal block g stays out of the history

    def __init__(
        self,
        episode_length: int = 50,
        object_ids=PICK_OBJECT_IDS,
        randomization: dict | None = None,
        depth_size: int = 0,
        history_length: int = 0,
        pushed_start_fraction: float = 0.0,
        maniskill_arm_gains: bool = False,
        grasp_check: str = "force_direction",
    ):
        self.episode_length = episode_length
        self._set_grasp_check(grasp_check)
        self._set_pushed_start_fraction(pushed_start_fraction)
        self.rand = Randomization.from_config(randomization)
        self.model = TwoPandaModel(build_scene_xml(ycb_object_spec(), arm_gains=arm_gains(maniskill_arm_gains)))
        self._setup_sensors(depth_size, history_length)
        self.left, self.right = self.model.arms
        self.cube_qpos = self.model.free_joint_qpos("object")
        self.objects = ObjectTable(self.model, list(object_ids), **self._object_ranges())
        self.object_body = self.objects.body_id
        self._data_template = self.model.make_data()
        self.spec = self._task_spec(
            "Pick Cube's handover with a YCB object, scale, density and friction drawn per env.",
            OBS_SIZE,
            PRIVILEGED_SIZE,
            privileged_has_ids=True,
        )

    def _object_ranges(self) -> dict:
        # Table 1: every parameter defaults to 1 and ramps to its configured [low, high].
        return {k: (1.0, *getattr(self.rand, k)) for k in ("scale", "density", "friction")}

    def object_body_id(self) -> int:
        return self.object_body

    def object_mass(self, task: PickYcbTask) -> jax.Array:
        return task.obj.mass

    def object_grasped(self, data, task: PickYcbTask) -> jax.Array:
        return self.grasping(data, task, self.left) | self.grasping(data, task, self.right)

    def mjx_model_for(self, task: PickYcbTask) -> mjx.Model:
        return self.objects.apply(self.model.mjx_model, task.obj)

    def _initial_data(self, key, rand_beta):
        k_arm, k_obj, k_xy, k_yaw, k_goal, k_lift = jax.random.split(key, 6)
        obj = self.objects.draw(k_obj, rand_beta)
        qpos, ctrl = self._arms_at_home(k_arm)
        xy = self._spawn_xy(k_xy)
        yaw = jax.random.uniform(k_yaw, (), minval=0.0, maxval=2 * jnp.pi)
        c = self.cube_qpos
        qpos = qpos.at[c : c + 3].set(jnp.array([xy[0], xy[1], obj.half_height + 1e-3]))
        qpos = qpos.at[c + 3 : c + 7].set(quat_from_yaw(yaw))
        goal_xy = jax.random.uniform(k_goal, (2,), minval=jnp.array([GOAL_X[0], GOAL_Y[0]]), maxval=jnp.array([GOAL_X[1], GOAL_Y[1]]))
        lift = jax.random.uniform(k_lift, (), minval=GOAL_LIFT[0], maxval=GOAL_LIFT[1])
        goal = jnp.array([goal_xy[0], goal_xy[1], obj.half_height + lift])
        data = mjx.kinematics(self.model.mjx_model, self._data_template.replace(qpos=qpos, ctrl=ctrl))
        return data, PickYcbTask(goal=goal, left_arm_init=qpos[self.left.qpos[:7]], obj=obj)

    def _tcp(self, data, arm):
        return data.site_xpos[arm.tcp_site], data.site_xmat[arm.tcp_site].reshape(3, 3)

    def observe(self, data, task: PickYcbTask):
        # Position from qpos (equal to the body position), where the observation noise goes.
        obj_pos = data.qpos[self.cube_qpos : self.cube_qpos + 3]
        obj_rot = data.xmat[self.object_body].reshape(3, 3)
        parts_x = [data.qpos[self.left.qpos], data.qpos[self.right.qpos], data.qvel[self.left.qvel], data.qvel[self.right.qvel]]
        rel, goal_in = [], []
        for arm in (self.left, self.right):
            pos, rot = self._tcp(data, arm)
            hand_quat = data.xquat[self.model.mj_model.site_bodyid[arm.tcp_site]]
            parts_x += [pos, hand_quat]
            rel.append(obj_pos - pos)
            goal_in.append(rot.T @ (task.goal - pos))
        g = [task.goal, *goal_in, obj_rot.T @ (task.goal - obj_pos)]
        return jnp.concatenate(parts_x + rel + g).astype(jnp.float32)

    def grasping(self, data, task: PickYcbTask, arm) -> jax.Array:
        return self.pads_hold(data, arm, task.obj.active_geom)

    def privileged(self, data, task: PickYcbTask) -> jax.Array:
        o = task.obj
        quat = data.xquat[self.object_body]
        geom = task.obj.active_geom
        touch = [contact_impulse(data, arm.pad_geoms, geom, PHYSICS_DT) for arm in (self.left, self.right)]
        scalars = jnp.array([o.object_id, o.category_id], jnp.float32)
        return jnp.concatenate([scalars, quat, jnp.stack([o.scale, o.density, o.friction]), jnp.stack(touch)])

    def reward(self, data, task: PickYcbTask):
        pads = self.right.pad_geoms
        pad_pos = data.geom_xpos[pads]
        return pick_cube_reward(
            cube_pos=data.xpos[self.object_body],
            goal=task.goal,
            left_tcp=data.site_xpos[self.left.tcp_site],
            right_tcp=data.site_xpos[self.right.tcp_site],
            right_pad_z=pad_pos[:, 2],
            right_opening=self.finger_opening(data, self.right),
            right_grasping=self.grasping(data, task, self.right),
            left_arm_q=data.qpos[self.left.qpos[:7]],
            left_arm_init=task.left_arm_init,
            left_arm_qvel=data.qvel[self.left.qvel[:7]],
            right_arm_qvel=data.qvel[self.right.qvel[:7]],
        )
