"""Two Robot Lift YCB onto Drawer: both arms lift a round YCB object onto the white drawer.

Instruction (`LiftDrawerEnv.instruction`, also quoted in the TaskSpec description, for
a VLM teacher to read): "lift the round object and place it on top of the white drawer".

Scene: Lift YCB's (objects, spawn, scale / density / friction draws) plus a static
cabinet of three drawer units, red / white / blue, side by side beyond the lift area
(`mjx_scenes/drawer.py`: unit centres x = 0.27, y = -0.21 / 0 / +0.21, tops at
z = 0.10, the white top a railed tray). Colours and positions are fixed. The object
collides with the cabinet (sphere-box pairs); the arms pass through it. Only the
round (sphere) objects are allowed: other primitives have no cabinet pairs.

Place target (`task.goal`, per env): the white top's centre at the object's resting
height on it, (0.27, 0, 0.10 + half height). Carry height: target + 5 cm (clears
the tray rail by 3.5 cm).

Dense reward (`lift_drawer_reward`; max 15, normalised by 15), bands by stage:
  1 under (as Lift YCB: both grippers touch the object, both TCPs > 3 cm below its
    centre): 2 + 3 (1 - tanh(5 max(carry z - z, 0)))                    in [2, 5]
  2 lifted (under, object within 1 cm of the carry height or higher):
    5 + 3 (1 - tanh(5 d_xy)), d_xy = object - target in xy               in [5, 8]
  3 over the white drawer (both touch it, d_xy <= 5 cm, above the placed band):
    8 + 3 (1 - tanh(5 (z - target z)))                                  in [8, 11]
  4 placed (d_xy <= 5 cm, z - target z in [-1, +1.5] cm, held or not):
    11 + 2 (1 - tanh(5 |object velocity|))                               in [11, 13]
  5 success: placed and the object slower than 0.1 m/s                  = 15
  0 otherwise: Lift YCB's approach stage (`approach_reward`, on by default; a
    deviation, see `lift_ycb`)                                           in [0, 1.5]
A ball at rest anywhere on the white tray's floor (it rolls until the rail stops it)
is within 5 cm of the centre for every drawn radius (0.063 to 0.108 m), so a released
ball that stays in the tray counts as placed.
The issue calls this reward the evaluation reward (the instruction task is meant to
be trained from a VLM teacher later); `step` returns it, and its success, like every
task's. `lift_reward` is Lift YCB's Algorithm 3 with the goal at the carry point
above the white drawer, for a trainer that wants the plain lift signal.

Observation (68 = x 56 + g 12), index ranges as Lift YCB / Pick YCB, with g the
place target:
  x [0:18]  qpos left (9), right (9)      [18:36] qvel left, right
    [36:50] TCP pose left, right (position 3 + quaternion w x y z 4 each)
    [50:56] object - left TCP, object - right TCP
  g [56:59] place target (white top centre at the object's resting height)
    [59:62] target in the left TCP frame  [62:65] target in the right TCP frame
    [65:68] target in the object frame
Privileged vector (11) and action (16): as Lift YCB. 100-step episodes (5 s).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jax_kernels.envs.lift_ycb import (
    LIFT_DIAMETER,
    UNDER_MARGIN,
    LiftYcbEnv,
    approach_reward,
    lift_ycb_reward,
    reach,
)
from jax_kernels.envs.objects import ObjectTable
from jax_kernels.envs.pick_ycb import OBS_SIZE, PRIVILEGED_SIZE, PickYcbTask
from jax_kernels.envs.randomization import Randomization
from jax_kernels.envs.two_panda import TwoPandaModel, arm_gains
from mjx_scenes.drawer import BY_COLOUR, TARGET_COLOUR, lift_drawer_spec
from mjx_scenes.two_panda import build_scene_xml
from mjx_scenes.ycb import CATALOG, ROUND_OBJECT_IDS

INSTRUCTION = "lift the round object and place it on top of the white drawer"
MAX_REWARD = 15.0
CLEARANCE = 0.05  # carry height above the place target
LIFT_TOL = 0.01
PLACE_XY = 0.05
PLACE_Z = (-0.01, 0.015)  # placed band of z - target z
PLACE_SPEED = 0.1
TARGET_TOP = np.asarray(BY_COLOUR[TARGET_COLOUR].top, np.float32)


def lift_drawer_reward(obj_pos, obj_vel, target, left_tcp, right_tcp, left_contact, right_contact, radius=None):
    """The staged dense reward on one env (module docstring). Returns (r / 15, stage 0..5, success).

    With the object's `radius`, stage 0 pays the approach reward instead of 0."""
    both = left_contact & right_contact
    under = both & (left_tcp[2] < obj_pos[2] - UNDER_MARGIN) & (right_tcp[2] < obj_pos[2] - UNDER_MARGIN)
    carry_z = target[2] + CLEARANCE
    d_xy = jnp.linalg.norm(obj_pos[:2] - target[:2])
    dz = obj_pos[2] - target[2]
    in_xy = d_xy <= PLACE_XY
    lifted = under & (obj_pos[2] >= carry_z - LIFT_TOL)
    placed = in_xy & (dz >= PLACE_Z[0]) & (dz <= PLACE_Z[1])
    over = both & in_xy & (dz > PLACE_Z[1])
    speed = jnp.linalg.norm(obj_vel)
    success = placed & (speed <= PLACE_SPEED)
    r_under = 2.0 + 3.0 * reach(jnp.maximum(carry_z - obj_pos[2], 0.0))
    r_lifted = 5.0 + 3.0 * reach(d_xy)
    r_over = 8.0 + 3.0 * reach(jnp.maximum(dz, 0.0))
    r_placed = 11.0 + 2.0 * reach(speed)
    conds = [success, placed, over, lifted, under]
    r_none = 0.0 if radius is None else approach_reward(obj_pos, radius, left_tcp, right_tcp, left_contact, right_contact)
    r = jnp.select(conds, [MAX_REWARD, r_placed, r_over, r_lifted, r_under], r_none)
    stage = jnp.select(conds, [5, 4, 3, 2, 1], 0)
    return r / MAX_REWARD, stage, success


class LiftDrawerEnv(LiftYcbEnv):
    name = "two_robot_lift_ycb_drawer"
    instruction = INSTRUCTION

    def __init__(
        self,
        episode_length: int = 100,
        object_ids=ROUND_OBJECT_IDS,
        randomization: dict | None = None,
        depth_size: int = 0,
        history_length: int = 0,
        approach_reward: bool = True,
        maniskill_arm_gains: bool = False,
    ):
        not_round = [CATALOG[i].name for i in object_ids if CATALOG[i].primitive != "sphere"]
        if not_round:
            raise ValueError(f"the drawer cabinet collides with sphere objects only; got {', '.join(not_round)}")
        # PickYcbEnv.__init__ + LiftYcbEnv.__init__ on the scene with the cabinet (keep in step with them).
        self.episode_length = episode_length
        self.approach_reward = approach_reward
        self.rand = Randomization.from_config(randomization)
        self.model = TwoPandaModel(build_scene_xml(lift_drawer_spec(), arm_gains=arm_gains(maniskill_arm_gains)))
        self._setup_sensors(depth_size, history_length)
        self.left, self.right = self.model.arms
        self.cube_qpos = self.model.free_joint_qpos("object")
        self.object_qvel = self.model.free_joint_qvel("object")
        base_scale = [LIFT_DIAMETER / (2 * CATALOG[i].size[0]) for i in object_ids]
        self.objects = ObjectTable(self.model, list(object_ids), base_scale=base_scale, **self._object_ranges())
        self.object_body = self.objects.body_id
        self._data_template = self.model.make_data()
        description = "Both arms lift a round YCB object onto the white one of three coloured drawers."
        self.spec = self._task_spec(
            f'{description} Instruction: "{INSTRUCTION}"', OBS_SIZE, PRIVILEGED_SIZE, privileged_has_ids=True
        )

    def place_target(self, half_height) -> jax.Array:
        """Where the object's centre rests when placed on the white drawer."""
        return jnp.asarray(TARGET_TOP) + jnp.array([0.0, 0.0, 1.0]) * half_height

    def _initial_data(self, key, rand_beta):
        # Lift YCB's spawn and draws; the goal becomes the place target.
        data, task = super()._initial_data(key, rand_beta)
        return data, task.replace(goal=self.place_target(task.obj.half_height))

    def _contacts(self, data, task: PickYcbTask):
        return self.touching(data, task, self.left), self.touching(data, task, self.right)

    def reward(self, data, task: PickYcbTask):
        left_contact, right_contact = self._contacts(data, task)
        return lift_drawer_reward(
            obj_pos=data.xpos[self.object_body],
            obj_vel=data.qvel[self.object_qvel : self.object_qvel + 3],
            target=task.goal,
            left_tcp=data.site_xpos[self.left.tcp_site],
            right_tcp=data.site_xpos[self.right.tcp_site],
            left_contact=left_contact,
            right_contact=right_contact,
            radius=self._approach_radius(task),
        )

    def lift_reward(self, data, task: PickYcbTask):
        """Lift YCB's Algorithm 3 towards the carry point above the white drawer."""
        left_contact, right_contact = self._contacts(data, task)
        return lift_ycb_reward(
            obj_pos=data.xpos[self.object_body],
            goal=task.goal + jnp.array([0.0, 0.0, CLEARANCE]),
            left_tcp=data.site_xpos[self.left.tcp_site],
            right_tcp=data.site_xpos[self.right.tcp_site],
            left_contact=left_contact,
            right_contact=right_contact,
            left_qvel=data.qvel[self.left.qvel],
            right_qvel=data.qvel[self.right.qvel],
            radius=self._approach_radius(task),
        )
