"""Trajectory export (`bigrasp-pipeline export --what trajectories`): a checkpoint's
deterministic policy rolled out on fresh envs, handed to Rust a chunk of steps at a time.

`TrajectoryExport(request_json)` loads the checkpoint into the trainer of its phase:
`api.make_trainer` for base and pretraining checkpoints (PPO: the mean action; SAC and
Bi-GRASP: tanh of the mean, as their evaluations act), `api.AdaptTrainer` for adapter
checkpoints (the deployment: the frozen policy acts on the adapter's z_hat, refreshed
every step; no privileged input reaches it) and `api.FinetuneTrainer` for fine-tuning
checkpoints (the same deployment with the fine-tuned policy). It resets `num_envs` envs with the keys
`jax.random.split(jax.random.PRNGKey(seed), num_envs)` at the randomisation ramp factor
the policy's evaluations use, and iterating over it runs one jitted `lax.scan` of
`chunk_steps` env steps per chunk (compiled once and called again and again; the last
chunk is cut to the steps asked). Each chunk is a dict of numpy arrays, one row per
(step, env), rows ordered by step, then env:

  env, t, episode        int64 (the env's finished episodes before this step)
  observation, action    (rows, size) float32: what the policy saw at t, what it did
                         (before the env clips it to [-1, 1])
  reward, done, success  of the step (success: of the state it reached, before any
                         auto-reset; an env auto-resets inside the step, as in training)
  object_id, category_id the episode's YCB object (tasks that draw objects only)
  randomized_parameters  (rows, P) float32: the episode's physical parameters, named
                         in `info["randomized_parameters"]`
  depth                  (rows, 2 * D * D) float32 wrist depth images at t (`depth`)
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np

from jax_kernels.api import AdaptTrainer, FinetuneTrainer, make_trainer
from jax_kernels.envs import batched_step
from jax_kernels.rma.policy import network_input

# Rows per chunk when the request leaves `chunk_steps` at 0 (a chunk of depth rows is
# 8 KB a row at D = 32, hence fewer).
CHUNK_ROWS = 65_536
CHUNK_ROWS_DEPTH = 4_096
# Episode parameters of tasks without an object draw, in this order when present.
_TASK_PARAMETERS = ("mass", "density", "friction")


def randomized_parameters(task, num_envs: int) -> tuple[list[str], callable]:
    """(names, fn(batched task) -> (N, P) float32) of an episode's physical parameters.

    YCB tasks: the object's scale, density factor and friction; Push Box: box mass (kg),
    density and friction factor; Stack Cube: density_a, density_b, friction_a,
    friction_b (cubes A and B); Pick Cube: none. `task`: `num_envs` envs' tasks (leading axis).
    """
    if getattr(task, "obj", None) is not None:
        names = ["scale", "density", "friction"]
        return names, lambda t: jnp.stack([t.obj.scale, t.obj.density, t.obj.friction], axis=-1).astype(jnp.float32)
    fields, names = [], []
    for field in _TASK_PARAMETERS:
        x = getattr(task, field, None)
        if x is None:
            continue
        fields.append(field)
        if x.ndim == 1:
            names.append(field)
        else:
            names += [f"{field}_{chr(ord('a') + i)}" for i in range(int(np.prod(x.shape[1:])))]

    def values(t):
        parts = [jnp.reshape(getattr(t, f), (num_envs, -1)) for f in fields]
        return jnp.concatenate(parts, axis=-1).astype(jnp.float32) if parts else jnp.zeros((num_envs, 0), jnp.float32)

    return names, values


def _base_policy(trainer, cfg: dict):
    actor = trainer.actor
    encoder = bool((cfg.get("encoder") or {}).get("enabled", False))
    squash = hasattr(trainer, "sac_cfg")  # SAC and Bi-GRASP: tanh-squashed Gaussian

    def act(params, state):
        mean, _ = actor.apply(params, network_input(state, encoder))
        return jnp.tanh(mean) if squash else mean

    return act


def _deployed_policy(trainer):
    actor, adapter = trainer.actor, trainer.adapter
    use_depth = trainer.adapt_cfg.use_depth

    def act(params, state):
        adapter_vars, policy_params = params
        z_hat = adapter.apply(adapter_vars, state.history, state.depth if use_depth else None)
        return actor.apply(policy_params, state.obs, z_hat, method=actor.deterministic_action)

    return act


class TrajectoryExport:
    """Iterable of row chunks (dicts of numpy arrays); `info` describes them."""

    def __init__(self, request_json: str):
        req = json.loads(request_json)
        cfg = req["config"]
        config_json = json.dumps(cfg)
        phase = req["phase"]
        if phase in ("adaptation", "finetune"):
            if phase == "adaptation":
                trainer = AdaptTrainer(config_json, req["base_checkpoint"])
            else:
                trainer = FinetuneTrainer(config_json, req["base_checkpoint"], req["adapter_checkpoint"])
            trainer.load_checkpoint(req["checkpoint"])
            act = _deployed_policy(trainer)
            policy = trainer.state.policy_params if phase == "adaptation" else trainer.state.actor_params
            self.params = (trainer.state.adapter_vars, policy)
            beta = trainer.env.rand.beta(trainer.base_env_steps)
        else:
            trainer = make_trainer(config_json)
            trainer.load_checkpoint(req["checkpoint"])
            act = _base_policy(trainer, cfg)
            self.params = trainer.policy_params
            beta = trainer.env.rand.beta(trainer.global_env_steps)
        env = self.env = trainer.env
        del trainer  # replay buffer, optimisers and training env states are not needed
        n = self.num_envs = int(req["num_envs"])
        self.steps = int(req.get("steps") or 0) or env.episode_length
        depth = bool(req.get("depth"))
        if n < 1:
            raise ValueError(f"num_envs must be at least 1, got {n}")
        if depth and getattr(env, "depth", None) is None:
            raise ValueError(f"task {env.spec.name} renders no depth images (task.depth_cameras = false)")
        k = int(req.get("chunk_steps") or 0) or max(1, (CHUNK_ROWS_DEPTH if depth else CHUNK_ROWS) // n)
        self.chunk_steps = k = min(k, self.steps)
        self.beta = beta
        self.keys = jax.random.split(jax.random.PRNGKey(int(req.get("seed", 0))), n)
        self._reset = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
        probe = jax.eval_shape(self._reset, self.keys, beta)
        names, rand_values = randomized_parameters(probe.task, n)
        has_ids = getattr(probe.task, "obj", None) is not None
        v_step = batched_step(env)

        def chunk(state, params):
            def one(s, _):
                action = act(params, s)
                nxt = v_step(s, action)
                row = dict(
                    observation=s.obs.astype(jnp.float32),
                    action=action.astype(jnp.float32),
                    reward=nxt.reward.astype(jnp.float32),
                    done=nxt.done,
                    success=nxt.success,
                    randomized_parameters=rand_values(s.task),
                )
                if has_ids:
                    row["object_id"] = s.task.obj.object_id
                    row["category_id"] = s.task.obj.category_id
                if depth:
                    row["depth"] = s.depth.reshape(n, -1).astype(jnp.float32)
                return nxt, row

            return jax.lax.scan(one, state, None, length=k)

        self._chunk = jax.jit(chunk, donate_argnums=0)
        self.info = dict(
            task=env.spec.name,
            phase=phase,
            num_envs=n,
            steps=self.steps,
            chunk_steps=k,
            observation_size=env.spec.observation_size,
            action_size=env.spec.action_size,
            randomized_parameters=names,
            object_ids=has_ids,
            rand_beta=float(beta),
            depth_shape=list(probe.depth.shape[1:]) if depth else None,
        )

    def __iter__(self):
        n, k = self.num_envs, self.chunk_steps
        state = self._reset(self.keys, self.beta)
        # The reset of uncommitted keys is uncommitted, a chunk's output placed like the
        # parameters: placed so from the start, every chunk is one compiled program.
        leaf = jax.tree.leaves(self.params)[0]
        if getattr(leaf, "committed", False):
            state = jax.device_put(state, leaf.sharding)
        episode = np.zeros(n, np.int64)
        t = 0
        while t < self.steps:
            state, rows = self._chunk(state, self.params)
            rows = jax.device_get(rows)
            m = min(k, self.steps - t)
            done = np.asarray(rows["done"][:m], bool)
            before = episode[None, :] + np.cumsum(done, axis=0) - done
            episode += done.sum(axis=0)
            out = dict(
                env=np.tile(np.arange(n, dtype=np.int64), m),
                t=np.repeat(np.arange(t, t + m, dtype=np.int64), n),
                episode=before.reshape(-1).astype(np.int64),
            )
            for name, x in rows.items():
                x = np.asarray(x[:m])
                out[name] = np.ascontiguousarray(x.reshape((m * n,) + x.shape[2:]))
            t += m
            yield out
