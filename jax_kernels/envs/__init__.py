"""Task registry: name -> env constructor."""

from __future__ import annotations

from typing import Callable

from jax_kernels.envs.base import EnvState, TaskSpec

_REGISTRY: dict[str, tuple[str, Callable]] = {}


def _pick_cube(**kwargs):
    from jax_kernels.envs.pick_cube import PickCubeEnv

    return PickCubeEnv(**kwargs)


def _pick_ycb(**kwargs):
    from jax_kernels.envs.pick_ycb import PickYcbEnv

    return PickYcbEnv(**kwargs)


_REGISTRY["two_robot_pick_ycb"] = ("Pick Cube's handover with a YCB object drawn per env.", _pick_ycb)
def _lift_ycb(**kwargs):
    from jax_kernels.envs.lift_ycb import LiftYcbEnv

    return LiftYcbEnv(**kwargs)


_REGISTRY["two_robot_lift_ycb"] = ("Both arms lift a round YCB object too large for one gripper.", _lift_ycb)
def _stack_cube(**kwargs):
    from jax_kernels.envs.stack_cube import StackCubeEnv

    return StackCubeEnv(**kwargs)


_REGISTRY["two_robot_stack_cube"] = ("Right arm places the green cube, left arm stacks the blue one on it.", _stack_cube)
_REGISTRY["two_robot_pick_cube"] = ("Left arm pushes a cube across, right arm carries it to a goal.", _pick_cube)


def task_names() -> list[str]:
    return sorted(_REGISTRY)


def make_env(name: str, **kwargs):
    if name not in _REGISTRY:
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(task_names())}")
    return _REGISTRY[name][1](**kwargs)


__all__ = ["EnvState", "TaskSpec", "make_env", "task_names"]
