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

from mjx_scenes.mjcf import PAIR_SOLIMP, PAIR_SOLREF, scene_header_xml
from mjx_scenes.panda import ChainNames, arm_actuator_xml, arm_body_xml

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
class StickArmNames(ChainNames):
    """Names of one Panda Stick's elements: the Panda chain's, plus the stick."""

    @property
    def actuators(self) -> list[str]:
        return self.arm_actuators

    @property
    def stick_geom(self) -> str:
        return f"{self.prefix}stick"


LEFT = StickArmNames("l_")
RIGHT = StickArmNames("r_")
ARMS = (LEFT, RIGHT)
LEFT_BASE = (-BASE_X, BASE_Y, 0.0)
RIGHT_BASE = (BASE_X, BASE_Y, 0.0)
BASES = (LEFT_BASE, RIGHT_BASE)


def stick_xml(prefix: str, rgba: str) -> str:
    """The Panda Stick's end effector (contents of the hand body): flange disc, stick, TCP site."""
    names = StickArmNames(prefix)
    seg_half = STICK_LENGTH / 2 - STICK_RADIUS
    # A small flange disc (visual) and the stick (the arm's only colliding geom, via pairs).
    return "\n".join(
        [
            f'<geom type="cylinder" size="0.035 0.01" pos="0 0 0.01" mass="0.3" '
            f'contype="0" conaffinity="0" rgba="{rgba}"/>',
            f'<geom name="{names.stick_geom}" type="capsule" size="{STICK_RADIUS} {seg_half:.6g}" '
            f'pos="0 0 {STICK_CENTRE}" mass="{STICK_MASS}" contype="0" conaffinity="0" '
            f'friction="0.3 0.005 0.0001" rgba="0.15 0.15 0.15 1"/>',
            f'<site name="{names.tcp_site}" pos="0 0 {TCP_OFFSET}" size="0.005" rgba="1 0 0 0.5"/>',
        ]
    )


def stick_arm_body_xml(prefix: str, base_pos, base_yaw: float, rgba: str = "0.9 0.9 0.92 1") -> str:
    """MJCF `<body>` tree of one Panda Stick: the Panda chain of `panda.arm_body_xml` ending in the stick."""
    return arm_body_xml(prefix, base_pos, base_yaw, rgba, end_effector=stick_xml)


def stick_arm_actuator_xml(prefix: str) -> str:
    """Position actuators on the 7 arm joints (mjx_panda gains; no gripper)."""
    return arm_actuator_xml(prefix, fingers=False)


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
    header = scene_header_xml(
        model="two_panda_stick_push_box",
        timestep=PHYSICS_DT,
        iterations=10,
        camera_pos="0 -1.3 1.0",
        camera_xyaxes="1 0 0 0 0.6 0.8",
        table_top_size="0.6 0.5 0.01",
        table_top_pos="0 -0.15 -0.01",
    )
    return header + f"""    <body name="goal" mocap="true" pos="0 0.05 0">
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
