"""MJCF scenes (two Franka Pandas, table, task objects) built from primitives."""

from mjx_scenes.two_panda import build_scene_xml, pick_cube_spec

__all__ = ["build_scene_xml", "pick_cube_spec"]
