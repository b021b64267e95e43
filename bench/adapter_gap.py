"""Where does an RMA adapter's deployment lose to the base policy? From a finished run's base
(`best`) and adapter (`adapter_best`) checkpoints, roll the same envs out three ways, one
deterministic episode each, at the randomisation the base policy finished with:

  - `privileged`: the base policy on the encoder's z = mu(e, s), as `base_success_*`;
  - `adapter`: on the adapter's z_hat, every step, as the deployment evaluation;
  - `privileged_first_K`: z for the first K episode steps, z_hat after (the adapter's
    50-step history is mostly the reset's zero padding early in an episode: does the gap
    come from those steps?).

  python bench/adapter_gap.py RUN_DIR [--envs 512] [--first 4 8] [--platform cpu|gpu]

Prints one JSON line: per variant success_once and success_at_end; per episode step, the
adapter's squared error ||z_hat - z||^2 (mean over envs, along the adapter rollout) and
the share of envs in the success state in each rollout.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

from bigrasp import resolve_config
from jax_kernels.runtime import configure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=pathlib.Path)
    parser.add_argument("--envs", type=int, default=512)
    parser.add_argument("--first", type=int, nargs="*", default=[4, 8])
    parser.add_argument("--platform", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    configure(args.platform)

    import jax
    import jax.numpy as jnp

    from jax_kernels.api import AdaptTrainer
    from jax_kernels.envs import batched_step

    # Resolved as `run` resolves it: an older run directory's config lacks newer keys.
    # `task.num_envs` stays: the checkpoints' shapes follow it.
    cfg = resolve_config(args.run_dir / "config.toml")
    ckpt = args.run_dir / "checkpoints"
    for name in ("best", "adapter_best"):
        if not (ckpt / name / "manifest.json").is_file():
            raise SystemExit(f"{ckpt / name}: no checkpoint there (a finished RMA or Bi-GRASP run has both)")
    trainer = AdaptTrainer(json.dumps(cfg), str(ckpt / "best"))
    trainer.load_checkpoint(str(ckpt / "adapter_best"))
    env, actor = trainer.env, trainer.actor
    adapter_vars = jax.device_get(trainer.state.adapter_vars)
    policy = jax.device_get(trainer.state.policy_params)
    beta = float(env.rand.beta(trainer.base_env_steps))
    use_depth = trainer.adapt_cfg.use_depth
    v_step = batched_step(env)
    n, horizon = args.envs, env.episode_length

    def predict(state):
        return trainer.adapter.apply(adapter_vars, state.history, state.depth if use_depth else None)

    @jax.jit
    def rollout(key, privileged_steps):
        """privileged_steps: episode steps acted on z before z_hat (horizon: all, 0: none)."""
        keys, betas = jax.random.split(key, n), jnp.full(n, beta, jnp.float32)
        state = jax.vmap(env.reset)(keys, betas)

        def one(carry, t):
            state, done, once, at_end = carry
            z = actor.apply(policy, state.privileged, method=actor.encode)
            z_hat = predict(state)
            use = jnp.where(t < privileged_steps, z, z_hat)
            nxt = v_step(state, actor.apply(policy, state.obs, use, method=actor.deterministic_action))
            first_done = nxt.done & ~done
            once = jnp.where(first_done, nxt.success_once, once)
            at_end = jnp.where(first_done, nxt.success, at_end)
            err = jnp.sum((z_hat - z) ** 2, axis=-1).mean()
            return (nxt, done | nxt.done, once, at_end), (err, nxt.success.mean())

        zeros = jnp.zeros(n, bool)
        (_, _, once, at_end), (err, success) = jax.lax.scan(one, (state, zeros, zeros, zeros), jnp.arange(horizon))
        return once.mean(), at_end.mean(), err, success

    key = jax.random.PRNGKey(args.seed)
    variants = {"privileged": horizon, "adapter": 0, **{f"privileged_first_{k}": k for k in args.first}}
    line = dict(run_dir=str(args.run_dir), task=env.spec.name, num_envs=n, rand_beta=beta, device=jax.devices()[0].device_kind)
    for name, steps in variants.items():
        once, at_end, err, success = jax.device_get(rollout(key, jnp.int32(steps)))
        line[name] = dict(success_once=float(once), success_at_end=float(at_end), success_by_step=np.round(success, 3).tolist())
        if name == "adapter":
            line["adapter_z_error_by_step"] = np.round(err, 4).tolist()
    print(json.dumps(line))


if __name__ == "__main__":
    main()
