"""Shared machinery of the two-Panda MJX tasks: control, physics stepping, arm state.

Control is `pd_joint_delta_pos` (FACTS section 1): per arm, 7 actions in [-1, 1]
scaled to +-0.1 rad deltas from the current joint positions, and one gripper
action mapped to an absolute finger target in [-0.01, 0.04] m shared by both
fingers. Physics runs `CONTROL_SUBSTEPS` MJX steps per control step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from jax_kernels.runtime import local_device
from mjx_scenes.panda import ARM_HOME, ARM_JOINT_RANGES, MANISKILL_GAINS, MJX_PANDA_GAINS, ArmGains
from mjx_scenes.two_panda import ARMS, CONTROL_SUBSTEPS

ARM_DOF = 9  # 7 arm joints + 2 fingers
ACTION_PER_ARM = 8
ACTION_SIZE = 2 * ACTION_PER_ARM
# The last action of each arm is its gripper's.
GRIPPER_ACTIONS = (ACTION_PER_ARM - 1, 2 * ACTION_PER_ARM - 1)
JOINT_DELTA = 0.1
GRIPPER_LOW, GRIPPER_HIGH = -0.01, 0.04
HOME_QPOS = np.array(ARM_HOME + (0.04, 0.04), dtype=np.float32)


class ArmIndex:
    """Static (numpy) indices of one arm in qpos / qvel / ctrl / sites / geoms."""

    def __init__(self, m: mujoco.MjModel, names):
        jid = [m.joint(n).id for n in names.arm_joints + names.finger_joints]
        self.qpos = np.array([m.jnt_qposadr[j] for j in jid])
        self.qvel = np.array([m.jnt_dofadr[j] for j in jid])
        self.ctrl = np.array([m.actuator(n).id for n in names.actuators])
        self.tcp_site = m.site(names.tcp_site).id
        self.pad_geoms = np.array([m.geom(g).id for g in names.pad_geoms])
        self.hand_geom = m.geom(names.hand_geom).id


class TwoPandaModel:
    """An MjModel plus its MJX copy and the static indices the tasks need."""

    def __init__(self, xml: str):
        self.mj_model = mujoco.MjModel.from_xml_string(xml)
        self.mjx_model = mjx.put_model(self.mj_model, device=local_device())
        self.arms = tuple(ArmIndex(self.mj_model, names) for names in ARMS)
        lo = np.array([r[0] for r in ARM_JOINT_RANGES] + [0.0, 0.0], dtype=np.float32)
        hi = np.array([r[1] for r in ARM_JOINT_RANGES] + [0.04, 0.04], dtype=np.float32)
        self.joint_low, self.joint_high = jnp.asarray(lo), jnp.asarray(hi)

    def make_data(self) -> mjx.Data:
        """A fresh mjx.Data of the model, on this process's device (the envs' template)."""
        return mjx.make_data(self.mjx_model, device=local_device())

    def body_id(self, name: str) -> int:
        return self.mj_model.body(name).id

    def geom_id(self, name: str) -> int:
        return self.mj_model.geom(name).id

    def free_joint_qpos(self, body: str) -> int:
        return int(self.mj_model.jnt_qposadr[self.mj_model.body(body).jntadr[0]])

    def free_joint_qvel(self, body: str) -> int:
        return int(self.mj_model.jnt_dofadr[self.mj_model.body(body).jntadr[0]])


def action_to_ctrl(model: TwoPandaModel, qpos: jax.Array, action: jax.Array) -> jax.Array:
    """Map a (16,) action in [-1, 1] to the (nu,) position targets."""
    action = jnp.clip(action, -1.0, 1.0)
    ctrl = jnp.zeros(model.mj_model.nu, dtype=qpos.dtype)
    for k, arm in enumerate(model.arms):
        a = action[k * ACTION_PER_ARM : (k + 1) * ACTION_PER_ARM]
        q = qpos[arm.qpos[:7]]
        target = jnp.clip(q + JOINT_DELTA * a[:7], model.joint_low[:7], model.joint_high[:7])
        grip = GRIPPER_LOW + (a[7] + 1.0) * 0.5 * (GRIPPER_HIGH - GRIPPER_LOW)
        ctrl = ctrl.at[arm.ctrl[:7]].set(target)
        ctrl = ctrl.at[arm.ctrl[7:]].set(grip)
    return ctrl


def tcp_down_ik_step(m: mujoco.MjModel, d: mujoco.MjData, site: int, cols, target, rot_gain: float = 1.0) -> np.ndarray:
    """One damped-least-squares step in CPU MuJoCo at `d.qpos`: the change of the joints at
    dof indices `cols` that moves TCP `site` toward `target` and turns the hand to point down
    (`rot_gain` weighs the pointing error against the position error, in metres)."""
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, jacr, site)
    J = np.vstack([jacp[:, cols], jacr[:, cols]])
    z_axis = d.site_xmat[site].reshape(3, 3)[:, 2]
    err = np.concatenate([target - d.site_xpos[site], rot_gain * np.cross(z_axis, [0.0, 0.0, -1.0])])
    return J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), err)


def arm_gains(maniskill: bool) -> ArmGains:
    """The arms' joint PD of a two-Panda scene: ManiSkill's (`task.maniskill_arm_gains`; slower,
    overdamped joints) or mjx_panda's, every task's default (mjx_scenes/panda.py)."""
    return MANISKILL_GAINS if maniskill else MJX_PANDA_GAINS


def joint_step_response(model: "TwoPandaModel", arm_index: int, qpos: np.ndarray, joint: int, steps: int = 1) -> float:
    """The share of the commanded joint delta that joint `joint` of arm `arm_index` moves, in
    CPU MuJoCo, when a full +1 action on it alone is repeated for `steps` control steps from
    rest at `qpos` (every other joint held where it is, both grippers open)."""
    arm = model.arms[arm_index]
    m = model.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    action = np.zeros(ACTION_SIZE)
    action[list(GRIPPER_ACTIONS)] = 1.0
    action[ACTION_PER_ARM * arm_index + joint] = 1.0
    start = d.qpos[arm.qpos[joint]]
    for _ in range(steps):
        d.ctrl[:] = np.asarray(action_to_ctrl(model, jnp.asarray(d.qpos), jnp.asarray(action)))
        for _ in range(CONTROL_SUBSTEPS):
            mujoco.mj_step(m, d)
    return float((d.qpos[arm.qpos[joint]] - start) / (JOINT_DELTA * steps))


def physics_step(mjx_model: mjx.Model, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
    """Advance one control step (CONTROL_SUBSTEPS physics steps) with fixed ctrl.

    `mjx_model` may carry per-env fields (object sizes, masses, frictions).
    """
    data = data.replace(ctrl=ctrl)

    def substep(d, _):
        return mjx.step(mjx_model, d), None

    data, _ = jax.lax.scan(substep, data, None, length=CONTROL_SUBSTEPS)
    return data


def contact_touching(data: mjx.Data, geom_a: int, geom_b, max_dist: float = 0.005) -> jax.Array:
    """True where geom_a touches any geom in geom_b (penetration or gap below max_dist)."""
    contact = data._impl.contact
    geom_b = jnp.atleast_1d(jnp.asarray(geom_b))
    g1, g2 = contact.geom[:, 0:1], contact.geom[:, 1:2]
    hit = ((g1 == geom_a) & (g2 == geom_b)) | ((g2 == geom_a) & (g1 == geom_b))
    return jnp.any(jnp.any(hit, axis=1) & (contact.dist < max_dist))


def contact_normal_forces(data: mjx.Data) -> jax.Array:
    """Normal force (N) in every contact slot, decoded from the solver's pyramidal-cone forces.

    A pyramidal contact of dimension d has 2 (d - 1) facet forces whose sum is the
    normal force (d = 1: one row). Contact dims and efc addresses are static in MJX,
    so this is one gather.
    """
    contact = data._impl.contact
    dim = np.asarray(contact.dim)
    adr = np.asarray(contact.efc_address)
    if dim.size == 0:
        return jnp.zeros((0,))
    facets = np.where(dim == 1, 1, 2 * (dim - 1))
    cols = np.arange(int(facets.max()))
    valid = (cols[None] < facets[:, None]) & (adr[:, None] >= 0)
    idx = np.where(valid, adr[:, None] + cols[None], 0)
    return jnp.sum(data._impl.efc_force[idx] * valid, axis=1)


def contact_pair_sign(data: mjx.Data, geom_a, geom_b) -> jax.Array:
    """Per contact: +1 where geom1 is in geom_a and geom2 in geom_b (the contact normal points
    from geom_a to geom_b), -1 where the pair is the other way round, 0 for other contacts."""
    contact = data._impl.contact
    geom_a = jnp.atleast_1d(jnp.asarray(geom_a))
    geom_b = jnp.atleast_1d(jnp.asarray(geom_b))
    g1, g2 = contact.geom[:, 0:1], contact.geom[:, 1:2]
    in_a1, in_a2 = jnp.any(g1 == geom_a, axis=1), jnp.any(g2 == geom_a, axis=1)
    in_b1, in_b2 = jnp.any(g1 == geom_b, axis=1), jnp.any(g2 == geom_b, axis=1)
    return jnp.where(in_a1 & in_b2, 1.0, jnp.where(in_a2 & in_b1, -1.0, 0.0))


def contact_impulse(data: mjx.Data, geom_a, geom_b, dt: float) -> jax.Array:
    """Normal impulse (N s) over one physics step between any geom in geom_a and any in geom_b."""
    hit = contact_pair_sign(data, geom_a, geom_b) != 0.0
    return dt * jnp.sum(jnp.where(hit, contact_normal_forces(data), 0.0))


# A grasp as ManiSkill's `is_grasping` checks one (FACTS section 1's "right grasping"): each
# finger pushed by the object with at least this force (N), at most this angle off the
# direction that opens it. ManiSkill allows 85 deg, enough for its cubes, whose top face
# pushes straight up. Round objects pinched on top push the pads outward at about 70 deg
# (the forty-ninth session's Pick YCB policy), and beyond 45 deg a friction below 1 cannot
# carry the weight, so 45 here.
GRASP_MIN_FORCE = 0.5
GRASP_MAX_ANGLE_DEG = 45.0


def pads_grasp(
    data: mjx.Data, pad_geoms, obj_geom, min_force: float = GRASP_MIN_FORCE, max_angle_deg: float = GRASP_MAX_ANGLE_DEG
) -> jax.Array:
    """True where the object pushes both pads apart: on each pad the summed contact force of
    the object is at least `min_force` and within `max_angle_deg` of the direction from the
    other pad to this one (ManiSkill's check, with the pads' line as the closing axis).

    Both pads merely near the object is not a grasp: closed fingers pressed down on top of an
    object touch it with both pads but push it down, at 90 deg to that axis, and cannot lift
    it (the forty-ninth session found the Pick YCB policy dragging objects so).
    """
    normal = data._impl.contact.frame[:, 0]  # points from geom1 to geom2
    force = contact_normal_forces(data)
    pad_pos = data.geom_xpos[jnp.asarray(pad_geoms)]
    cos_max = float(np.cos(np.radians(max_angle_deg)))
    held = []
    for this, other in ((0, 1), (1, 0)):
        # The force on the pad: along the normal where the object is geom1, against it otherwise.
        sign = contact_pair_sign(data, obj_geom, int(pad_geoms[this]))
        on_pad = jnp.sum((sign * force)[:, None] * normal, axis=0)
        outward = pad_pos[this] - pad_pos[other]
        outward = outward / (jnp.linalg.norm(outward) + 1e-9)
        magnitude = jnp.linalg.norm(on_pad)
        held.append((magnitude >= min_force) & (on_pad @ outward >= cos_max * magnitude))
    return held[0] & held[1]


def quat_from_yaw(yaw: jax.Array) -> jax.Array:
    return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
