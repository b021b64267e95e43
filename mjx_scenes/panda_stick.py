"""Panda Stick arms and the Two Robot Push Box scene, as MJCF.

Panda Stick (FACTS): the 7-DoF Panda chain of `mjx_scenes.panda` without the
gripper; the hand frame carries a stick of radius 0.008 m and length 0.10 m
centred 0.10 m beyond the hand frame, and the TCP site sits at its tip, 0.15 m
beyond the hand. MJX has no box-cylinder collider, so the stick's collision
geom is a capsule of the same radius whose rounded ends span exactly the
stick's 0.05 m .. 0.15 m (segment half-length 0.05 - 0.008): the TCP is the
outermost point of the capsule's tip cap.

Push Box layout: the table top is the plane z = 0. Both arms stand side by
side behind the table at y = BASE_Y, facing +y (the push direction), the left
arm (agent 0, prefix `l_`) at x = -BASE_X and the right one (agent 1, `r_`) at
x = +BASE_X. The red box is long along x so that each stick pushes near one
end of it; the blue goal rectangle is a visual-only mocap body (so each env's
goal shows in its own data). Only eight contact pairs exist: each stick vs the
box (frictionless), the box's four corner feet vs the table (see `box_feet_xml`),
and each stick vs the table (frictionless, so a tip dipping during a fast move
cannot slide under the box and scoop it up). Arm links collide with nothing.
Physics runs at 100 Hz with up to 10 Newton iterations per step: with the 4 of
the two-Panda scenes the solver stops short when a stick strikes the box, and
the box hops or tips over (plain MuJoCo shows the same).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mjx_scenes.panda import (
    _CHAIN,
    _HAND,
    _LINK_SHAPES,
    ARM_DAMPING,
    ARM_FORCE_LIMIT,
    ARM_JOINT_RANGES,
    ARM_KP,
    ARM_KV,
    ARMATURE,
    LINK_MASSES,
    _fmt,
    _quat,
)

STICK_RADIUS = 0.008
STICK_LENGTH = 0.10
STICK_CENTRE = 0.10
TCP_OFFSET = STICK_CENTRE + STICK_LENGTH / 2  # 0.15 m beyond the hand frame
STICK_MASS = 0.2

PHYSICS_DT = 0.01
CONTROL_SUBSTEPS = 5
CONTROL_DT = PHYSICS_DT * CONTROL_SUBSTEPS

BASE_X = 0.2
BASE_Y = -0.65
BASE_YAW = math.pi / 2  # facing +y
# Box half sizes (x, y, z): 0.5 m long, 10 cm deep, 4 cm high (flat, so a push high on its
# face does not tip it over); density 1000 gives 2 kg.
BOX_HALF = (0.25, 0.05, 0.02)
BOX_DENSITY = 1000.0
BOX_FRICTION = 0.5
# Goal rectangle half sizes (x, y): a little smaller than the box footprint.
GOAL_HALF = (0.2, 0.04)


@dataclass(frozen=True)
class StickArmNames:
    prefix: str

    @property
    def arm_joints(self) -> list[str]:
        return [f"{self.prefix}joint{i}" for i in range(1, 8)]

    @property
    def actuators(self) -> list[str]:
        return [f"{self.prefix}act{i}" for i in range(1, 8)]

    @property
    def tcp_site(self) -> str:
        return f"{self.prefix}tcp"

    @property
    def stick_geom(self) -> str:
        return f"{self.prefix}stick"

    @property
    def hand_body(self) -> str:
        return f"{self.prefix}hand"


LEFT = StickArmNames("l_")
RIGHT = StickArmNames("r_")
ARMS = (LEFT, RIGHT)
LEFT_BASE = (-BASE_X, BASE_Y, 0.0)
RIGHT_BASE = (BASE_X, BASE_Y, 0.0)
BASES = (LEFT_BASE, RIGHT_BASE)


def stick_arm_body_xml(prefix: str, base_pos, base_yaw: float, rgba: str = "0.9 0.9 0.92 1") -> str:
    """MJCF `<body>` tree of one Panda Stick at `base_pos` rotated `base_yaw` about z."""
    names = StickArmNames(prefix)
    half = base_yaw / 2
    geom = f'contype="0" conaffinity="0" rgba="{rgba}"'

    def link_geom(i: int) -> str:
        fromto, radius = _LINK_SHAPES[i]
        return (
            f'<geom name="{prefix}link{i}_geom" type="capsule" fromto="{_fmt(fromto)}" '
            f'size="{radius}" mass="{LINK_MASSES[i]}" {geom}/>'
        )

    parts = [
        f'<body name="{prefix}link0" pos="{_fmt(base_pos)}" quat="{_quat((math.cos(half), 0, 0, math.sin(half)))}">',
        link_geom(0),
    ]
    for j, (pos, quat) in enumerate(_CHAIN):
        lo, hi = ARM_JOINT_RANGES[j]
        parts.append(f'<body name="{prefix}link{j + 1}" pos="{_fmt(pos)}" quat="{_quat(quat)}" gravcomp="1">')
        parts.append(
            f'<joint name="{names.arm_joints[j]}" range="{lo} {hi}" damping="{ARM_DAMPING[j]}" '
            f'armature="{ARMATURE}"/>'
        )
        parts.append(link_geom(j + 1))
    hand_pos, hand_quat = _HAND
    parts.append(f'<body name="{names.hand_body}" pos="{_fmt(hand_pos)}" quat="{_quat(hand_quat)}" gravcomp="1">')
    # A small flange disc (visual) and the stick (the arm's only colliding geom, via pairs).
    parts.append(
        f'<geom type="cylinder" size="0.035 0.01" pos="0 0 0.01" mass="0.3" {geom}/>'
    )
    seg_half = STICK_LENGTH / 2 - STICK_RADIUS
    parts.append(
        f'<geom name="{names.stick_geom}" type="capsule" size="{STICK_RADIUS} {seg_half:.6g}" '
        f'pos="0 0 {STICK_CENTRE}" mass="{STICK_MASS}" contype="0" conaffinity="0" '
        f'friction="0.3 0.005 0.0001" rgba="0.15 0.15 0.15 1"/>'
    )
    parts.append(f'<site name="{names.tcp_site}" pos="0 0 {TCP_OFFSET}" size="0.005" rgba="1 0 0 0.5"/>')
    parts.append("</body>")  # hand
    parts.extend("</body>" for _ in _CHAIN)
    parts.append("</body>")  # link0
    return "\n".join(parts)


def stick_arm_actuator_xml(prefix: str) -> str:
    """Position actuators on the 7 arm joints (mjx_panda gains)."""
    names = StickArmNames(prefix)
    lines = []
    for j in range(7):
        lo, hi = ARM_JOINT_RANGES[j]
        f = ARM_FORCE_LIMIT[j]
        lines.append(
            f'<position name="{names.actuators[j]}" joint="{names.arm_joints[j]}" kp="{ARM_KP[j]}" '
            f'kv="{ARM_KV[j]}" ctrlrange="{lo} {hi}" forcerange="{-f} {f}"/>'
        )
    return "\n".join(lines)


PAIR_SOLREF = "0.01 1"
PAIR_SOLIMP = "0.95 0.99 0.001"


def _pair(g1: str, g2: str, condim: int, friction: float) -> str:
    fr = f"{friction:.6g} {friction:.6g} 0.005 0.0001 0.0001"
    return (
        f'<pair geom1="{g1}" geom2="{g2}" condim="{condim}" friction="{fr}" '
        f'solref="{PAIR_SOLREF}" solimp="{PAIR_SOLIMP}"/>'
    )


# The box rests on the table through four small massless spheres in its bottom corners, not
# a box-plane pair: MJX's plane-convex collider keeps only the vertices within 1 mm of the
# deepest one, so a 0.5 m box tilted by a quarter of a degree stands on one corner and a
# push presses that corner centimetres into the table. Sphere-plane contacts are
# independent per foot. (The box never tips far with the sticks pushing, so the top corners
# need no feet.)
FOOT_RADIUS = 0.005
BOX_FEET = tuple(f"box_foot{i}" for i in range(4))


def box_feet_xml(box_half=BOX_HALF) -> str:
    bx, by, bz = (h - FOOT_RADIUS for h in box_half)
    corners = ((-bx, -by), (bx, -by), (-bx, by), (bx, by))
    return "".join(
        f'<geom name="{name}" type="sphere" size="{FOOT_RADIUS}" pos="{x:.6g} {y:.6g} {-bz:.6g}" mass="0" '
        f'contype="0" conaffinity="0" rgba="0.85 0.1 0.1 1"/>'
        for name, (x, y) in zip(BOX_FEET, corners)
    )


def push_box_scene_xml(box_half=BOX_HALF, goal_half=GOAL_HALF, box_density: float = BOX_DENSITY) -> str:
    """Full MJCF: two Panda Sticks, the table plane, the red box and the blue goal rectangle."""
    bx, by, bz = box_half
    gx, gy = goal_half
    arms = [stick_arm_body_xml(n.prefix, base, BASE_YAW) for n, base in zip(ARMS, BASES)]
    # Frictionless sticks (condim 1): a push is a pure normal force, and the solver has fewer rows.
    pairs = [_pair(n.stick_geom, "box_geom", 1, 0.0) for n in ARMS]
    feet = box_feet_xml(box_half)
    pairs.extend(_pair(name, "table", 3, BOX_FRICTION) for name in BOX_FEET)
    # Frictionless stick-table pairs keep a tip from sinking through the table and under the box.
    pairs.extend(_pair(n.stick_geom, "table", 1, 0.0) for n in ARMS)
    return f"""<mujoco model="two_panda_stick_push_box">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{PHYSICS_DT}" integrator="implicitfast" solver="Newton" iterations="10"
          ls_iterations="8" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <size memory="1M"/>
  <visual><global offwidth="512" offheight="512"/></visual>
  <default>
    <joint axis="0 0 1"/>
    <geom solref="0.01 1" solimp="0.95 0.99 0.001"/>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256" rgb1="0.35 0.3 0.25"
             rgb2="0.4 0.35 0.3"/>
    <material name="table" texture="grid" texrepeat="4 4"/>
  </asset>
  <worldbody>
    <light pos="0 0 2.5" dir="0 0 -1" directional="true"/>
    <camera name="third_person" pos="0 -1.3 1.0" xyaxes="1 0 0 0 0.6 0.8"/>
    <geom name="table" type="plane" size="0 0 0.05" material="table" contype="0" conaffinity="0"/>
    <geom name="table_top" type="box" size="0.6 0.5 0.01" pos="0 -0.15 -0.01"
          contype="0" conaffinity="0" rgba="0.55 0.45 0.35 1"/>
    <body name="goal" mocap="true" pos="0 0.05 0">
      <geom name="goal_rect" type="box" size="{gx} {gy} 0.0005" pos="0 0 0.0005" contype="0" conaffinity="0"
            rgba="0.1 0.3 0.95 0.7"/>
    </body>
    <body name="box" pos="0 -0.15 {bz}">
      <freejoint name="box_joint"/>
      <geom name="box_geom" type="box" size="{bx} {by} {bz}" density="{box_density}" contype="0"
            conaffinity="0" rgba="0.85 0.1 0.1 1"/>
      {feet}
    </body>
    {chr(10).join(arms)}
  </worldbody>
  <contact>
{chr(10).join("    " + p for p in pairs)}
  </contact>
  <actuator>
    {stick_arm_actuator_xml(LEFT.prefix)}
    {stick_arm_actuator_xml(RIGHT.prefix)}
  </actuator>
</mujoco>
"""
