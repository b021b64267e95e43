"""MJCF text helpers shared by the scene builders.

One copy of the number formatting and of the scene header, so the two-Panda
scenes (`two_panda.py`) and the Panda Stick scene (`panda_stick.py`) cannot
drift apart in compiler flags, solver options, contact defaults or the table.
"""

from __future__ import annotations

import math

# Contact softness of every geom default and every explicit `<pair>` (pairs take no geom
# defaults): MuJoCo clamps the time constant to 2 physics steps, so it is 10 ms at the
# two-Panda scenes' 200 Hz (about 2 mm penetration under a full grip) and 20 ms at 100 Hz.
PAIR_SOLREF = "0.01 1"
PAIR_SOLIMP = "0.95 0.99 0.001"


def _fmt(values) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _quat(q) -> str:
    n = math.sqrt(sum(c * c for c in q))
    return _fmt(c / n for c in q)


def scene_header_xml(
    model: str,
    timestep: float,
    iterations: int,
    camera_pos: str,
    camera_xyaxes: str,
    table_top_size: str,
    table_top_pos: str,
) -> str:
    """Start of a table scene: everything up to the table geoms, inside an open `<worldbody>`.

    The table top is the plane z = 0 (the only table geom pairs refer to, "table"); the
    box "table_top" under it is visual only. The caller appends its bodies, then closes
    `</worldbody>` and adds its `<contact>` and `<actuator>` sections.
    """
    return f"""<mujoco model="{model}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast" solver="Newton" iterations="{iterations}"
          ls_iterations="8" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <size memory="1M"/>
  <visual><global offwidth="512" offheight="512"/></visual>
  <default>
    <joint axis="0 0 1"/>
    <geom solref="{PAIR_SOLREF}" solimp="{PAIR_SOLIMP}"/>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256" rgb1="0.35 0.3 0.25"
             rgb2="0.4 0.35 0.3"/>
    <material name="table" texture="grid" texrepeat="4 4"/>
  </asset>
  <worldbody>
    <light pos="0 0 2.5" dir="0 0 -1" directional="true"/>
    <camera name="third_person" pos="{camera_pos}" xyaxes="{camera_xyaxes}"/>
    <geom name="table" type="plane" size="0 0 0.05" material="table" contype="0" conaffinity="0"/>
    <geom name="table_top" type="box" size="{table_top_size}" pos="{table_top_pos}"
          contype="0" conaffinity="0" rgba="0.55 0.45 0.35 1"/>
"""
