"""Episode videos for `bigrasp-pipeline report --video N`.

`render_episode` loads a base-policy checkpoint into the trainer the config names
(`api.make_trainer`; its state's compile is the run's own, so the persistent compile
cache usually has it), resets `num_envs` fresh envs as the evaluation does (at the
randomisation the policy finished with) and runs one episode with the deterministic
policy (PPO: the mean; SAC and Bi-GRASP: tanh of the mean), rendering every step with
the task's third-person camera (`env.scene_camera`, ray cast in JAX). Stepping,
acting and rendering are one jitted `lax.scan`: a single new compile.

An env that finished keeps showing the state before its last step (the step's
auto-reset replaces the one it ended in); frames after every env finished are cut.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np

from jax_kernels.api import make_trainer
from jax_kernels.envs import batched_step
from jax_kernels.rma.policy import network_input

# The video's envs are drawn from their own key: never the same envs as an evaluation.
VIDEO_KEY = 0x51DE0


def render_episode(config_json: str, checkpoint_dir: str, num_envs: int, size: int) -> np.ndarray:
    """(T, N, size, size, 3) uint8 frames of one deterministic episode of `num_envs` envs."""
    num_envs, size = int(num_envs), int(size)
    if num_envs < 1 or size < 1:
        raise ValueError(f"need at least one env and a positive image size, got {num_envs} envs of {size} px")
    cfg = json.loads(config_json)
    trainer = make_trainer(config_json)
    trainer.load_checkpoint(checkpoint_dir)
    env = trainer.env
    actor = trainer.actor
    encoder = bool((cfg.get("encoder") or {}).get("enabled", False))
    squash = hasattr(trainer, "sac_cfg")  # SAC and Bi-GRASP: tanh-squashed Gaussian
    params = trainer.policy_params
    beta = env.rand.beta(trainer.global_env_steps)
    del trainer  # the replay buffer and optimiser states are not needed any more
    camera = env.scene_camera(size, size)
    v_step = batched_step(env)
    v_render = jax.vmap(lambda s: env.render_rgb(camera, s))

    def select(mask, a, b):
        return jax.tree.map(lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), a, b)

    def rollout(params, key, beta):
        state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), beta)

        def body(carry, _):
            state, shown, finished = carry
            shown = select(finished, shown, state)
            frame = v_render(shown)
            mean, _ = actor.apply(params, network_input(state, encoder))
            action = jnp.tanh(mean) if squash else mean
            nxt = v_step(state, action)
            return (nxt, shown, finished | nxt.done), (frame, finished)

        carry = (state, state, jnp.zeros(num_envs, bool))
        _, (frames, finished) = jax.lax.scan(body, carry, None, length=env.episode_length)
        return frames, finished

    key = jax.random.fold_in(jax.random.PRNGKey(int(cfg["run"]["seed"])), VIDEO_KEY)
    frames, finished = jax.device_get(jax.jit(rollout)(params, key, beta))
    all_done = np.flatnonzero(np.asarray(finished).all(axis=1))
    keep = int(all_done[0]) if all_done.size else len(frames)
    return np.asarray(frames[: max(keep, 1)], np.uint8)


def episode_frames(config_json: str, checkpoint_dir: str, num_envs: int, size: int) -> list[bytes]:
    """`render_episode` as one bytes object per frame (the (N, H, W, 3) array's bytes), for Rust."""
    frames = render_episode(config_json, checkpoint_dir, num_envs, size)
    return [np.ascontiguousarray(f).tobytes() for f in frames]
