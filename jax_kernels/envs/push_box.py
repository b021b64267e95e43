"""Two Robot Push Box: two Panda Sticks push a long red box onto a blue goal rectangle.

Scene (`mjx_scenes.panda_stick`): both arms stand side by side behind the table
(bases at x = -+0.2, y = -0.65, facing +y). The box (0.5 x 0.1 x 0.04 m, 2 kg by
default) lies across the arms' line of push at y = -0.15 +- 0.02 (x +- 0.02, yaw
+- 0.1 rad); the goal rectangle (0.4 x 0.08 m, axis-aligned, visual only) is drawn
on the table at y in [0.0, 0.05], x +- 0.02, so the box has to travel 0.13 .. 0.22 m
in +y ("down" the table). Each stick tip starts 5 cm behind the box's near face at
push height (z = 0.02, the box's centre height), in line with one end of the box
(x = -+0.2), +-1 cm in x and y (placed by IK, stick pointing down). One stick alone
turns the box about its far end; both together translate it. The sticks push
without friction; the scene's solver runs up to 10 Newton iterations (4, as the
other tasks use, lets a stick's impact tip the box over).

Success: the box covers more than 85% of the goal rectangle's area. Coverage is
the fraction of the centres of a 40 x 16 grid of cells (1 cm x 5 mm) over the goal
rectangle that lie inside the box's footprint (box pose from its free joint): the
area of the overlap to within a cell row, for a few thousand flops. With the box
square to the goal, success allows 2 cm of offset along y. Episodes last 16
control steps (0.8 s).

Control `pd_ee_delta_pos` per arm: 3 actions in [-1, 1] scaled to +-EE_DELTA
(0.1 m, FACTS) TCP (stick tip) deltas. The new TCP target is the previous target
(the forward kinematics of the previous joint targets, `data.ctrl`) plus the
delta, so a delta is reached even though the arm moves only part of it within
one 50 ms step. The target may lead the measured TCP by at most MAX_LAG per axis
(0.1 m in x and y, 0.03 m in z: no unbounded wind-up against the box, and a
bounded force when a stick presses down on it), and stays inside a workspace box
per arm (target tip never below z = 0.012; frictionless stick-table contacts stop
the real tip at 0.008). Joint targets come from damped-least-squares IK on the 6-D
TCP pose (position + orientation error, the stick held pointing straight down at
its start yaw), IK_ITERS iterations from the previous joint targets, with a
nullspace pull towards the start configuration for the redundant 7th DoF; the
forward kinematics and the geometric Jacobian are an analytic pure-JAX walk of
the Panda chain (no extra MJX call). `y_only=True` (report section 5.6.1) zeroes
the x and z components of every delta, so each tip only moves along y.

Observation (55 floats, index ranges):
  [0:7]   left arm qpos        [7:14]  right arm qpos
  [14:21] left arm qvel        [21:28] right arm qvel
  [28:31] left tip position    [31:34] right tip position
  [34:37] box position         [37:41] box quaternion (w, x, y, z)
  [41:44] goal centre (z = 0)  [44:47] left push point - left tip
  [47:50] right push point - right tip
  [50:53] goal - box           [53]    box yaw error (rad, wrapped to [-pi/2, pi/2))
  [54]    goal coverage in [0, 1]
The push points lie one stick radius off the box's near face (box-frame y = -0.05 -
0.008) at box-frame x = -+0.2, centre height.
Privileged (`privileged`, 18): box mass, density factor, friction factor, box
position (3), quaternion (4), linear velocity (3), angular velocity (3), left /
right stick touching the box.
Action (6): left tip delta (x, y, z), right tip delta (x, y, z), in [-1, 1].

Reward (dense, divided by MAX_REWARD = 8 so the maximum is 1):
  r = 0.5 (reach_l + reach_r)           reach = 1 - tanh(5 |push point - tip|)
    + 2 (1 - tanh(5 |goal - box|_xy))   box to goal distance
    + (1 - tanh(5 |yaw error|))         orientation (a penalty on turning the box)
    + 2 coverage
  and r = 8 on success (above every non-success value, at most 6).

Randomisation: observation noise (14 joint positions, 3 box position) and the
disturbance push on the box while a stick touches it, as Pick Cube; box mass
(density factor, scaling its inertia too) and the box-table friction ramp from 1 to
the `[randomization]` density / friction ranges. No depth cameras (the sticks carry
no wrist camera): `depth_size > 0` raises. `history_length` keeps a proprioception
history as Pick Cube does (here the whole observation is the x of a row).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from jax_kernels.envs.base import AutoReset, EnvState, ProprioHistory, TaskSpec, finish_step, initial_state
from jax_kernels.runtime import local_device
from jax_kernels.envs.objects import ramp
from jax_kernels.envs.randomization import Randomization, disturbance_step, sample_obs_noise
from jax_kernels.envs.render import SceneCamera, SnapshotRendering
from jax_kernels.envs.two_panda import contact_touching, quat_from_yaw
from mjx_scenes.panda import _CHAIN, _HAND, ARM_HOME, ARM_JOINT_RANGES
from mjx_scenes.panda_stick import (
    ARMS,
    BASE_YAW,
    BASES,
    BOX_HALF,
    CONTROL_DT,
    CONTROL_SUBSTEPS,
    GOAL_HALF,
    PHYSICS_DT,
    STICK_RADIUS,
    TCP_OFFSET,
    push_box_scene_xml,
)

OBS_SIZE = 55
PRIVILEGED_SIZE = 18
ACTION_SIZE = 6
ARM_JOINTS = 7
EE_DELTA = 0.1
# Per-axis bound on how far the TCP target may lead the measured TCP (m); a smaller vertical
# lead bounds the force of a stick pressed down onto the box (or the table).
MAX_LAG = np.array([0.1, 0.1, 0.03], dtype=np.float32)
IK_ITERS = 4
IK_DAMPING = 0.02
IK_ROT_WEIGHT = 0.3
IK_NULL_GAIN = 0.1
MAX_REWARD = 8.0
SUCCESS_COVERAGE = 0.85
COVERAGE_GRID = (40, 16)
PUSH_Z = BOX_HALF[2]
PUSH_X = 0.2
PUSH_GAP = 0.05
BOX_Y = -0.15
BOX_XY_NOISE = 0.02
BOX_YAW_NOISE = 0.1
GOAL_X = (-0.02, 0.02)
GOAL_Y = (0.0, 0.05)
START_NOISE = 0.01
TIP_Z_MIN = 0.012
# Per-arm TCP workspace relative to the arm base: x +- 0.25, y in [0.35, 0.78], z in [TIP_Z_MIN, 0.4].
WORKSPACE_LO = np.array([-0.25, 0.35, TIP_Z_MIN])
WORKSPACE_HI = np.array([0.25, 0.78, 0.4])


@struct.dataclass
class PushBoxTask:
    goal: jax.Array  # (3,) goal rectangle centre on the table
    mass: jax.Array
    density: jax.Array
    friction: jax.Array


def reach(d):
    return 1.0 - jnp.tanh(5.0 * d)


def wrap_half_turn(angle):
    """Angle modulo pi in [-pi/2, pi/2): a box looks the same turned by half a turn."""
    return jnp.mod(angle + jnp.pi / 2, jnp.pi) - jnp.pi / 2


def _quat_to_mat(q) -> jax.Array:
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def box_yaw(quat) -> jax.Array:
    r = _quat_to_mat(quat / jnp.linalg.norm(quat))
    return jnp.arctan2(r[1, 0], r[0, 0])


def goal_coverage(box_pos, box_quat, goal, box_half=BOX_HALF, goal_half=GOAL_HALF, grid=COVERAGE_GRID):
    """Fraction of the (axis-aligned) goal rectangle's area covered by the box's footprint."""
    nx, ny = grid
    u = (jnp.arange(nx) + 0.5) / nx * 2 * goal_half[0] - goal_half[0]
    v = (jnp.arange(ny) + 0.5) / ny * 2 * goal_half[1] - goal_half[1]
    uu, vv = jnp.meshgrid(u, v, indexing="ij")
    d = jnp.stack([goal[0] + uu.ravel() - box_pos[0], goal[1] + vv.ravel() - box_pos[1], jnp.zeros(nx * ny)], -1)
    r = _quat_to_mat(box_quat / jnp.linalg.norm(box_quat))
    local = d @ r  # rows: R^T d
    inside = (jnp.abs(local[:, 0]) <= box_half[0]) & (jnp.abs(local[:, 1]) <= box_half[1])
    on_table = box_pos[2] < box_half[2] + 0.02
    return jnp.where(on_table, jnp.mean(inside.astype(jnp.float32)), 0.0)


def push_points(box_pos, box_quat) -> jax.Array:
    """(2, 3) where the left / right stick tips should be to push the box in +y."""
    r = _quat_to_mat(box_quat / jnp.linalg.norm(box_quat))
    local = jnp.array(
        [
            [-PUSH_X, -(BOX_HALF[1] + STICK_RADIUS), 0.0],
            [PUSH_X, -(BOX_HALF[1] + STICK_RADIUS), 0.0],
        ]
    )
    return box_pos + local @ r.T


def push_box_reward(box_pos, goal, yaw_error, coverage, left_tip, right_tip, left_push, right_push):
    """Dense reward of one env; returns (reward / 8, stage, success).

    Stage: 1 = box not on the goal, 2 = covers more than half the goal, 3 = success.
    """
    r_reach = 0.5 * (reach(jnp.linalg.norm(left_push - left_tip)) + reach(jnp.linalg.norm(right_push - right_tip)))
    r_goal = 2.0 * reach(jnp.linalg.norm(goal[:2] - box_pos[:2]))
    r_rot = reach(jnp.abs(yaw_error))
    dense = r_reach + r_goal + r_rot + 2.0 * coverage
    success = coverage > SUCCESS_COVERAGE
    reward = jnp.where(success, MAX_REWARD, dense)
    stage = jnp.select([success, coverage > 0.5], [3, 2], 1)
    return reward / MAX_REWARD, stage, success


# -- analytic kinematics of the Panda Stick ---------------------------------------------


def _np_quat_mat(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


class StickKinematics:
    """FK and IK of both arms (stacked on a leading axis of 2) as pure JAX."""

    def __init__(self, home: np.ndarray, target_rot: np.ndarray):
        self.base_pos = jnp.asarray(np.array(BASES, dtype=np.float32))
        base_rot = _np_quat_mat((np.cos(BASE_YAW / 2), 0, 0, np.sin(BASE_YAW / 2)))
        self.base_rot = jnp.asarray(np.stack([base_rot, base_rot]).astype(np.float32))
        self.link_pos = jnp.asarray(np.array([p for p, _ in _CHAIN], dtype=np.float32))
        self.link_rot = jnp.asarray(np.stack([_np_quat_mat(q) for _, q in _CHAIN]).astype(np.float32))
        self.hand_pos = jnp.asarray(np.array(_HAND[0], dtype=np.float32))
        self.hand_rot = jnp.asarray(_np_quat_mat(_HAND[1]).astype(np.float32))
        self.q_low = jnp.asarray(np.array([r[0] for r in ARM_JOINT_RANGES], dtype=np.float32))
        self.q_high = jnp.asarray(np.array([r[1] for r in ARM_JOINT_RANGES], dtype=np.float32))
        self.home = jnp.asarray(home.astype(np.float32))  # (2, 7)
        self.target_rot = jnp.asarray(target_rot.astype(np.float32))  # (2, 3, 3)

    def fk_one(self, arm: int, q):
        """TCP position (3,), TCP rotation (3, 3), joint axes (7, 3) and joint origins (7, 3)."""
        rot, pos = self.base_rot[arm], self.base_pos[arm]
        axes, origins = [], []
        for j in range(ARM_JOINTS):
            pos = pos + rot @ self.link_pos[j]
            rot = rot @ self.link_rot[j]
            axes.append(rot[:, 2])
            origins.append(pos)
            c, s = jnp.cos(q[j]), jnp.sin(q[j])
            rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            rot = rot @ rz
        pos = pos + rot @ self.hand_pos
        rot = rot @ self.hand_rot
        tcp = pos + rot[:, 2] * TCP_OFFSET
        return tcp, rot, jnp.stack(axes), jnp.stack(origins)

    def tcp(self, arm: int, q) -> jax.Array:
        return self.fk_one(arm, q)[0]

    def ik_one(self, arm: int, q, target_pos, iters: int = IK_ITERS):
        """Damped least squares on [position; weighted orientation error], nullspace to home."""
        target_rot = self.target_rot[arm]
        home = self.home[arm]
        eye6 = jnp.eye(6)
        for _ in range(iters):
            tcp, rot, axes, origins = self.fk_one(arm, q)
            jp = jnp.cross(axes, tcp[None, :] - origins).T  # (3, 7)
            jw = axes.T
            e_rot = 0.5 * (
                jnp.cross(rot[:, 0], target_rot[:, 0])
                + jnp.cross(rot[:, 1], target_rot[:, 1])
                + jnp.cross(rot[:, 2], target_rot[:, 2])
            )
            err = jnp.concatenate([target_pos - tcp, IK_ROT_WEIGHT * e_rot])
            jac = jnp.concatenate([jp, IK_ROT_WEIGHT * jw], axis=0)  # (6, 7)
            a = jac @ jac.T + IK_DAMPING**2 * eye6
            pinv = jac.T @ jnp.linalg.solve(a, eye6)  # (7, 6)
            null = jnp.eye(ARM_JOINTS) - pinv @ jac
            dq = pinv @ err + null @ (IK_NULL_GAIN * (home - q))
            q = jnp.clip(q + dq, self.q_low, self.q_high)
        return q


def _home_configuration(m: mujoco.MjModel, arm_qpos, arm_qvel, tcp_site: int, target) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions putting the TCP at `target` with the stick pointing down (CPU MuJoCo IK)."""
    d = mujoco.MjData(m)
    d.qpos[arm_qpos] = ARM_HOME
    mujoco.mj_kinematics(m, d)
    target_rot = d.site_xmat[tcp_site].reshape(3, 3).copy()  # ARM_HOME points the hand straight down
    for _ in range(100):
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, tcp_site)
        jac = np.vstack([jp[:, arm_qvel], jr[:, arm_qvel]])
        rot = d.site_xmat[tcp_site].reshape(3, 3)
        e_rot = 0.5 * sum(np.cross(rot[:, i], target_rot[:, i]) for i in range(3))
        err = np.concatenate([target - d.site_xpos[tcp_site], e_rot])
        d.qpos[arm_qpos] += jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), err)
    assert np.linalg.norm(err) < 1e-6, err
    return d.qpos[arm_qpos].copy(), target_rot


class StickArmIndex:
    def __init__(self, m: mujoco.MjModel, names):
        jid = [m.joint(n).id for n in names.arm_joints]
        self.qpos = np.array([m.jnt_qposadr[j] for j in jid])
        self.qvel = np.array([m.jnt_dofadr[j] for j in jid])
        self.ctrl = np.array([m.actuator(n).id for n in names.actuators])
        self.tcp_site = m.site(names.tcp_site).id
        self.stick_geom = m.geom(names.stick_geom).id


class PushBoxEnv(AutoReset, ProprioHistory, SnapshotRendering):
    """Two Robot Push Box on MJX; `reset` and `step` are per-env and pure."""

    name = "two_robot_push_box"

    def __init__(
        self,
        episode_length: int = 16,
        randomization: dict | None = None,
        depth_size: int = 0,
        history_length: int = 0,
        y_only: bool = False,
    ):
        if depth_size:
            raise ValueError("two_robot_push_box has no depth cameras (Panda Sticks carry none); use depth_size=0")
        self.depth = None
        self._setup_history(history_length)
        self.episode_length = episode_length
        self.y_only = bool(y_only)
        self.rand = Randomization.from_config(randomization)
        m = mujoco.MjModel.from_xml_string(push_box_scene_xml())
        self.mj_model = m
        self.mjx_model = mjx.put_model(m, device=local_device())
        self.arms = tuple(StickArmIndex(m, names) for names in ARMS)
        self.left, self.right = self.arms
        self.box_body = m.body("box").id
        self.box_geom = m.geom("box_geom").id
        self.box_qpos = int(m.jnt_qposadr[m.body("box").jntadr[0]])
        self.box_qvel = int(m.jnt_dofadr[m.body("box").jntadr[0]])
        self.goal_mocap = int(m.body_mocapid[m.body("goal").id])
        self.base_mass = float(m.body_mass[self.box_body])
        self.base_inertia = jnp.asarray(m.body_inertia[self.box_body], jnp.float32)
        self.base_pair_friction = jnp.asarray(m.pair_friction, jnp.float32)
        homes, rots, tips = [], [], []
        for arm, base in zip(self.arms, BASES):
            tip = np.array([base[0], BOX_Y - BOX_HALF[1] - STICK_RADIUS - PUSH_GAP, PUSH_Z])
            q, rot = _home_configuration(m, arm.qpos, arm.qvel, arm.tcp_site, tip)
            homes.append(q)
            rots.append(rot)
            tips.append(tip)
        self.home = np.stack(homes)
        self.start_tips = jnp.asarray(np.stack(tips).astype(np.float32))
        self.kin = StickKinematics(self.home, np.stack(rots))
        base = np.array(BASES)
        self.ws_lo = jnp.asarray((base + WORKSPACE_LO).astype(np.float32))
        self.ws_hi = jnp.asarray((base + WORKSPACE_HI).astype(np.float32))
        mask = np.array([0.0, 1.0, 0.0] if self.y_only else [1.0, 1.0, 1.0], dtype=np.float32)
        self.action_mask = jnp.asarray(mask)
        self._data_template = mjx.make_data(self.mjx_model, device=local_device())
        description = "Two Panda Sticks push a long box onto a goal rectangle (one arm alone turns it)."
        if self.y_only:
            description += " Arms move along y only."
        self.spec = TaskSpec(
            name=self.name + ("_y" if self.y_only else ""),
            description=description,
            episode_length=episode_length,
            observation_size=OBS_SIZE,
            action_size=ACTION_SIZE,
            control_dt=CONTROL_DT,
            physics_dt=PHYSICS_DT,
            privileged_size=PRIVILEGED_SIZE,
            privileged_has_ids=False,
        )

    # -- per-env physics model -----------------------------------------------------------
    @property
    def object_qpos_index(self) -> int:
        return self.box_qpos

    def scene_camera(self, width: int = 512, height: int = 512, **kwargs) -> SceneCamera:
        """The third-person RGB camera: from across the goal, the box between it and both sticks."""
        kwargs = {"pos": (0.0, 0.75, 0.6), "lookat": (0.0, -0.12, 0.0), "fovy_deg": 50.0, **kwargs}
        return SceneCamera(self.mj_model, width, height, **kwargs)

    def render_rgb(self, camera: SceneCamera, state: EnvState) -> jax.Array:
        """(H, W, 3) uint8 image of one env's state (vmap for a batch)."""
        return camera.render(self.mjx_model_for(state.task), state.data)

    def mjx_model_for(self, task: PushBoxTask) -> mjx.Model:
        b = self.box_body
        m = self.mjx_model
        return m.replace(
            body_mass=m.body_mass.at[b].set(task.mass),
            body_inertia=m.body_inertia.at[b].set(self.base_inertia * task.density),
            # Every pair involves the box (sticks-box, box-table).
            pair_friction=self.base_pair_friction * task.friction,
        )

    def render_depth(self, task, data) -> jax.Array:
        return jnp.zeros((0,))

    # -- reset -----------------------------------------------------------------
    def _initial_data(self, key, rand_beta):
        k_arm, k_xy, k_yaw, k_goal, k_dens, k_fric = jax.random.split(key, 6)
        qpos = jnp.asarray(self.mj_model.qpos0, dtype=jnp.float32)
        ctrl = jnp.zeros(self.mj_model.nu)
        # Start tips at push height, +-START_NOISE in x and y around their nominal spot, by IK.
        noise = jax.random.uniform(k_arm, (2, 2), minval=-START_NOISE, maxval=START_NOISE)
        for k, arm in enumerate(self.arms):
            tip = self.start_tips[k] + jnp.array([noise[k, 0], noise[k, 1], 0.0])
            q = self.kin.ik_one(k, self.kin.home[k], tip)
            qpos = qpos.at[arm.qpos].set(q)
            ctrl = ctrl.at[arm.ctrl].set(q)
        xy = jax.random.uniform(k_xy, (2,), minval=-BOX_XY_NOISE, maxval=BOX_XY_NOISE) + jnp.array([0.0, BOX_Y])
        yaw = jax.random.uniform(k_yaw, (), minval=-BOX_YAW_NOISE, maxval=BOX_YAW_NOISE)
        c = self.box_qpos
        qpos = qpos.at[c : c + 3].set(jnp.array([xy[0], xy[1], BOX_HALF[2]]))
        qpos = qpos.at[c + 3 : c + 7].set(quat_from_yaw(yaw))
        goal_xy = jax.random.uniform(
            k_goal, (2,), minval=jnp.array([GOAL_X[0], GOAL_Y[0]]), maxval=jnp.array([GOAL_X[1], GOAL_Y[1]])
        )
        goal = jnp.array([goal_xy[0], goal_xy[1], 0.0])
        d_lo, d_hi = ramp(1.0, *self.rand.density, rand_beta)
        f_lo, f_hi = ramp(1.0, *self.rand.friction, rand_beta)
        density = jax.random.uniform(k_dens, (), minval=d_lo, maxval=d_hi)
        friction = jax.random.uniform(k_fric, (), minval=f_lo, maxval=f_hi)
        mocap = self._data_template.mocap_pos.at[self.goal_mocap].set(goal)
        data = self._data_template.replace(qpos=qpos, ctrl=ctrl, mocap_pos=mocap)
        data = mjx.kinematics(self.mjx_model, data)
        task = PushBoxTask(goal=goal, mass=self.base_mass * density, density=density, friction=friction)
        return data, task

    def reset(self, key: jax.Array, rand_beta=0.0) -> EnvState:
        key, sub, k_joint, k_obj = jax.random.split(key, 4)
        rand_beta = jnp.asarray(rand_beta, jnp.float32)
        data, task = self._initial_data(sub, rand_beta)
        obs_noise = jnp.concatenate(
            [
                sample_obs_noise(k_joint, rand_beta, 2 * ARM_JOINTS, self.rand.joint_noise),
                sample_obs_noise(k_obj, rand_beta, 3, self.rand.object_noise),
            ]
        )
        return initial_state(self, data, task, key, rand_beta, obs_noise)

    # -- observation and reward -------------------------------------------------
    def _box(self, data):
        c = self.box_qpos
        return data.qpos[c : c + 3], data.qpos[c + 3 : c + 7]

    def _noisy(self, data: mjx.Data, obs_noise: jax.Array) -> mjx.Data:
        idx = jnp.concatenate([jnp.asarray(self.left.qpos), jnp.asarray(self.right.qpos)])
        qpos = data.qpos.at[idx].add(obs_noise[: 2 * ARM_JOINTS])
        qpos = qpos.at[self.box_qpos : self.box_qpos + 3].add(obs_noise[2 * ARM_JOINTS :])
        return data.replace(qpos=qpos)

    def _features(self, data, task: PushBoxTask):
        box_pos, box_quat = self._box(data)
        tips = jnp.stack([data.site_xpos[arm.tcp_site] for arm in self.arms])
        push = push_points(box_pos, box_quat)
        yaw_error = wrap_half_turn(box_yaw(box_quat))  # the goal rectangle is axis-aligned
        coverage = goal_coverage(box_pos, box_quat, task.goal)
        return box_pos, box_quat, tips, push, yaw_error, coverage

    def observe(self, data: mjx.Data, task: PushBoxTask) -> jax.Array:
        box_pos, box_quat, tips, push, yaw_error, coverage = self._features(data, task)
        parts = [
            data.qpos[self.left.qpos],
            data.qpos[self.right.qpos],
            data.qvel[self.left.qvel],
            data.qvel[self.right.qvel],
            tips[0],
            tips[1],
            box_pos,
            box_quat,
            task.goal,
            push[0] - tips[0],
            push[1] - tips[1],
            task.goal - box_pos,
            jnp.stack([yaw_error, coverage]),
        ]
        return jnp.concatenate(parts).astype(jnp.float32)

    def reward(self, data: mjx.Data, task: PushBoxTask):
        box_pos, _, tips, push, yaw_error, coverage = self._features(data, task)
        return push_box_reward(box_pos, task.goal, yaw_error, coverage, tips[0], tips[1], push[0], push[1])

    def coverage(self, data: mjx.Data, task: PushBoxTask) -> jax.Array:
        box_pos, box_quat = self._box(data)
        return goal_coverage(box_pos, box_quat, task.goal)

    def stick_touching(self, data: mjx.Data, arm) -> jax.Array:
        return contact_touching(data, int(arm.stick_geom), self.box_geom)

    def privileged(self, data: mjx.Data, task: PushBoxTask) -> jax.Array:
        box_pos, box_quat = self._box(data)
        v = data.qvel[self.box_qvel : self.box_qvel + 6]
        touch = jnp.stack([self.stick_touching(data, arm).astype(jnp.float32) for arm in self.arms])
        scalars = jnp.stack([task.mass, task.density, task.friction])
        return jnp.concatenate([scalars, box_pos, box_quat, v, touch]).astype(jnp.float32)

    def object_body_id(self) -> int:
        return self.box_body

    def object_mass(self, task: PushBoxTask) -> jax.Array:
        return task.mass

    def object_grasped(self, data: mjx.Data, task) -> jax.Array:
        """Pushing counts as holding for the disturbance: a stick touches the box."""
        return self.stick_touching(data, self.left) | self.stick_touching(data, self.right)

    # -- control -----------------------------------------------------------------
    def tcp_targets(self, data: mjx.Data, action: jax.Array) -> jax.Array:
        """(2, 3) TCP targets of the step: previous target + scaled delta, bounded (module doc)."""
        delta = jnp.clip(action, -1.0, 1.0).reshape(2, 3) * EE_DELTA * self.action_mask
        targets = []
        for k, arm in enumerate(self.arms):
            prev = self.kin.tcp(k, data.ctrl[arm.ctrl])
            tip = data.site_xpos[arm.tcp_site]
            target = tip + jnp.clip(prev + delta[k] - tip, -MAX_LAG, MAX_LAG)
            targets.append(jnp.clip(target, self.ws_lo[k], self.ws_hi[k]))
        return jnp.stack(targets)

    def action_to_ctrl(self, data: mjx.Data, action: jax.Array) -> jax.Array:
        targets = self.tcp_targets(data, action)
        ctrl = data.ctrl
        for k, arm in enumerate(self.arms):
            q = self.kin.ik_one(k, data.ctrl[arm.ctrl], targets[k])
            ctrl = ctrl.at[arm.ctrl].set(q)
        return ctrl

    def physics_step(self, mjx_model: mjx.Model, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        data = data.replace(ctrl=ctrl)

        def substep(d, _):
            return mjx.step(mjx_model, d), None

        data, _ = jax.lax.scan(substep, data, None, length=CONTROL_SUBSTEPS)
        return data

    # -- step --------------------------------------------------------------------
    def advance(self, state: EnvState, action: jax.Array) -> EnvState:
        """One control step without the reset (`AutoReset.step` adds it)."""
        action = jnp.clip(action, -1.0, 1.0)
        ctrl = self.action_to_ctrl(state.data, action)
        k_push = jax.random.fold_in(state.key, state.step_count)
        touching = self.object_grasped(state.data, state.task)
        force = disturbance_step(
            k_push, state.disturbance, state.rand_beta, self.object_mass(state.task), touching, self.rand
        )
        xfrc = state.data.xfrc_applied.at[self.box_body, :3].set(force)
        data = self.physics_step(self.mjx_model_for(state.task), state.data.replace(xfrc_applied=xfrc), ctrl)
        return finish_step(self, state, data, action, force)
