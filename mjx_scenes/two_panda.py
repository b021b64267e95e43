"""Scene builder: two Pandas facing each other across a table (FACTS section 1).

The table top is the plane z = 0. The left arm (agent 0, prefix `l_`) stands at
(0, -0.75, 0) facing +y, the right arm (agent 1, prefix `r_`) at (0, +0.75, 0)
facing -y. Physics runs at 200 Hz with 10 substeps per 20 Hz control step: at 100 Hz
the contact time constant is clamped to 20 ms (2 steps), the finger pads sink about
1 cm into a squeezed 4 cm cube and a scripted top grasp holds only a cube whose yaw
matches the gripper's exactly; at 200 Hz (10 ms), with the finger armature of
`mjx_scenes.panda.FINGER_ARMATURE`, they sink under 1 mm and the grasp holds
yawed cubes too (`tests/test_pick_cube.py`). MuJoCo Playground's Panda also
runs at 200 Hz.

Every collision is an explicit `<pair>`: MJX pays for each *possible* contact
pair on every step, so the scene lists exactly the pairs a task needs
(object-table, object-pads, object-hands, pads-table, hands-table) and nothing
else. Arm links do not collide.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from mjx_scenes.mjcf import PAIR_SOLIMP, PAIR_SOLREF, scene_header_xml
from mjx_scenes.panda import MJX_PANDA_GAINS, ArmGains, ArmNames, arm_actuator_xml, arm_body_xml

PHYSICS_DT = 0.005
CONTROL_SUBSTEPS = 10
CONTROL_DT = PHYSICS_DT * CONTROL_SUBSTEPS
LEFT = ArmNames("l_")
RIGHT = ArmNames("r_")
ARMS = (LEFT, RIGHT)
LEFT_BASE = (0.0, -0.75, 0.0)
RIGHT_BASE = (0.0, 0.75, 0.0)
TABLE_CENTRE_X = -0.12


@dataclass
class SceneObject:
    """A free body the grippers manipulate; `geom_xml` holds its (named) geoms."""

    name: str
    geom_xml: str
    geom_names: list[str]
    pos: tuple[float, float, float]
    # condim 3: sliding friction for everything that holds or rests the object.
    condim: int = 3


@dataclass
class SceneSpec:
    objects: list[SceneObject] = field(default_factory=list)
    sites_xml: str = ""
    # Object-object pairs (geom1, geom2, condim), e.g. a cube stacked on another.
    extra_pairs: list[tuple[str, str, int]] = field(default_factory=list)


def _pair(g1: str, g2: str, condim: int) -> str:
    return f'<pair geom1="{g1}" geom2="{g2}" condim="{condim}" solref="{PAIR_SOLREF}" solimp="{PAIR_SOLIMP}"/>'


def build_scene_xml(spec: SceneSpec, arm_gains: ArmGains = MJX_PANDA_GAINS) -> str:
    """Full MJCF for two Pandas (both arms with `arm_gains`), the table, the spec's objects and sites."""
    bodies = [
        arm_body_xml(LEFT.prefix, LEFT_BASE, math.pi / 2, gains=arm_gains),
        arm_body_xml(RIGHT.prefix, RIGHT_BASE, -math.pi / 2, gains=arm_gains),
    ]
    for obj in spec.objects:
        bodies.append(
            f'<body name="{obj.name}" pos="{" ".join(map(str, obj.pos))}">'
            f'<freejoint name="{obj.name}_joint"/>{obj.geom_xml}</body>'
        )
    pairs = []
    for arm in ARMS:
        # Frictionless (condim 1) keeps the fingertip/palm-table contacts cheap.
        for pad in arm.pad_geoms:
            pairs.append(_pair(pad, "table", 1))
        pairs.append(_pair(arm.hand_geom, "table", 1))
    for obj in spec.objects:
        for g in obj.geom_names:
            pairs.append(_pair(g, "table", obj.condim))
            for arm in ARMS:
                for pad in arm.pad_geoms:
                    pairs.append(_pair(pad, g, obj.condim))
                pairs.append(_pair(arm.hand_geom, g, obj.condim))
    pairs.extend(_pair(g1, g2, condim) for g1, g2, condim in spec.extra_pairs)
    header = scene_header_xml(
        model="two_panda",
        timestep=PHYSICS_DT,
        iterations=4,
        camera_pos="1.1 0 0.9",
        camera_xyaxes="0 1 0 -0.6 0 0.8",
        table_top_size="0.6 0.9 0.01",
        table_top_pos=f"{TABLE_CENTRE_X} 0 -0.01",
    )
    return header + f"""    {spec.sites_xml}
    {chr(10).join(bodies)}
  </worldbody>
  <contact>
    {chr(10).join("    " + p for p in pairs)}
  </contact>
  <actuator>
    {arm_actuator_xml(LEFT.prefix, gains=arm_gains)}
    {arm_actuator_xml(RIGHT.prefix, gains=arm_gains)}
  </actuator>
</mujoco>
"""


def _cube(name: str, half: float, pos, rgba: str) -> SceneObject:
    return SceneObject(
        name=name,
        geom_xml=(
            f'<geom name="{name}_geom" type="box" size="{half} {half} {half}" density="1000" '
            f'contype="0" conaffinity="0" rgba="{rgba}"/>'
        ),
        geom_names=[f"{name}_geom"],
        pos=pos,
    )


def stack_cube_spec(half_size: float = 0.02) -> SceneSpec:
    """Two Robot Stack Cube: blue cube A (left), green cube B (right), a goal disc (site)."""
    a = _cube("cube_a", half_size, (0.0, -0.15, half_size), "0.1 0.2 0.9 1")
    b = _cube("cube_b", half_size, (0.0, 0.15, half_size), "0.1 0.8 0.2 1")
    goal = '<site name="goal" type="cylinder" pos="0 0 0.001" size="0.06 0.001" rgba="0.9 0.9 0.9 0.6"/>'
    return SceneSpec(objects=[a, b], sites_xml=goal, extra_pairs=[("cube_a_geom", "cube_b_geom", 3)])


def pick_cube_spec(half_size: float = 0.02) -> SceneSpec:
    """Two Robot Pick Cube: a red cube and a green goal marker (site, no collision)."""
    cube = SceneObject(
        name="cube",
        geom_xml=(
            f'<geom name="cube_geom" type="box" size="{half_size} {half_size} {half_size}" '
            f'density="1000" contype="0" conaffinity="0" rgba="0.85 0.1 0.1 1"/>'
        ),
        geom_names=["cube_geom"],
        pos=(0.0, -0.15, half_size),
    )
    goal = '<site name="goal" pos="0 0.15 0.1" size="0.025" rgba="0.1 0.9 0.1 0.4"/>'
    return SceneSpec(objects=[cube], sites_xml=goal)


OBJECT_GEOMS = ("object_sphere", "object_capsule", "object_box", "object_cylinder")


def ycb_object_spec() -> SceneSpec:
    """One object body holding one geom per primitive type (see docs/objects.md).

    Every env activates one geom by giving it the drawn object's size and pair
    margins of 0; the other three shrink to 1 mm at the centre and get pair margins
    of -1000 (a contact there is never active). Sizes here are placeholders.
    """
    capsule_along_x = "0.7071068 0 0.7071068 0"
    geoms = (
        '<geom name="object_sphere" type="sphere" size="0.03" density="300" contype="0" conaffinity="0" '
        'rgba="0.85 0.35 0.1 1"/>'
        f'<geom name="object_capsule" type="capsule" size="0.02 0.05" quat="{capsule_along_x}" density="300" '
        'contype="0" conaffinity="0" rgba="0.85 0.75 0.1 1"/>'
        '<geom name="object_box" type="box" size="0.03 0.03 0.03" density="300" contype="0" conaffinity="0" '
        'rgba="0.2 0.4 0.85 1"/>'
        '<geom name="object_cylinder" type="cylinder" size="0.03 0.05" density="300" contype="0" '
        'conaffinity="0" rgba="0.6 0.6 0.65 1"/>'
    )
    obj = SceneObject(name="object", geom_xml=geoms, geom_names=list(OBJECT_GEOMS), pos=(0.0, -0.15, 0.05))
    goal = '<site name="goal" pos="0 0.15 0.1" size="0.025" rgba="0.1 0.9 0.1 0.4"/>'
    return SceneSpec(objects=[obj], sites_xml=goal)
