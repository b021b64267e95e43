"""Franka Panda arm as MJCF, collision by primitives only.

Kinematic chain, joint ranges, masses and actuator gains follow the published
Panda model (MuJoCo Menagerie `mjx_panda.xml`, see FACTS section 3). Links are
capsules used for inertia and rendering only (contype = conaffinity = 0); the
only colliding geoms are the hand capsule and one capsule pad per finger, and
they collide only through the explicit `<pair>` list the scene builds. Capsule
pads (instead of Menagerie's box pads) keep every object primitive collidable:
MJX has no box-ellipsoid or box-cylinder collider.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from mjx_scenes.mjcf import _fmt, _quat

# Joint limits (rad) of joints 1..7.
ARM_JOINT_RANGES = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)
FINGER_RANGE = (0.0, 0.04)
# Start pose (FACTS section 1): fingers open at 0.04 m.
ARM_HOME = (0.0, math.pi / 8, 0.0, -5 * math.pi / 8, 0.0, 3 * math.pi / 4, math.pi / 4)
# Link masses (kg) of link0..link7, then hand and each finger.
LINK_MASSES = (0.630, 4.971, 0.647, 3.229, 3.588, 1.226, 1.667, 0.736)
HAND_MASS = 0.73
FINGER_MASS = 0.015
# Position-actuator gains of mjx_panda.
ARM_KP = (1000.0, 1000.0, 750.0, 750.0, 300.0, 300.0, 300.0)
ARM_KV = (20.0, 20.0, 4.0, 4.0, 2.0, 2.0, 2.0)
ARM_DAMPING = (40.0, 40.0, 40.0, 40.0, 2.0, 2.0, 2.0)
ARM_FORCE_LIMIT = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
ARMATURE = 0.1


@dataclass(frozen=True)
class ArmGains:
    """The 7 arm joints' position PD: actuator kp and kv, passive joint damping, force limit."""

    kp: tuple[float, ...]
    kv: tuple[float, ...]
    damping: tuple[float, ...]
    force_limit: tuple[float, ...]


# mjx_panda's (FACTS section 3): the default of every task.
MJX_PANDA_GAINS = ArmGains(ARM_KP, ARM_KV, ARM_DAMPING, ARM_FORCE_LIMIT)
# ManiSkill's pd_joint_delta_pos (FACTS section 1): stiffness 1e3 and damping 1e2 on every joint,
# force limit 100, here all in the actuator (the integrator is implicit in its kv). One full
# +1 action then moves every joint 0.3-0.5 of its 0.1 rad delta within a 50 ms control step;
# mjx_panda's wrist (kp 300, damping 4) moves 0.9-1.0 of it, so exploration noise on the wrist
# moves the hand 2-3 times as far as in ManiSkill (bench/arm_pd_response.py).
MANISKILL_GAINS = ArmGains((1000.0,) * 7, (100.0,) * 7, (0.0,) * 7, (100.0,) * 7)
# Gripper PD as ManiSkill's (stiffness 1e3, damping 1e2, force limit 100; FACTS section 1):
# a full close command moves each finger at up to 0.5 m/s, 2.5 mm per physics step (a pad
# cannot tunnel through a 4 cm object), and 2 cm within one control step, so a single
# exploratory "close" action already closes on an object between the pads. The mjx_panda
# gains (kp 350, no damping) closed 2 cm per physics step and tunnelled; kp 350 with
# damping 100 closed at 0.16 m/s and needed 3 consecutive close actions, which PPO's
# Gaussian exploration around an "open" mean never produced.
GRIPPER_KP = 1000.0
GRIPPER_KV = 10.0
GRIPPER_FORCE_LIMIT = 100.0
# Finger joint damping (N s/m); with the actuator's kv the total is 1e2.
GRIPPER_DAMPING = 90.0
# Finger joint armature (kg), mjx_panda's 0.1 (FACTS section 3). MuJoCo's contact softness is
# mass-normalised, so the pads' grip stiffness scales with the finger's effective mass: at
# 0.01 (up to the forty-ninth session) a shut gripper sank its pads about 1 cm into every
# object and squeezed spheres and cans out of the hand within a second; at 0.1 they sink
# under 1 mm and hold every Pick YCB object at scale 1 (tests/test_objects.py). The close
# is damping-bound, so its speed is unchanged (0.16 s from fully open to shut).
FINGER_ARMATURE = 0.1
# TCP: the point between the finger pads, 0.1034 m along the hand's z axis.
TCP_OFFSET = 0.1034
PAD_RADIUS = 0.008
PAD_HALF_LENGTH = 0.008
HAND_CAPSULE = dict(radius=0.04, half_length=0.06, z=0.03)

# (child pos in parent, child quat w x y z) for link1..link7 and the hand.
_CHAIN = (
    ((0, 0, 0.333), (1, 0, 0, 0)),
    ((0, 0, 0), (1, -1, 0, 0)),
    ((0, -0.316, 0), (1, 1, 0, 0)),
    ((0.0825, 0, 0), (1, 1, 0, 0)),
    ((-0.0825, 0.384, 0), (1, -1, 0, 0)),
    ((0, 0, 0), (1, 1, 0, 0)),
    ((0.088, 0, 0), (1, 1, 0, 0)),
)
_HAND = ((0, 0, 0.107), (0.9239, 0, 0, -0.3827))
FINGER_POS = (0, 0, 0.0584)
# Capsule (fromto, radius) per link body for inertia and rendering.
_LINK_SHAPES = (
    ((0, 0, 0.03, 0, 0, 0.2), 0.07),
    ((0, 0, -0.19, 0, 0, -0.05), 0.06),
    ((0, 0, 0, 0, -0.2, 0), 0.06),
    ((0, 0, -0.12, 0.0825, 0, 0), 0.06),
    ((0, 0, 0, -0.0825, 0.26, 0), 0.06),
    ((0, 0, -0.22, 0, 0, -0.05), 0.05),
    ((0, 0, 0, 0.088, 0, 0), 0.05),
    ((0, 0, -0.02, 0, 0, 0.08), 0.04),
)


@dataclass(frozen=True)
class ChainNames:
    """Names of the 7-joint chain's elements, derived from the prefix; shared by every arm variant."""

    prefix: str

    @property
    def arm_joints(self) -> list[str]:
        return [f"{self.prefix}joint{i}" for i in range(1, 8)]

    @property
    def arm_actuators(self) -> list[str]:
        return [f"{self.prefix}act{i}" for i in range(1, 8)]

    @property
    def tcp_site(self) -> str:
        return f"{self.prefix}tcp"

    @property
    def hand_body(self) -> str:
        return f"{self.prefix}hand"


@dataclass(frozen=True)
class ArmNames(ChainNames):
    """Names of one Panda's elements (chain plus the hand's fingers), derived from its prefix."""

    @property
    def finger_joints(self) -> list[str]:
        return [f"{self.prefix}finger_joint1", f"{self.prefix}finger_joint2"]

    @property
    def actuators(self) -> list[str]:
        return self.arm_actuators + [f"{self.prefix}act_finger1", f"{self.prefix}act_finger2"]

    @property
    def hand_geom(self) -> str:
        return f"{self.prefix}hand_capsule"

    @property
    def pad_geoms(self) -> list[str]:
        return [f"{self.prefix}left_pad", f"{self.prefix}right_pad"]

    @property
    def finger_bodies(self) -> list[str]:
        return [f"{self.prefix}left_finger", f"{self.prefix}right_finger"]


def panda_hand_xml(prefix: str, rgba: str) -> str:
    """The Panda hand's contents: hand capsule, TCP site and both fingers with their pads."""
    names = ArmNames(prefix)
    hc = HAND_CAPSULE
    parts = [
        f'<geom name="{names.hand_geom}" type="capsule" size="{hc["radius"]} {hc["half_length"]}" '
        f'pos="0 0 {hc["z"]}" quat="{_quat((1, 1, 0, 0))}" mass="{HAND_MASS}" '
        f'contype="0" conaffinity="0" rgba="{rgba}"/>',
        f'<site name="{names.tcp_site}" pos="0 0 {TCP_OFFSET}" size="0.005" rgba="1 0 0 0.5"/>',
    ]
    pad_z = TCP_OFFSET - FINGER_POS[2]
    for k, (body, joint, pad) in enumerate(zip(names.finger_bodies, names.finger_joints, names.pad_geoms)):
        quat = "1 0 0 0" if k == 0 else "0 0 0 1"
        parts.append(f'<body name="{body}" pos="{_fmt(FINGER_POS)}" quat="{quat}" gravcomp="1">')
        parts.append(
            f'<joint name="{joint}" type="slide" axis="0 1 0" range="{FINGER_RANGE[0]} {FINGER_RANGE[1]}" '
            f'damping="{GRIPPER_DAMPING}" armature="{FINGER_ARMATURE}"/>'
        )
        parts.append(
            f'<geom type="box" size="0.01 0.006 0.025" pos="0 0.016 0.028" mass="{FINGER_MASS}" '
            f'contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>'
        )
        parts.append(
            f'<geom name="{pad}" type="capsule" size="{PAD_RADIUS} {PAD_HALF_LENGTH}" '
            f'pos="0 {PAD_RADIUS} {pad_z}" mass="0.001" contype="0" conaffinity="0" '
            f'friction="1.5 0.01 0.001" rgba="0.15 0.15 0.15 1"/>'
        )
        parts.append("</body>")
    return "\n".join(parts)


def arm_body_xml(
    prefix: str,
    base_pos,
    base_yaw: float,
    rgba: str = "0.9 0.9 0.92 1",
    end_effector: Callable[[str, str], str] = panda_hand_xml,
    gains: ArmGains = MJX_PANDA_GAINS,
) -> str:
    """MJCF `<body>` tree of one Panda at `base_pos` rotated `base_yaw` about z.

    `end_effector(prefix, rgba)` supplies the contents of the `{prefix}hand` body (the
    flange frame, nested in link7): the hand with fingers by default, the stick for the
    Panda Stick (`panda_stick.py`). This keeps one copy of the kinematic chain.
    """
    names = ChainNames(prefix)
    half = base_yaw / 2
    base_quat = (math.cos(half), 0, 0, math.sin(half))
    geom = f'contype="0" conaffinity="0" rgba="{rgba}"'

    def link_geom(i: int) -> str:
        fromto, radius = _LINK_SHAPES[i]
        return (
            f'<geom name="{prefix}link{i}_geom" type="capsule" fromto="{_fmt(fromto)}" '
            f'size="{radius}" mass="{LINK_MASSES[i]}" {geom}/>'
        )

    parts = [f'<body name="{prefix}link0" pos="{_fmt(base_pos)}" quat="{_quat(base_quat)}">', link_geom(0)]
    for j, (pos, quat) in enumerate(_CHAIN):
        lo, hi = ARM_JOINT_RANGES[j]
        parts.append(f'<body name="{prefix}link{j + 1}" pos="{_fmt(pos)}" quat="{_quat(quat)}" gravcomp="1">')
        parts.append(
            f'<joint name="{names.arm_joints[j]}" range="{lo} {hi}" damping="{gains.damping[j]}" '
            f'armature="{ARMATURE}"/>'
        )
        parts.append(link_geom(j + 1))
    hand_pos, hand_quat = _HAND
    parts.append(f'<body name="{names.hand_body}" pos="{_fmt(hand_pos)}" quat="{_quat(hand_quat)}" gravcomp="1">')
    parts.append(end_effector(prefix, rgba))
    parts.append("</body>")  # hand
    parts.extend("</body>" for _ in _CHAIN)
    parts.append("</body>")  # link0
    return "\n".join(parts)


def arm_actuator_xml(prefix: str, fingers: bool = True, gains: ArmGains = MJX_PANDA_GAINS) -> str:
    """Position actuators: 7 arm joints, then (if `fingers`) both fingers, driven to one shared target.

    `fingers=False` gives the Panda Stick's actuators (no gripper), same arm gains.
    """
    names = ArmNames(prefix)
    lines = []
    for j in range(7):
        lo, hi = ARM_JOINT_RANGES[j]
        f = gains.force_limit[j]
        lines.append(
            f'<position name="{names.arm_actuators[j]}" joint="{names.arm_joints[j]}" kp="{gains.kp[j]}" '
            f'kv="{gains.kv[j]}" ctrlrange="{lo} {hi}" forcerange="{-f} {f}"/>'
        )
    for k, joint in enumerate(names.finger_joints if fingers else ()):
        lines.append(
            f'<position name="{names.actuators[7 + k]}" joint="{joint}" kp="{GRIPPER_KP}" kv="{GRIPPER_KV}" '
            f'ctrlrange="-0.01 0.04" forcerange="{-GRIPPER_FORCE_LIMIT} {GRIPPER_FORCE_LIMIT}"/>'
        )
    return "\n".join(lines)
