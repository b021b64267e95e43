"""Scene for Two Robot Lift YCB onto Drawer: Lift YCB's scene plus a static cabinet of drawers.

Cabinet layout (world frame; table top z = 0, arms at y = -+0.75 facing each other):
three drawer units side by side along y, beyond the lift area on the +x side
(towards the third-person camera), each one box of its colour (the collision
geom) with a drawer front and a handle on its +x face (visual only):

    red   centre y = -0.21      white centre y = 0      blue  centre y = +0.21
    every unit: x in [0.19, 0.35] (centre 0.27), 0.18 m wide (y), top at z = 0.10

The object spawns at x, y in [-0.05, 0.05] (radius 0.09 at scale 1, 0.108 at the
largest scale draw), so it starts at least 3 cm clear of the cabinet. The white
unit's top is a tray: a 1.5 cm high, 1 cm thick rail along its edges stops a
released ball from rolling off (a ball resting on the tray floor can move at most
about 2 cm from the centre in x, 3 cm in y, before it meets the rail). The red and
blue tops are flat. Colours and positions are fixed.

Everything is static (world geoms, no joints, no drawer slides): the cabinet adds
no degrees of freedom. Collision: only the object's sphere geom gets pairs with
the cabinet (3 unit boxes + 4 white rails = 7 sphere-box pairs); the arms, hands
and finger pads pass through the cabinet, as arm links pass through each other.
The task's objects are the round (sphere) YCB objects only; MJX would also
collide capsules and boxes with boxes, but it has no box-cylinder collider, and
the other primitives' geoms are inactive in this task anyway, so no pairs are
listed for them (each listed pair costs every step, active or not).
"""

from __future__ import annotations

from dataclasses import dataclass

from mjx_scenes.mjcf import _fmt
from mjx_scenes.two_panda import SceneSpec, ycb_object_spec

CABINET_X = 0.27
DRAWER_HALF = (0.08, 0.09, 0.05)  # half depth (x), half width (y), half height (z)
TOP_Z = 2 * DRAWER_HALF[2]
RAIL_HEIGHT = 0.015
RAIL_THICKNESS = 0.01
TARGET_COLOUR = "white"


@dataclass(frozen=True)
class Drawer:
    colour: str
    rgba: tuple[float, float, float, float]
    y: float

    @property
    def geom(self) -> str:
        return f"drawer_{self.colour}"

    @property
    def top(self) -> tuple[float, float, float]:
        """Centre of the unit's top face (the tray floor for the white unit)."""
        return (CABINET_X, self.y, TOP_Z)


DRAWERS = (
    Drawer("red", (0.8, 0.12, 0.1, 1.0), -0.21),
    Drawer("white", (0.95, 0.95, 0.93, 1.0), 0.0),
    Drawer("blue", (0.12, 0.3, 0.85, 1.0), 0.21),
)
BY_COLOUR = {d.colour: d for d in DRAWERS}


def _box(name: str, half, pos, rgba) -> str:
    # Collision only through the explicit pairs (contype = conaffinity = 0 for every geom).
    return (
        f'<geom name="{name}" type="box" size="{_fmt(half)}" pos="{_fmt(pos)}" '
        f'contype="0" conaffinity="0" rgba="{_fmt(rgba)}"/>'
    )


def rail_geoms(drawer: Drawer) -> list[tuple[str, tuple, tuple]]:
    """(name, half size, position) of the four rails around a unit's top edge."""
    hx, hy, _ = DRAWER_HALF
    t, h = RAIL_THICKNESS / 2, RAIL_HEIGHT / 2
    x, y, z = drawer.top
    zc = z + h
    return [
        (f"{drawer.geom}_rail_xp", (t, hy, h), (x + hx - t, y, zc)),
        (f"{drawer.geom}_rail_xn", (t, hy, h), (x - hx + t, y, zc)),
        (f"{drawer.geom}_rail_yp", (hx - 2 * t, t, h), (x, y + hy - t, zc)),
        (f"{drawer.geom}_rail_yn", (hx - 2 * t, t, h), (x, y - hy + t, zc)),
    ]


def cabinet_xml(target: str = TARGET_COLOUR) -> tuple[str, list[str]]:
    """World geoms of the cabinet and the names of those the object collides with."""
    hx, hy, hz = DRAWER_HALF
    parts, colliding = [], []
    for d in DRAWERS:
        parts.append(_box(d.geom, DRAWER_HALF, (CABINET_X, d.y, hz), d.rgba))
        colliding.append(d.geom)
        # Drawer front (slightly darker), proud of the +x face, and a dark handle.
        front = tuple(0.8 * c for c in d.rgba[:3]) + (1.0,)
        parts.append(_box(f"{d.geom}_front", (0.004, hy - 0.01, hz - 0.01), (CABINET_X + hx + 0.004, d.y, hz), front))
        handle_pos = (CABINET_X + hx + 0.016, d.y, hz + 0.01)
        parts.append(_box(f"{d.geom}_handle", (0.008, 0.035, 0.006), handle_pos, (0.15, 0.15, 0.15, 1)))
        if d.colour == target:
            for name, half, pos in rail_geoms(d):
                parts.append(_box(name, half, pos, d.rgba))
                colliding.append(name)
    return "\n    ".join(parts), colliding


def lift_drawer_spec(target: str = TARGET_COLOUR) -> SceneSpec:
    """Lift YCB's object body (one geom per primitive), the cabinet and its 7 sphere-box pairs.

    Lift YCB's goal-marker site is left out: the instruction names the place target.
    """
    spec = ycb_object_spec()
    xml, colliding = cabinet_xml(target)
    # No goal marker: the instruction names the target, a marker would give it away.
    spec.sites_xml = xml
    spec.extra_pairs = list(spec.extra_pairs) + [("object_sphere", g, 3) for g in colliding]
    return spec
