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
    HELD_LIFT,
    PickCubeEnv,
    pick_cube_reward,
    pregrasp_poses,
    start_share,
)
from jax_kernels.envs.two_panda import TwoPandaModel, arm_gains, contact_impulse, quat_from_yaw
from mjx_scenes.panda import FINGER_RANGE
from mjx_scenes.two_panda import PHYSICS_DT, build_scene_xml, ycb_object_spec
from mjx_scenes.ycb import CATALOG, PRIMITIVES

OBS_SIZE = 68
PRIVILEGED_SIZE = 11
GOAL_LIFT = (0.0, 0.3)
# Objects whose narrowest grasp width at scale 1 fits the 8 cm gripper opening with room to
# spare (the largest draws, at scale 1.2, can exceed it: hard samples, as in the report).
MAX_GRASP_WIDTH = 0.07
# Held starts (`held_start_fraction`, training only): the object in the closed right hand
# over the pushed-start box, on Pick Cube's held-start rows (TCP 7-27 cm above the table,
# hand pointing down). The object's top stays this far (m) above the TCP at most: the hand
# capsule's underside is 3.3 cm above it. Tall boxes and cylinders hang lower in the hand.
HELD_TOP_ABOVE_TCP = 0.03
# A round object (sphere, lying capsule) is held across its widest line, which must lie
# within this far (m) below the TCP, on the pads' straight part (PAD_HALF_LENGTH either
# side): a pinch above that line squeezes the object out downwards. Larger ones (a tennis
# ball scaled past 1.03) keep the ordinary start.
HELD_ROUND_DROP = 0.005
# A row whose object would reach within this far (m) of the table is not used (that reset
# keeps its ordinary start): tall objects are held only on the higher rows.
HELD_TABLE_CLEARANCE = 0.005
# Each finger starts this far (m) off its contact with the object; the closing PD takes
# it up within the first physics step, so no start penetrates.
HELD_FINGER_SLACK = 5e-4
_SPHERE, _CAPSULE, _BOX = (PRIMITIVES.index(p) for p in ("sphere", "capsule", "box"))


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
        held_start_fraction: float = 0.0,
    ):
        self.episode_length = episode_length
        self._set_grasp_check(grasp_check)
        self._set_pushed_start_fraction(pushed_start_fraction)
        self.held_start_fraction = start_share("held_start_fraction", held_start_fraction)
        self.rand = Randomization.from_config(randomization)
        self.model = TwoPandaModel(build_scene_xml(ycb_object_spec(), arm_gains=arm_gains(maniskill_arm_gains)))
        self._setup_sensors(depth_size, history_length)
        self.left, self.right = self.model.arms
        self.cube_qpos = self.model.free_joint_qpos("object")
        self.objects = ObjectTable(self.model, list(object_ids), **self._object_ranges())
        self.object_body = self.objects.body_id
        if self.held_start_fraction > 0.0:
            self.held_table = pregrasp_poses(self.model, self.right, seed=1, lift=HELD_LIFT)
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
        if self.held_start_fraction > 0.0:  # static: the default draws exactly as before
            qpos, ctrl = self._held_object_start(jax.random.fold_in(key, 3), qpos, ctrl, obj)
        data = mjx.kinematics(self.model.mjx_model, self._data_template.replace(qpos=qpos, ctrl=ctrl))
        return data, PickYcbTask(goal=goal, left_arm_init=qpos[self.left.qpos[:7]], obj=obj)

    def _held_object_start(self, key, qpos, ctrl, obj: ObjectDraw):
        """With probability `held_start_fraction`, one row of the held table: the right arm's
        joints, the object hanging between the pads (centred on the TCP, its top at most
        HELD_TOP_ABOVE_TCP above it), yawed so that the pads close across its narrowest side
        (a box's shorter horizontal axis, a capsule's radius), the fingers at its width and
        commanded shut. Rows that would put a tall object on the table, round objects too big
        to be held across their widest line, and objects wider than the gripper opens keep
        the ordinary start."""
        use, row = self._table_row(key, self.held_table, self.held_start_fraction)
        _, tcp_xyz, hand_yaw = (jnp.asarray(a) for a in self.held_table)
        tcp = tcp_xyz[row]
        prim = self.objects.arrays["primitive"][obj.index]
        size = obj.geom_size[prim]
        h = obj.half_height
        drop = jnp.maximum(h - HELD_TOP_ABOVE_TCP, 0.0)  # how far the object's centre hangs below the TCP
        centre_z = tcp[2] - drop
        is_box, is_round = prim == _BOX, (prim == _SPHERE) | (prim == _CAPSULE)
        half_width = jnp.where(is_box, jnp.minimum(size[0], size[1]), size[0])
        # The pads close along the hand's y axis; at the row's yaw the object's y axis is there.
        yaw = hand_yaw[row] + jnp.where(is_box & (size[0] < size[1]), 0.5 * jnp.pi, 0.0)
        finger = half_width + HELD_FINGER_SLACK
        fits = (centre_z - h >= HELD_TABLE_CLEARANCE) & (finger <= FINGER_RANGE[1])
        use = use & fits & (~is_round | (drop <= HELD_ROUND_DROP))
        centre = jnp.array([tcp[0], tcp[1], centre_z])
        qpos, ctrl = self._place_right_hand(use, row, self.held_table, qpos, ctrl, object_xyz=centre, object_yaw=yaw)
        return self._shut_right_fingers(use, finger, qpos, ctrl)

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
