"""Domain randomisation (report Algorithm 1 and Table 1), configured from `[randomization]`.

Every range ramps linearly from its default to [low, high] as the ramp factor
beta goes from 0 to 1; beta = clip((step - start) / (end - start), 0, 1) of the
global env step (so it is exactly 0 until `start_step`, not start / end as in
the earlier reference code). The trainer writes beta into every env's state
once per iteration; an env uses it at its next reset and, for the disturbance,
at every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp


@dataclass(frozen=True)
class Randomization:
    enabled: bool = False
    start_step: int = 0
    end_step: int = 10_000_000
    scale: tuple = (0.7, 1.2)
    density: tuple = (0.5, 5.0)
    friction: tuple = (0.5, 1.1)
    # Maximum external force on a grasped object, in multiples of its weight-free mass (N/kg).
    disturbance_force: float = 2.0
    disturbance_decay: float = 0.8
    disturbance_probability: float = 0.1
    joint_noise: float = 0.005
    object_noise: float = 0.005

    @classmethod
    def from_config(cls, cfg: dict | None) -> "Randomization":
        if not cfg:
            return cls()
        cfg = dict(cfg)
        for k in ("scale", "density", "friction"):
            if k in cfg:
                cfg[k] = tuple(cfg[k])
        return cls(**cfg)

    def beta(self, global_step) -> jax.Array:
        """Ramp factor at `global_step` env steps (0 when disabled)."""
        span = max(self.end_step - self.start_step, 1)
        beta = jnp.clip((jnp.asarray(global_step, jnp.float32) - self.start_step) / span, 0.0, 1.0)
        return jnp.where(self.enabled, beta, 0.0)


def sample_obs_noise(key, beta, size: int, scale: float) -> jax.Array:
    """Per-episode uniform noise in +-beta * scale (Table 1's ramp from 0)."""
    return beta * scale * jax.random.uniform(key, (size,), minval=-1.0, maxval=1.0)


def disturbance_step(key, force, beta, mass, active, rand: Randomization) -> jax.Array:
    """FACTS section 5: decay the previous force; with probability p push in a new direction.

    The new force is mass x U(0, beta x max); it applies only while `active` (grasped).
    """
    k_new, k_dir, k_mag = jax.random.split(key, 3)
    force = force * rand.disturbance_decay
    direction = jax.random.normal(k_dir, (3,))
    direction = direction / (jnp.linalg.norm(direction) + 1e-8)
    magnitude = mass * jax.random.uniform(k_mag, (), minval=0.0, maxval=1.0) * beta * rand.disturbance_force
    new = jax.random.uniform(k_new, ()) < rand.disturbance_probability
    force = jnp.where(new, direction * magnitude, force)
    return jnp.where(active, force, jnp.zeros(3))
