"""Two Robot Pick Cube (FACTS section 1): hand a cube from the left arm to the right.

The cube spawns on the left side, out of the right arm's reach; the goal lies on
the right side, out of the left arm's reach. The left arm pushes the cube across
the midline, the right arm grasps it and brings it to the goal.

Observation (61 floats, index ranges):
  [0:9]   left arm qpos (7 joints, 2 fingers)    [9:18]  left arm qvel
  [18:21] left TCP position                       [21:30] right arm qpos
  [30:39] right arm qvel                          [39:42] right TCP position
  [42:45] cube position                           [45:49] cube quaternion (w, x, y, z)
  [49:52] goal position                           [52:55] cube - left TCP
  [55:58] cube - right TCP                        [58:61] goal - cube
  with `tcp_orientation_obs` also (69 floats):
  [61:65] left hand quaternion (w, x, y, z)       [65:69] right hand quaternion
Action (16): per arm (left, then right) 7 joint deltas and 1 gripper target, all in [-1, 1].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from jax_kernels.envs.base import AutoReset, EnvState, ProprioHistory, TaskSpec, finish_step, initial_state
from jax_kernels.envs.depth import WristDepth
from jax_kernels.envs.render import SceneCamera, SnapshotRendering
from jax_kernels.envs.randomization import Randomization, disturbance_step, sample_obs_noise
from jax_kernels.envs.two_panda import (
    ACTION_SIZE,
    GRIPPER_ACTIONS,
    GRIPPER_LOW,
    HOME_QPOS,
    TwoPandaModel,
    action_to_ctrl,
    arm_gains,
    contact_touching,
    pads_grasp,
    physics_step,
    quat_from_yaw,
    tcp_down_ik_step,
)
from mjx_scenes.two_panda import CONTROL_DT, PHYSICS_DT, build_scene_xml, pick_cube_spec

CUBE_HALF = 0.02
GOAL_THRESHOLD = 0.025
STATIC_QVEL = 0.2
MAX_REWARD = 21.0
OBS_SIZE = 61
# `tcp_orientation_obs`: both hands' quaternions after the 61 entries above.
TCP_ORIENTATION_SIZE = 8
CUBE_X = (-0.05, 0.05)
CUBE_Y = (-0.2, -0.1)
GOAL_X = (-0.05, 0.05)
GOAL_Y = (0.1, 0.2)
GOAL_Z = (0.02, 0.32)
START_NOISE = 0.02
# Pushed starts (`pushed_start_fraction`, training only): the cube already across the
# midline, past where the push term saturates (y = 0.05) and around where the left arm's
# pushes leave it (median y = 0.13 on the GPU runs of the thirtieth session).
PUSHED_START_Y = (0.05, 0.15)
# Pre-grasp starts (`pregrasp_start_fraction`, training only, one stage past the pushed
# starts): the cube in the pushed-start box and the right hand already around it, pointing
# down, fingers open, the cube's faces square to the pads. The right arm's joints come from
# a table of PREGRASP_POSES inverse-kinematics solutions computed once on the CPU.
PREGRASP_POSES = 64
# Reach starts (`reach_start_fraction`, training only, between the pushed and the pre-grasp
# starts): the cube in the pushed-start box and the right arm partway along the joint-space
# line from its home pose to a pre-grasp row, a share drawn in [0, 1]. The home TCP sits
# about 15 cm above the pushed cube, and the line clears the cube and the table all the way
# (no penetrating contact in CPU MuJoCo at eleven points of each of the default box's rows).
# Held starts (`held_start_fraction`, training only, one stage past the pre-grasp starts):
# the cube lifted this far (m) above its resting height, square in the closed right hand
# (pads on its faces, the gripper commanded shut), over the pushed-start box. The carry and
# the placing are what is left. Their rows come from the same inverse kinematics.
HELD_LIFT = (0.05, 0.25)
# The grasp flag of the reward (`grasp_check`): "force_direction" asks that the object push
# both pads apart (`pads_grasp`, ManiSkill's force check); "pads_touching" asks only for both
# pads within 5 mm of the object, which closed fingers pressed on top of it also meet. Every
# run up to the forty-ninth session used "pads_touching", and its Pick YCB policy dragged its
# objects along the table under closed fingers for the stage-3/4 reward.
GRASP_CHECKS = ("force_direction", "pads_touching")
# Grasp shaping (`grasp_shaping`, a documented deviation from FACTS section 1): where the
# right TCP is within this box of the cube centre (xy radius, |dz|), the pads straddle it.
GRASP_BOX_XY = 0.015
GRASP_BOX_Z = 0.015
# Finger opening (m): the distance between the two finger frames, which is also the gap
# between the pads' inner surfaces (each capsule pad sits one radius inside its frame).
# ManiSkill's finger-alignment term pays an opening of 0.07 measured this way (between its
# finger links). Up to the thirteenth session it was measured between the pad centres, so
# 0.07 paid a 5.4 cm opening, narrower than a 4 cm cube yawed by more than 22 deg
# (4 (cos + sin) cm): a scripted descent then grasps only when nearly centred
# (bench/straddle_opening.py: 7 of 14 off-centre cases, against 11 at 0.07).
OPEN_FINGER_OPENING = 0.07
# Fingers closed on a 4 cm cube face.
CLOSED_FINGER_OPENING = 2 * CUBE_HALF


@struct.dataclass
class PickCubeTask:
    goal: jax.Array
    left_arm_init: jax.Array


def reach(d):
    return 1.0 - jnp.tanh(5.0 * d)


def in_grasp_box(right_offset) -> jax.Array:
    """The right TCP is inside the grasp-shaping box; `right_offset` = cube centre - TCP."""
    return (jnp.linalg.norm(right_offset[:2]) <= GRASP_BOX_XY) & (jnp.abs(right_offset[2]) <= GRASP_BOX_Z)


def pick_cube_reward(
    cube_pos,
    goal,
    left_tcp,
    right_tcp,
    right_pad_z,
    right_opening,
    right_grasping,
    left_arm_q,
    left_arm_init,
    left_arm_qvel,
    right_arm_qvel,
    grasp_shaping: bool = False,
):
    """Staged dense reward (FACTS section 1); returns (reward / 21, stage in 1..6, success).

    Stage bands: 1 in [0, 1], 2 in [2, 7], 3 in [8, 11], 4 in [12, 18], 5 in [19, 20], 6 = 21.

    `grasp_shaping` changes two stage-2 terms, keeping their [0, 1] ranges and so the bands:
    the right reach becomes the mean of reach(d) and a sharp aligned-descent term
    a_xy (1 + 3 a_z) / 4, with a_xy = 1 - tanh(40 |xy offset|) and a_z = 1 - tanh(30 |dz|),
    so the last centimetres to the grasp point pay (with reach(d) alone, hovering 3 cm above
    the cube earns within 0.1 of 21 of a TCP at its centre), and pay most where the TCP
    comes down centred (coming down beside the cube pushes it); and inside the grasp box
    around the cube the finger-opening term rewards fingers closed on the cube instead of the
    open 0.07, so closing there pays before the grasp does. `right_opening` is the distance
    between the right fingers (their frames, as ManiSkill's links; = the pads' inner gap).
    """
    stage1 = 0.5 * (
        reach(jnp.linalg.norm(cube_pos - left_tcp)) + 1.0 - jnp.tanh(5.0 * jnp.maximum(0.05 - cube_pos[1], 0.0))
    )
    pushed = cube_pos[1] >= 0.0
    right_offset = cube_pos - right_tcp
    right_dist = jnp.linalg.norm(right_offset)
    opening_target = OPEN_FINGER_OPENING
    right_reach = reach(right_dist)
    if grasp_shaping:
        right_xy = jnp.linalg.norm(right_offset[:2])
        opening_target = jnp.where(in_grasp_box(right_offset), CLOSED_FINGER_OPENING, opening_target)
        # Aligned descent: height progress pays in proportion to the xy alignment, so the
        # rewarded path is "centre over the cube, then come down", not "come down beside it".
        # With a plain sharp reach, a TCP at cube height 2.6 cm off (a pad on the cube: it
        # gets pushed) earned more than one centred 3 cm above it (the pre-grasp posture).
        aligned = 1.0 - jnp.tanh(40.0 * right_xy)
        lowered = 1.0 - jnp.tanh(30.0 * jnp.abs(right_offset[2]))
        right_reach = 0.5 * (right_reach + aligned * (0.25 + 0.75 * lowered))
    # Both terms with ManiSkill's scale 5 (it was 10 here before the thirteenth session).
    finger_align = 0.5 * (reach(jnp.abs(right_pad_z[0] - right_pad_z[1])) + reach(jnp.abs(right_opening - opening_target)))
    left_retreat = 1.0 - jnp.tanh(5.0 * jnp.abs(left_tcp[1] + 0.2))
    grasp = right_grasping.astype(jnp.float32)
    stage2 = 2.0 + right_reach + finger_align + left_retreat + 2.0 * grasp
    goal_dist = jnp.linalg.norm(goal - cube_pos)
    left_home = 1.0 - jnp.tanh(jnp.linalg.norm(left_arm_q - left_arm_init))
    carry = 2.0 * reach(goal_dist) + left_home
    stage3 = 8.0 + carry
    stage4 = 12.0 + 2.0 * carry
    static = 0.5 * (reach(jnp.linalg.norm(left_arm_qvel)) + reach(jnp.linalg.norm(right_arm_qvel)))
    stage5 = 19.0 + static
    placed = goal_dist <= GOAL_THRESHOLD
    success = placed & jnp.all(jnp.abs(right_arm_qvel) <= STATIC_QVEL)
    near = right_grasping & (goal_dist <= 0.25)
    reward = jnp.select(
        [success, placed, near, right_grasping & pushed, pushed],
        [MAX_REWARD, stage5, stage4, stage3, stage2],
        stage1,
    )
    stage = jnp.select([success, placed, near, right_grasping & pushed, pushed], [6, 5, 4, 3, 2], 1)
    return reward / MAX_REWARD, stage, success


class PickCubeEnv(AutoReset, ProprioHistory, SnapshotRendering):
    """Two Robot Pick Cube on MJX; `reset` and `step` are per-env and pure."""

    name = "two_robot_pick_cube"

    # Objects whose observed position gets per-episode noise (3 entries each after the joints).
    noisy_objects: int = 1

    def __init__(
        self,
        episode_length: int = 100,
        randomization: dict | None = None,
        depth_size: int = 0,
        history_length: int = 0,
        grasp_shaping: bool = False,
        pushed_start_fraction: float = 0.0,
        pregrasp_start_fraction: float = 0.0,
        held_start_fraction: float = 0.0,
        reach_start_fraction: float = 0.0,
        pushed_start_y: tuple[float, float] = PUSHED_START_Y,
        tcp_orientation_obs: bool = False,
        maniskill_arm_gains: bool = False,
        grasp_check: str = "force_direction",
    ):
        self.episode_length = episode_length
        self._set_grasp_check(grasp_check)
        self.grasp_shaping = grasp_shaping
        self.tcp_orientation_obs = tcp_orientation_obs
        self._set_pushed_start_fraction(pushed_start_fraction)
        self.pregrasp_start_fraction = start_share("pregrasp_start_fraction", pregrasp_start_fraction)
        self.held_start_fraction = start_share("held_start_fraction", held_start_fraction)
        self.reach_start_fraction = start_share("reach_start_fraction", reach_start_fraction)
        low, high = (float(y) for y in pushed_start_y)
        if not 0.0 <= low < high <= 0.2:
            raise ValueError(f"pushed_start_y must be (low, high) with 0 <= low < high <= 0.2, got {pushed_start_y}")
        self.pushed_start_y = (low, high)
        self.rand = Randomization.from_config(randomization)
        self.model = TwoPandaModel(build_scene_xml(pick_cube_spec(CUBE_HALF), arm_gains=arm_gains(maniskill_arm_gains)))
        self._setup_sensors(depth_size, history_length)
        self.left, self.right = self.model.arms
        self.cube_body = self.model.body_id("cube")
        self.cube_geom = self.model.geom_id("cube_geom")
        self.cube_qpos = self.model.free_joint_qpos("cube")
        self.cube_qvel = self.model.free_joint_qvel("cube")
        if self.pregrasp_start_fraction > 0.0 or self.reach_start_fraction > 0.0:
            self.pregrasp_table = pregrasp_poses(self.model, self.right, box_y=self.pushed_start_y)
        if self.held_start_fraction > 0.0:
            self.held_table = pregrasp_poses(self.model, self.right, seed=1, lift=HELD_LIFT, box_y=self.pushed_start_y)
        self._data_template = self.model.make_data()
        self.spec = self._task_spec(
            "Left arm pushes a cube across the table, right arm carries it to a goal (handover).",
            OBS_SIZE + (TCP_ORIENTATION_SIZE if tcp_orientation_obs else 0),
        )

    # Pick YCB (a subclass with its own spawn) has no reach or pre-grasp starts, builds its
    # own held starts, and observes its hands' orientations always.
    tcp_orientation_obs: bool = False
    pregrasp_start_fraction: float = 0.0
    held_start_fraction: float = 0.0
    reach_start_fraction: float = 0.0
    pushed_start_y: tuple[float, float] = PUSHED_START_Y

    grasp_check: str = "force_direction"

    def _set_grasp_check(self, grasp_check: str) -> None:
        if grasp_check not in GRASP_CHECKS:
            raise ValueError(f"grasp_check must be one of {GRASP_CHECKS}, got {grasp_check!r}")
        self.grasp_check = grasp_check

    def pads_hold(self, data: mjx.Data, arm, geom) -> jax.Array:
        """The reward's grasp flag for `arm` on object geom `geom` (see `grasp_check`)."""
        pads = arm.pad_geoms
        if self.grasp_check == "pads_touching":  # static
            return contact_touching(data, int(pads[0]), geom) & contact_touching(data, int(pads[1]), geom)
        return pads_grasp(data, pads, geom)

    def _set_pushed_start_fraction(self, fraction: float) -> None:
        # A training curriculum: this share of resets skips stage 1 (the left arm's push), so
        # the right arm practises grasps on an object at rest. Evaluation envs keep 0.
        self.pushed_start_fraction = start_share("pushed_start_fraction", fraction)

    def _task_spec(
        self, description: str, observation_size: int, privileged_size: int = 0, privileged_has_ids: bool = False
    ) -> TaskSpec:
        """The registry entry of this task (two Pandas: shared action size and rates)."""
        return TaskSpec(
            privileged_size=privileged_size,
            privileged_has_ids=privileged_has_ids,
            name=self.name,
            description=description,
            episode_length=self.episode_length,
            observation_size=observation_size,
            action_size=ACTION_SIZE,
            control_dt=CONTROL_DT,
            physics_dt=PHYSICS_DT,
            gripper_actions=GRIPPER_ACTIONS,
        )

    def _setup_sensors(self, depth_size: int, history_length: int) -> None:
        """Wrist depth cameras of depth_size^2 pixels and a proprioception history of
        history_length steps, or none (0): tasks that don't need them pay nothing."""
        self.depth = WristDepth(self.model, size=depth_size) if depth_size else None
        self._setup_history(history_length)

    def render_depth(self, task, data: mjx.Data) -> jax.Array:
        if self.depth is None:
            return jnp.zeros((0,))
        return self.depth.render(self.mjx_model_for(task), data)

    @property
    def object_qpos_index(self) -> int:
        return self.cube_qpos

    def scene_camera(self, width: int = 512, height: int = 512, **kwargs) -> SceneCamera:
        """The third-person RGB camera (robots, object and goal in view; report: 512 x 512)."""
        return SceneCamera(self.model.mj_model, width, height, **kwargs)

    def render_rgb(self, camera: SceneCamera, state: EnvState) -> jax.Array:
        """(H, W, 3) uint8 image of one env's state (vmap for a batch)."""
        return camera.render(self.mjx_model_for(state.task), state.data)

    # -- reset -----------------------------------------------------------------
    def _arms_at_home(self, key: jax.Array):
        """qpos0 with both arms at the start pose plus N(0, START_NOISE) joint noise, and its ctrl."""
        qpos = jnp.asarray(self.model.mj_model.qpos0, dtype=jnp.float32)
        home = jnp.asarray(HOME_QPOS)
        noise = START_NOISE * jax.random.normal(key, (2, 7))
        ctrl = jnp.zeros(self.model.mj_model.nu)
        for k, arm in enumerate(self.model.arms):
            qpos = qpos.at[arm.qpos].set(home.at[:7].add(noise[k]))
            ctrl = ctrl.at[arm.ctrl].set(qpos[arm.qpos])
        return qpos, ctrl

    def _spawn_xy(self, key: jax.Array) -> jax.Array:
        """The object's spawn xy: FACTS section 1's left-side box, or with probability
        `pushed_start_fraction` the pushed-start box across the midline."""
        xy = jax.random.uniform(key, (2,), minval=jnp.array([CUBE_X[0], CUBE_Y[0]]), maxval=jnp.array([CUBE_X[1], CUBE_Y[1]]))
        if self.pushed_start_fraction > 0.0:  # static: the default draws exactly as before
            k_pushed, k_pushed_xy = jax.random.split(jax.random.fold_in(key, 1))
            pushed_xy = jax.random.uniform(
                k_pushed_xy,
                (2,),
                minval=jnp.array([CUBE_X[0], self.pushed_start_y[0]]),
                maxval=jnp.array([CUBE_X[1], self.pushed_start_y[1]]),
            )
            xy = jnp.where(jax.random.bernoulli(k_pushed, self.pushed_start_fraction), pushed_xy, xy)
        return xy

    def _initial_data(self, key: jax.Array, rand_beta):
        k_arm, k_xy, k_yaw, k_goal = jax.random.split(key, 4)
        qpos, ctrl = self._arms_at_home(k_arm)
        xy = self._spawn_xy(k_xy)
        yaw = jax.random.uniform(k_yaw, (), minval=0.0, maxval=2 * jnp.pi)
        c = self.cube_qpos
        qpos = qpos.at[c : c + 3].set(jnp.array([xy[0], xy[1], CUBE_HALF]))
        qpos = qpos.at[c + 3 : c + 7].set(quat_from_yaw(yaw))
        goal = jax.random.uniform(
            k_goal,
            (3,),
            minval=jnp.array([GOAL_X[0], GOAL_Y[0], GOAL_Z[0]]),
            maxval=jnp.array([GOAL_X[1], GOAL_Y[1], GOAL_Z[1]]),
        )
        # Later curricula take precedence: reach, then pre-grasp, then held starts.
        if self.reach_start_fraction > 0.0:  # static: the default draws exactly as before
            qpos, ctrl = self._reach_start(jax.random.fold_in(key, 4), qpos, ctrl)
        if self.pregrasp_start_fraction > 0.0:  # static, as above
            qpos, ctrl = self._pregrasp_start(jax.random.fold_in(key, 2), qpos, ctrl)
        if self.held_start_fraction > 0.0:  # static, as above
            qpos, ctrl = self._held_start(jax.random.fold_in(key, 3), qpos, ctrl)
        data = self._data_template.replace(qpos=qpos, ctrl=ctrl)
        # Kinematics only: the next physics step recomputes everything else.
        data = mjx.kinematics(self.model.mjx_model, data)
        task = PickCubeTask(goal=goal, left_arm_init=qpos[self.left.qpos[:7]])
        return data, task

    def _reach_start(self, key: jax.Array, qpos: jax.Array, ctrl: jax.Array):
        """With probability `reach_start_fraction`, the cube's position and yaw from one row
        of the pre-grasp table and the right arm a share u ~ U(0, 1) of the way from its home
        pose (noise included) to that row's joints, fingers open: the reach to the grasp is
        left, shorter the larger u."""
        k_row, k_share = jax.random.split(key)
        use, row = self._table_row(k_row, self.pregrasp_table, self.reach_start_fraction)
        arm = self.right.qpos[:7]
        home = qpos[arm]
        qpos, ctrl = self._place_right_hand(use, row, self.pregrasp_table, qpos, ctrl)
        share = jax.random.uniform(k_share, ())
        qpos = qpos.at[arm].set(jnp.where(use, home + share * (qpos[arm] - home), home))
        ctrl = ctrl.at[self.right.ctrl].set(qpos[self.right.qpos])
        return qpos, ctrl

    def _pregrasp_start(self, key: jax.Array, qpos: jax.Array, ctrl: jax.Array):
        """With probability `pregrasp_start_fraction`, one row of the pre-grasp table: the
        right arm's joints and the cube's position and yaw (resting on the table; fingers stay
        open, as at home)."""
        use, row = self._table_row(key, self.pregrasp_table, self.pregrasp_start_fraction)
        return self._place_right_hand(use, row, self.pregrasp_table, qpos, ctrl)

    def _held_start(self, key: jax.Array, qpos: jax.Array, ctrl: jax.Array):
        """With probability `held_start_fraction`, one row of the held table: the right arm's
        joints and the lifted cube's position and yaw, the right fingers on the cube's faces
        and commanded shut (what a -1 gripper action commands). Takes precedence over the
        pre-grasp and pushed starts."""
        use, row = self._table_row(key, self.held_table, self.held_start_fraction)
        qpos, ctrl = self._place_right_hand(use, row, self.held_table, qpos, ctrl)
        return self._shut_right_fingers(use, CUBE_HALF, qpos, ctrl)

    def _shut_right_fingers(self, use, finger: jax.Array, qpos: jax.Array, ctrl: jax.Array):
        """Where `use`: each right finger at `finger` (the held object's half width) and
        commanded shut, as a -1 gripper action commands."""
        fingers, finger_ctrl = self.right.qpos[7:], self.right.ctrl[7:]
        qpos = qpos.at[fingers].set(jnp.where(use, finger, qpos[fingers]))
        ctrl = ctrl.at[finger_ctrl].set(jnp.where(use, GRIPPER_LOW, ctrl[finger_ctrl]))
        return qpos, ctrl

    @staticmethod
    def _table_row(key: jax.Array, table, fraction: float):
        k_use, k_row = jax.random.split(key)
        return jax.random.bernoulli(k_use, fraction), jax.random.randint(k_row, (), 0, table[0].shape[0])

    def _place_right_hand(self, use, row, table, qpos: jax.Array, ctrl: jax.Array, object_xyz=None, object_yaw=None):
        """Where `use`: the right arm's joints and the object's position and yaw from `row` of
        `table` (`pregrasp_poses`), or `object_xyz` and `object_yaw` where given; the right
        arm's ctrl holds its joints."""
        right_q, cube_xyz, cube_yaw = (jnp.asarray(a) for a in table)
        xyz = cube_xyz[row] if object_xyz is None else object_xyz
        yaw = cube_yaw[row] if object_yaw is None else object_yaw
        arm, c = self.right.qpos[:7], self.cube_qpos
        qpos = qpos.at[arm].set(jnp.where(use, right_q[row], qpos[arm]))
        qpos = qpos.at[c : c + 3].set(jnp.where(use, xyz, qpos[c : c + 3]))
        qpos = qpos.at[c + 3 : c + 7].set(jnp.where(use, quat_from_yaw(yaw), qpos[c + 3 : c + 7]))
        ctrl = ctrl.at[self.right.ctrl].set(qpos[self.right.qpos])
        return qpos, ctrl

    def reset(self, key: jax.Array, rand_beta=0.0) -> EnvState:
        key, sub, k_joint, k_obj = jax.random.split(key, 4)
        rand_beta = jnp.asarray(rand_beta, jnp.float32)
        data, task = self._initial_data(sub, rand_beta)
        obs_noise = jnp.concatenate(
            [
                sample_obs_noise(k_joint, rand_beta, 18, self.rand.joint_noise),
                sample_obs_noise(k_obj, rand_beta, 3 * self.noisy_objects, self.rand.object_noise),
            ]
        )
        return initial_state(self, data, task, key, rand_beta, obs_noise)

    # -- observation and reward -------------------------------------------------
    def observe(self, data: mjx.Data, task: PickCubeTask) -> jax.Array:
        cube = data.qpos[self.cube_qpos : self.cube_qpos + 3]
        quat = data.qpos[self.cube_qpos + 3 : self.cube_qpos + 7]
        ltcp = data.site_xpos[self.left.tcp_site]
        rtcp = data.site_xpos[self.right.tcp_site]
        parts = [
            data.qpos[self.left.qpos],
            data.qvel[self.left.qvel],
            ltcp,
            data.qpos[self.right.qpos],
            data.qvel[self.right.qvel],
            rtcp,
            cube,
            quat,
            task.goal,
            cube - ltcp,
            cube - rtcp,
            task.goal - cube,
        ]
        if self.tcp_orientation_obs:
            # Both hands' orientations (w, x, y, z), as ManiSkill's two-robot tasks observe
            # each TCP's pose (and Pick YCB here does): a grasp of a cube at a random yaw
            # needs the hand's yaw, which the MLP would otherwise have to compute from 7 joints.
            parts += [data.xquat[self.model.mj_model.site_bodyid[arm.tcp_site]] for arm in (self.left, self.right)]
        return jnp.concatenate(parts).astype(jnp.float32)

    def arm_grasping(self, data: mjx.Data, arm) -> jax.Array:
        """`arm` holds the cube between its pads (`grasp_check`)."""
        return self.pads_hold(data, arm, self.cube_geom)

    def finger_opening(self, data: mjx.Data, arm) -> jax.Array:
        """Distance (m) between `arm`'s two finger frames: the sum of the finger joints."""
        return data.qpos[arm.qpos[7]] + data.qpos[arm.qpos[8]]

    def right_grasping(self, data: mjx.Data) -> jax.Array:
        return self.arm_grasping(data, self.right)

    def reward(self, data: mjx.Data, task: PickCubeTask):
        pads = self.right.pad_geoms
        pad_pos = data.geom_xpos[pads]
        return pick_cube_reward(
            cube_pos=data.qpos[self.cube_qpos : self.cube_qpos + 3],
            goal=task.goal,
            left_tcp=data.site_xpos[self.left.tcp_site],
            right_tcp=data.site_xpos[self.right.tcp_site],
            right_pad_z=pad_pos[:, 2],
            right_opening=self.finger_opening(data, self.right),
            right_grasping=self.right_grasping(data),
            left_arm_q=data.qpos[self.left.qpos[:7]],
            left_arm_init=task.left_arm_init,
            left_arm_qvel=data.qvel[self.left.qvel[:7]],
            right_arm_qvel=data.qvel[self.right.qvel[:7]],
            grasp_shaping=self.grasp_shaping,
        )

    def _noisy(self, data: mjx.Data, obs_noise: jax.Array) -> mjx.Data:
        """The data the policy observes: joint and object positions with the episode's noise."""
        idx = jnp.concatenate([jnp.asarray(self.left.qpos), jnp.asarray(self.right.qpos)])
        qpos = data.qpos.at[idx].add(obs_noise[:18])
        qpos = qpos.at[self.cube_qpos : self.cube_qpos + 3].add(obs_noise[18:21])
        return data.replace(qpos=qpos)

    def object_body_id(self) -> int:
        return self.cube_body

    def object_mass(self, task) -> jax.Array:
        return jnp.asarray(self.model.mj_model.body_mass[self.cube_body], jnp.float32)

    def object_grasped(self, data: mjx.Data, task) -> jax.Array:
        return self.arm_grasping(data, self.left) | self.arm_grasping(data, self.right)

    def mjx_model_for(self, task) -> mjx.Model:
        """The physics model of one env (shared here; per-env objects override it)."""
        return self.model.mjx_model

    # -- step --------------------------------------------------------------------
    def advance(self, state: EnvState, action: jax.Array) -> EnvState:
        """One control step without the reset (`AutoReset.step` adds it)."""
        action = jnp.clip(action, -1.0, 1.0)
        ctrl = action_to_ctrl(self.model, state.data.qpos, action)
        # External disturbance on the object while it is grasped (FACTS section 5).
        k_push = jax.random.fold_in(state.key, state.step_count)
        grasped = self.object_grasped(state.data, state.task)
        force = disturbance_step(
            k_push, state.disturbance, state.rand_beta, self.object_mass(state.task), grasped, self.rand
        )
        body = self.object_body_id()
        xfrc = state.data.xfrc_applied.at[body, :3].set(force)
        data = physics_step(self.mjx_model_for(state.task), state.data.replace(xfrc_applied=xfrc), ctrl)
        return finish_step(self, state, data, action, force)


def start_share(name: str, fraction: float) -> float:
    """A start curriculum's share of resets, checked to lie in [0, 1]."""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {fraction}")
    return float(fraction)


def pregrasp_poses(
    model: TwoPandaModel, arm, count: int = PREGRASP_POSES, seed: int = 0, lift=(0.0, 0.0), box_y=PUSHED_START_Y
):
    """`count` pre-grasp starts, solved once in CPU MuJoCo by damped least squares from the
    home pose: cube xy drawn in the pushed-start box (y in `box_y`) and lifted by a height drawn in `lift`
    above its resting height (none by default), the right TCP at the cube's centre with the
    hand pointing down, and the cube's yaw set square to the hand. Returns numpy arrays
    (right-arm joints (count, 7), cube position (count, 3), cube yaw (count,)); raises if a
    target is not reached within 2 mm (the box lies inside the right arm's workspace)."""
    m = model.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    cols = np.asarray(arm.qvel[:7])
    lo = np.asarray(model.joint_low[:7], np.float64)
    hi = np.asarray(model.joint_high[:7], np.float64)
    joints, targets, yaws = [], [], []
    for _ in range(count):
        xy = rng.uniform([CUBE_X[0], box_y[0]], [CUBE_X[1], box_y[1]])
        # Drawn only when lifting, so that the pre-grasp table's stream stays as it was.
        height = rng.uniform(*lift) if lift[1] > 0.0 else 0.0
        target = np.array([xy[0], xy[1], CUBE_HALF + height])
        d.qpos[:] = m.qpos0
        d.qpos[arm.qpos] = HOME_QPOS
        for _ in range(300):
            dq = tcp_down_ik_step(m, d, arm.tcp_site, cols, target)
            q = arm.qpos[:7]
            d.qpos[q] = np.clip(d.qpos[q] + np.clip(dq, -0.1, 0.1), lo, hi)
        mujoco.mj_kinematics(m, d)
        miss = np.linalg.norm(target - d.site_xpos[arm.tcp_site])
        if miss > 2e-3:
            raise RuntimeError(f"pre-grasp IK missed the cube at {target} by {miss:.4f} m")
        x_axis = d.site_xmat[arm.tcp_site].reshape(3, 3)[:, 0]
        joints.append(d.qpos[arm.qpos[:7]].copy())
        targets.append(target)
        yaws.append(np.arctan2(x_axis[1], x_axis[0]))
    return np.asarray(joints, np.float32), np.asarray(targets, np.float32), np.asarray(yaws, np.float32)
