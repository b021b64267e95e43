"""How often does Gaussian exploration of the gripper action grasp a cube between the pads?

  python bench/grasp_exploration.py [KP DAMPING FORCE_LIMIT]   (default: the scene's gains)

The scripted right arm (jax_kernels/envs/scripted.py) hovers with open fingers around a
Pick Cube cube at 64 yaws in [0, 45] deg; then, for 10 control steps with the arm held, the
gripper action is drawn from N(mean, std) as a PPO policy's would be. Prints, per (mean,
std), the fraction of envs in which both right pads touched the cube at some step.
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np

import mjx_scenes.panda as panda

if len(sys.argv) == 4:
    panda.GRIPPER_KP, panda.GRIPPER_DAMPING, panda.GRIPPER_FORCE_LIMIT = map(float, sys.argv[1:4])

from jax_kernels.envs import make_env  # noqa: E402  (the scene is built with the gains above)
from jax_kernels.envs.scripted import GRASP_PLAN, scripted_grasp  # noqa: E402

ENVS = 64
STEPS = 10


def main() -> None:
    env = make_env("two_robot_pick_cube", episode_length=1000)
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    states = []

    def recording_step(state, action):
        states.append(step(state, action))
        return states[-1]

    # The first two legs of the plan: above the cube, then down around it, fingers open.
    scripted_grasp(env, reset, recording_step, list(np.linspace(0.0, 45.0, ENVS)), plan=GRASP_PLAN[:2])
    hover = states[-1]
    grasping = jax.jit(jax.vmap(env.right_grasping))
    print(f"gripper kp {panda.GRIPPER_KP}, damping {panda.GRIPPER_DAMPING}, force limit {panda.GRIPPER_FORCE_LIMIT}")
    for mean in (1.0, 0.5, 0.0):
        # 1.0: ppo.gripper_init_log_std = 0; 0.6: PPO's initial std (log -0.5); 0.4: late in training.
        for std in (1.0, 0.6, 0.4):
            key = jax.random.PRNGKey(1)
            state, hit = hover, np.zeros(ENVS, bool)
            for _ in range(STEPS):
                key, k = jax.random.split(key)
                action = jnp.zeros((ENVS, 16)).at[:, 15].set(mean + std * jax.random.normal(k, (ENVS,)))
                state = step(state.replace(step_count=jnp.zeros(ENVS, jnp.int32)), action)
                hit |= np.asarray(grasping(state.data))
            print(f"gripper action mean {mean:+.1f} std {std:.1f}: grasped within {STEPS} steps in {hit.mean():.2f} of envs")


if __name__ == "__main__":
    main()
