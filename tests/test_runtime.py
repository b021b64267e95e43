"""Process-wide JAX set-up: the XLA:CPU workaround for steps that never finish."""

from __future__ import annotations

import os
import subprocess
import sys

from conftest import ROOT
from jax_kernels.runtime import CPU_SCHEDULER_FLAG, _xla_flags_with_cpu_workaround

# A 128-env Pick Cube step at XLA's full optimisation (the suite's fast-compile flags
# hide the bug): before the workaround it compiled, was dispatched and then waited
# forever with every XLA thread idle, on this 2-core machine every time.
STEP_128_ENVS = """
import time
import jax, jax.numpy as jnp
from jax_kernels.envs import make_env
env = make_env("two_robot_pick_cube")
state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 128))
state = jax.jit(jax.vmap(env.step))(state, jnp.zeros((128, env.spec.action_size)))
print("finite", bool(jnp.isfinite(state.data.qpos).all()), flush=True)
"""


def test_the_cpu_scheduler_flag_is_added_once_and_a_users_choice_kept():
    assert _xla_flags_with_cpu_workaround("") == CPU_SCHEDULER_FLAG
    assert _xla_flags_with_cpu_workaround("--xla_foo=1") == f"--xla_foo=1 {CPU_SCHEDULER_FLAG}"
    mine = "--xla_cpu_enable_concurrency_optimized_scheduler=true"
    assert _xla_flags_with_cpu_workaround(mine) == mine
    assert CPU_SCHEDULER_FLAG in os.environ["XLA_FLAGS"]


def test_a_128_env_step_at_full_optimisation_finishes():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, "-c", STEP_128_ENVS], cwd=ROOT, env=env, capture_output=True, text=True, timeout=400
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "finite True" in proc.stdout
