"""`bench`'s physics part (the PPO and SAC loops' parts are in the e2e tests)."""

from __future__ import annotations

import json

from test_cli_e2e import cli


def test_bench_physics_times_one_compiled_program_at_the_configs_size():
    """The timed calls of the physics program run the program the untimed first call
    compiled. Its first state used to come from a jitted `vmap(env.reset)`, uncommitted,
    unlike the program's own outputs, so the first timed call compiled a second program
    inside the timing (the forty-second session's physics rows: 56k env-steps/s on an
    H200, where the same steps run at 90k)."""
    args = ("--quiet", "--json", "bench", "--physics-only", "--envs", "4", "--iters", "2")
    sets = ("--set", "ppo.rollout_steps=3", "--set", "ppo.num_minibatches=2")
    result = json.loads(cli(*args, *sets).stdout.strip().splitlines()[-1])
    assert result["task"] == "two_robot_pick_cube" and result["num_envs"] == 4
    assert result["steps_per_iteration"] == 4 * 3
    assert result["physics_programs_compiled"] == 1
    assert result["physics_env_steps_per_s"] > 0 and "ppo_env_steps_per_s" not in result
