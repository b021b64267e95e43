"""How much does a PPO policy's own exploration noise cost it? Success at scaled noise.

  python bench/action_noise.py RUN_DIR [--checkpoint best] [--envs 512] [--scales 0,0.25,0.5,1]

Loads a PPO checkpoint's policy (plain or bi-RMA base, which acts with the encoder's z from
the privileged vector) and rolls out one episode per env, at the randomisation stage the
checkpoint trained at, with actions `mean + scale * std * eps`: scale 0 is the deterministic
evaluation, 1 the policy's training noise. Prints one JSON line per scale: success_once,
success_at_end and the mean highest reward stage. A policy whose success collapses between
scale 0 and 1 sees its success reward rarely in training (docs/results.md, thirty-fifth
session: Lift YCB succeeded in 0.1% of training episodes and 44-68% of evaluation ones).
"""

from __future__ import annotations

import argparse
import json
import pathlib

import jax
import jax.numpy as jnp

from _checkpoint import load_base_trainer
from bigrasp import resolve_config
from jax_kernels.rma.policy import network_input


def make_noisy_rollout(trainer, num_envs: int):
    """`run(key, scale) -> (success_once, success_at_end, stage_reached)`: one episode per env
    with the policy's Gaussian noise scaled by `scale` (traced: one compile for every scale)."""
    env = trainer.env
    encoder = bool(trainer.cfg["encoder"]["enabled"])
    params = trainer.policy_params
    beta = jnp.asarray(env.rand.beta(trainer.global_env_steps), jnp.float32)

    def one_step(state, k, scale):
        mean, log_std = trainer.actor.apply(params, network_input(state, encoder))
        action = jnp.clip(mean + scale * jnp.exp(log_std) * jax.random.normal(k, mean.shape), -1.0, 1.0)
        nxt = env.step(state, action)
        return nxt, (nxt.success, nxt.stage)

    @jax.jit
    def run(key, scale):
        k_reset, k_steps = jax.random.split(key)
        states = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, num_envs), beta)

        def body(states, k):
            return jax.vmap(one_step, in_axes=(0, 0, None))(states, jax.random.split(k, num_envs), scale)

        _, (success, stage) = jax.lax.scan(body, states, jax.random.split(k_steps, env.episode_length))
        return success.any(axis=0).mean(), success[-1].mean(), stage.max(axis=0).mean()

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=pathlib.Path)
    parser.add_argument("--checkpoint", default="best")
    parser.add_argument("--envs", type=int, default=512)
    parser.add_argument("--scales", default="0,0.25,0.5,1", help="comma-separated noise scales")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    try:
        scales = [float(s) for s in args.scales.split(",")]
    except ValueError:
        raise SystemExit(f"--scales {args.scales!r}: expected comma-separated numbers, e.g. 0,0.5,1") from None
    algorithm = resolve_config(args.run_dir / "config.toml")["train"]["algorithm"]
    if algorithm != "ppo":
        raise SystemExit(f"{args.run_dir}: a {algorithm} run; this diagnostic reads PPO policies")
    _, trainer = load_base_trainer(args.run_dir, args.checkpoint)
    run = make_noisy_rollout(trainer, args.envs)
    for i, scale in enumerate(scales):
        once, at_end, stage = jax.device_get(run(jax.random.PRNGKey(args.seed + i), jnp.float32(scale)))
        line = dict(
            run_dir=str(args.run_dir),
            checkpoint=args.checkpoint,
            global_env_steps=trainer.global_env_steps,
            num_envs=args.envs,
            device=jax.devices()[0].device_kind,
            noise_scale=scale,
            success_once=float(once),
            success_at_end=float(at_end),
            stage_reached=float(stage),
        )
        print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
