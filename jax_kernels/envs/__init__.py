"""Task registry: name -> (one-line description, module, env class[, constructor kwargs]).

Env modules are imported on first use, so listing tasks builds nothing until asked.
"""

from __future__ import annotations

import functools
import importlib
import json

import jax
import jax.numpy as jnp

from jax_kernels.envs.base import EnvState, TaskSpec, auto_reset
from jax_kernels.programs import PersistentProgram

_REGISTRY: dict[str, tuple] = {
    "two_robot_pick_cube": (
        "Left arm pushes a cube across, right arm carries it to a goal.",
        "jax_kernels.envs.pick_cube",
        "PickCubeEnv",
    ),
    "two_robot_pick_ycb": (
        "Pick Cube's handover with a YCB object drawn per env.",
        "jax_kernels.envs.pick_ycb",
        "PickYcbEnv",
    ),
    "two_robot_lift_ycb": (
        "Both arms lift a round YCB object too large for one gripper.",
        "jax_kernels.envs.lift_ycb",
        "LiftYcbEnv",
    ),
    "two_robot_stack_cube": (
        "Right arm places the green cube, left arm stacks the blue one on it.",
        "jax_kernels.envs.stack_cube",
        "StackCubeEnv",
    ),
    "two_robot_lift_ycb_drawer": (
        'Both arms lift a round YCB object onto the white drawer: "lift the round object and place it on top of the white drawer".',
        "jax_kernels.envs.lift_drawer",
        "LiftDrawerEnv",
    ),
    "two_robot_push_box": (
        "Two Panda Sticks push a long box onto a goal rectangle (one arm alone turns it).",
        "jax_kernels.envs.push_box",
        "PushBoxEnv",
    ),
    "two_robot_push_box_y": (
        "Push Box with each stick moving along y only (the report's simplification, 5.6.1).",
        "jax_kernels.envs.push_box",
        "PushBoxEnv",
        {"y_only": True},
    ),
}


def task_names() -> list[str]:
    return sorted(_REGISTRY)


# Matmul precision of the physics. XLA runs float32 matmuls on NVIDIA GPUs since Ampere
# in TF32 (10-bit mantissa) by default; MJX's constraint solver is not made for that
# (MuJoCo Playground issue #86: training degrades on Ampere and later cards). CPUs ignore it.
PHYSICS_MATMUL_PRECISION = "highest"


def _jit_with_precision(fn, precision: str | None):
    """`jit(fn)`, traced and called under matmul `precision`. The precision is set around
    the call, not only inside: it is part of JAX's trace-cache key, so calls from a
    training step (where `step` calls `reset`) and from top-level code share one trace."""
    jitted = jax.jit(fn)
    if precision is None:
        return jitted

    def under_precision(f):
        def wrapped(*args, **kwargs):
            with jax.default_matmul_precision(precision):
                return f(*args, **kwargs)

        return wrapped

    call = under_precision(jitted)
    call.lower = under_precision(jitted.lower)
    return call


# Built envs by their arguments. An env is never changed after `make_env`, so the phases
# and trainers of one process that ask for the same task share one object, and with it
# the traces of its jitted `reset`, `step` and `batched_step` (the MJX step's trace is
# most of a program's build time: seconds per trainer on a CPU).
_BUILT: dict[str, object] = {}


def make_env(name: str, physics_precision: str | None = PHYSICS_MATMUL_PRECISION, **kwargs):
    """Task `name`, built once per process for each set of arguments; `physics_precision`
    is the matmul precision that `reset` and `step` are traced with (None: JAX's default,
    TF32 on recent GPUs)."""
    if name not in _REGISTRY:
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(task_names())}")
    try:
        key = json.dumps([name, physics_precision, kwargs], sort_keys=True)
    except TypeError:
        # An argument JSON cannot hold exactly (e.g. an array, whose repr is truncated): no
        # key would tell two such envs apart, so this one is neither shared nor persisted.
        return _build_env(name, physics_precision, kwargs, None)
    if key not in _BUILT:
        _BUILT[key] = _build_env(name, physics_precision, kwargs, key)
    return _BUILT[key]


def _build_env(name: str, physics_precision: str | None, kwargs: dict, fingerprint: str | None):
    _, module, cls, *fixed = _REGISTRY[name]
    kwargs = {**(fixed[0] if fixed else {}), **kwargs}
    env = getattr(importlib.import_module(module), cls)(**kwargs)
    # `reset` and `step` as jitted functions: every program that contains them (training
    # iteration, evaluation, export) reuses one trace of the MJX step per signature, instead
    # of retracing it (seconds) in each; XLA inlines them, so the compiled code is the same.
    reset, step, advance = env.reset, env.step, env.advance
    env.reset = _jit_with_precision(reset, physics_precision)
    env.step = _jit_with_precision(step, physics_precision)
    # The trainers' batched step, traced under `vmap` in one pass: batching the jitted
    # per-env step's jaxpr instead costs a second pass over it (about 3 s of a 6-9 s
    # trace of Pick Cube on a small CPU). See `batched_step`. Its trace is also kept
    # across processes (`programs`): the env's build arguments are all it closes over.
    precision = None if physics_precision is None else functools.partial(jax.default_matmul_precision, physics_precision)
    env.batched_step = PersistentProgram(_lazily_resetting(env, advance), f"{name}-batched-step", fingerprint, precision)
    env.batched_reset = PersistentProgram(jax.vmap(reset), f"{name}-batched-reset", fingerprint, precision)
    return env


def _lazily_resetting(env, advance):
    """`vmap(env.step)` that computes the batch's resets only on a step where some env is
    done. Under `vmap` a per-env reset is computed on every step and then discarded by a
    select; episodes of one batch mostly end together (every `episode_length` steps), so
    this skips the reset (kinematics, observation and the depth render) on the other
    steps. The result is `vmap(env.step)`'s, bit for bit."""
    v_advance = jax.vmap(advance)
    v_reset = jax.vmap(lambda s: auto_reset(env, s))

    def step(states, actions):
        stepped = v_advance(states, actions)
        return jax.lax.cond(jnp.any(stepped.done), v_reset, lambda s: s, stepped)

    return step


def batched_reset(env):
    """`env.reset` over a leading env axis of keys (and betas): `make_env`'s persistent
    program, or `vmap(env.reset)` for an env built otherwise."""
    return getattr(env, "batched_reset", None) or jax.vmap(env.reset)


def batched_reset_at(env, keys: jax.Array, beta) -> "EnvState":
    """`batched_reset(env)` of one env per key, every one at ramp factor `beta` (a scalar):
    what a phase's fresh envs need to start where its randomisation ramp stands."""
    return batched_reset(env)(keys, jnp.full(keys.shape[0], beta, jnp.float32))


def batched_step(env):
    """`env.step` over a leading env axis: `make_env`'s one-pass batched trace (which
    resets lazily), or `vmap(env.step)` for an env built otherwise."""
    return getattr(env, "batched_step", None) or jax.vmap(env.step)


__all__ = ["EnvState", "TaskSpec", "batched_reset", "batched_reset_at", "batched_step", "make_env", "task_names"]
