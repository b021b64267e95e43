"""Does `bench --physics-only` slow down as its random actions drive the arms around?

  python bench/physics_drift.py [--task two_robot_pick_cube] [--envs 128] [--iters 6]
                                [--platform cpu|gpu] [--rand-beta B]

`bench`'s physics part steps every env with uniform random actions in [-1, 1], a random
walk from the start pose (with auto-reset every episode); PPO's first policies act with
N(0, 0.61) noise (log-std -0.5), clipped. MJX's Newton solver stops when it converges or
after `opt.iterations`, and a vmapped solve runs until its slowest env stops, so if one
distribution reached contact-heavy poses more often, the whole batch would pay for it.
In the forty-second session `bench` timed physics below the full training loop on an
H200, and this compares the two distributions. For each action distribution this prints one
JSON line per iteration of `ppo.rollout_steps` (50) control steps: the wall time and the
mean number of active contacts (distance < 0). (MJX does not write its solver's iteration
count back into `Data`, so that count cannot be read here.) Run it alone on the machine:
the wall times are the measurement. `--rand-beta B` turns domain randomisation on and
resets every env at ramp factor B.

The answer (forty-third session, H200, 4,096 envs): no. Uniform actions ran 2.25-2.29 s
per iteration (90.6k env-steps/s), PPO-like ones 2.27-2.39 s. `bench`'s physics rows
were low because its first timed call compiled a second program (fixed; `bench` now
reports `physics_programs_compiled`).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

STEPS_PER_ITERATION = 50
POLICY_START_STD = 0.61  # exp(-0.5): PPO's initial action std (FACTS section 5)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="two_robot_pick_cube")
    parser.add_argument("--envs", type=int, default=128)
    parser.add_argument("--iters", type=int, default=6, help="iterations of 50 control steps")
    parser.add_argument("--platform", default="cpu", choices=["cpu", "gpu"])
    parser.add_argument("--order", default="uniform,policy_start", help="action distributions, in turn")
    parser.add_argument(
        "--rand-beta",
        type=float,
        default=None,
        help="with domain randomisation on, at this ramp factor (0: defaults, 1: full ranges); off when not given",
    )
    args = parser.parse_args()

    from jax_kernels.runtime import configure

    configure(args.platform)
    import jax
    import jax.numpy as jnp

    from jax_kernels.envs import batched_reset, batched_step, make_env

    if args.rand_beta is None:
        env, beta = make_env(args.task), 0.0
    else:
        # A ramp from step 0 to 1, so that beta is exactly the factor passed to every reset.
        env = make_env(args.task, randomization=dict(enabled=True, start_step=0, end_step=1))
        beta = args.rand_beta
    n, size = args.envs, env.spec.action_size
    step = batched_step(env)
    samplers = {
        "uniform": lambda k: jax.random.uniform(k, (n, size), minval=-1.0, maxval=1.0),
        "policy_start": lambda k: jnp.clip(POLICY_START_STD * jax.random.normal(k, (n, size)), -1.0, 1.0),
    }

    def iteration(sample):
        def run(state, key):
            def body(s, k):
                s = step(s, sample(k))
                dist = s.data.contact.dist
                active = jnp.sum(dist < 0, axis=-1) if dist.size else jnp.zeros(n)
                return s, active

            state, active = jax.lax.scan(body, state, jax.random.split(key, STEPS_PER_ITERATION))
            return state, dict(active_contacts=jnp.mean(active))

        return jax.jit(run, donate_argnums=0)

    start = jax.jit(batched_reset(env))
    for name in args.order.split(","):
        sample = samplers[name]
        run = iteration(sample)
        state = start(jax.random.split(jax.random.PRNGKey(0), n), jnp.full(n, beta))
        jax.block_until_ready(run(state, jax.random.PRNGKey(99)))  # compile (donates its copy)
        state = start(jax.random.split(jax.random.PRNGKey(0), n), jnp.full(n, beta))
        for i in range(args.iters):
            t0 = time.perf_counter()
            state, stats = run(state, jax.random.PRNGKey(i))
            stats = jax.device_get(stats)
            seconds = time.perf_counter() - t0
            row = dict(task=args.task, envs=n, actions=name, rand_beta=args.rand_beta, iteration=i, seconds=seconds)
            row.update({k: float(np.asarray(v)) for k, v in stats.items()})
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
