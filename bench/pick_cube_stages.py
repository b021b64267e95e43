"""Where does a Pick Cube (or Pick YCB) PPO policy get stuck? Stage occupancy of a checkpoint's rollouts.

  python bench/pick_cube_stages.py RUN_DIR [--checkpoint best|latest] [--envs 512] [--sample]
                                    [--close-in-grasp-box] [--squeeze-when-grasped] [--lift-when-grasped]
                                    [--pushed-starts | --reach-starts | --pregrasp-starts | --held-starts]

Loads the checkpoint into the trainer of the run's config and rolls out one episode per
env (the mean action, or with --sample the policy's Gaussian), at the run's randomisation
stage. Prints one JSON line:
  - `stage_fraction`: share of env steps in each reward stage 1..6 (pick_cube_reward);
  - `reached_stage`: share of episodes that reached each stage at least once;
  - in stage 2 (cube pushed across, no grasp), the means of the right TCP's distance to
    the cube and height above it, the right pad-centre gap, the right gripper action (+1 opens)
    and the share of steps with one or both right pads touching the cube.
`stage34_grip_action` is the mean gripper action while the cube is grasped (stages 3-4);
`stage4_goal_distance_m_10_50_90` the cube's distance to the goal in stage 4 (grasped, within
0.25 m; placing asks for 0.025 m) and `grasped_closest_goal_distance_m_10_50_90` the closest
each episode's grasped cube came to it, `grasped_cube_minus_goal_m_median_xyz` where the held
cube is against the goal per axis and `grasped_closest_goal_distance_m_median_by_goal_z` that
closest approach by the goal's height;
`grasp_losses_per_episode` counts steps from a grasped stage back to stage 1-2, and
`grasp_losses_with_open_command` the share of those whose gripper action the step before
was an opening one (> 0): a policy that lets go, against one whose grasp slips.
`stage34_min_pad_force_n_10_50_90` gives the weaker right pad's normal force on the cube in
those steps, `stage34_pad_force_below_half_newton` the share under ManiSkill's 0.5 N: the
grasp flag asks only for both pads within 5 mm of the cube.
`episode_max_cube_speed_10_50_90` gives the fastest the cube moved in each episode (m/s), with
the step and the stage where it did, and `final_cube_y_10_50_90` where the cube ended up.
A policy that hovers with open fingers next to the cube shows stage 2 near 1, a small
distance, a gap near the open 0.08 and few pad contacts. The quantiles add `opening`, the
finger opening the reward reads (pad-centre gap minus both 8 mm pad radii), and
`grip_mean` / `grip_std`, the policy's own gripper mean before the [-1, 1] clip and its std: a
mean far above 1 means the policy's noise almost never closes the hand.
--close-in-grasp-box is a counterfactual: the gripper action is overridden to -1 (close)
whenever the right TCP is inside the grasp-shaping box around the cube (`in_grasp_box`),
the arm still follows the policy. It tells whether the policy's posture is one closing away
from a grasp (stage 3 reached) or would need a different approach.
--squeeze-when-grasped is a counterfactual too: the gripper action is overridden to -1 (fully
closed) on every step where the grasp flag is set, so it tells whether the carry fails for want
of squeeze. The `grasp_losses_*` figures describe the step after each loss: the share with the
cube on the table or touching the left arm's pads or hand (nothing else collides with it), its
height and speed; `stage34_*_speed_10_50_90` the right arm's joint speed (rad/s) and the cube's
speed while grasped.
--lift-when-grasped is a third counterfactual: on every step where the right hand holds the
object (stage 3-4), the right arm's joint actions are replaced by the damped least-squares
joint delta that raises its TCP by LIFT_PER_STEP straight up, the gripper shut (-1); the left
arm and the steps before the grasp follow the policy. `lift_*` then tells whether the grasp the
policy made can lift the object at all: per episode with a grasp, how far the object and the
TCP rose from the first grasped step to the highest point of the object while still grasped
(`lift_object_rise_m_10_50_90`, `lift_tcp_rise_m_10_50_90`), the share whose object rose at
least 5 cm, the share still grasped at the end, and the rise by object and by density factor
(Pick YCB draws both per env). A policy that drags its object at table height although the grasp
lifts it lacks the lift in its behaviour; one whose grasp slips out under a lift meets physics.
--pregrasp-starts starts every episode where the pre-grasp curriculum (`task.pregrasp_start_fraction`)
starts its share of training episodes: the open right hand around the pushed cube, so that
closing alone reaches the grasp stage. It tells whether the policy closes there.
--pushed-starts starts every episode where the pushed curriculum (`task.pushed_start_fraction`)
does: the cube at rest across the midline, both arms at home. It tells whether the policy
grasps once the push is done.
--reach-starts starts every episode where the reach curriculum (`task.reach_start_fraction`)
does: the pushed cube at rest and the open right hand partway from home to a pre-grasp pose.
It tells whether the policy reaches the grasp from a given distance.
--held-starts starts every episode where the held curriculum (`task.held_start_fraction`)
does: the cube lifted in the closed right hand. It tells what the policy does with a cube
already in the air.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from _checkpoint import load_base_trainer
from jax_kernels.api import _make_task
from jax_kernels.envs.pick_cube import in_grasp_box
from jax_kernels.envs.two_panda import ACTION_PER_ARM, JOINT_DELTA, contact_impulse, contact_touching
from jax_kernels.rma.policy import network_input

STAGES = 6
# The TCP's rise per control step under --lift-when-grasped (m): the arm's joint PD moves
# about a third of a commanded delta per step, so this asks for well under the 0.1 rad cap.
LIFT_PER_STEP = 0.02


def rollout_stats(
    trainer,
    num_envs: int,
    sample: bool,
    key,
    close_in_grasp_box: bool = False,
    env=None,
    squeeze_when_grasped: bool = False,
    lift_when_grasped: bool = False,
) -> dict:
    env = trainer.env if env is None else env
    if env.spec.name not in ("two_robot_pick_cube", "two_robot_pick_ycb"):
        raise SystemExit(f"this diagnostic is for two_robot_pick_cube and two_robot_pick_ycb, the run's task is {env.spec.name}")
    encoder = bool(trainer.cfg["encoder"]["enabled"])
    params = trainer.policy_params
    beta = jnp.asarray(env.rand.beta(trainer.global_env_steps), jnp.float32)
    pads = env.right.pad_geoms
    table = env.model.geom_id("table")
    left_geoms = jnp.asarray([*env.left.pad_geoms, env.left.hand_geom])
    right_arm_qvel = env.right.qvel[:7]
    obj_qvel = env.cube_qvel if hasattr(env, "cube_qvel") else env.model.free_joint_qvel("object")
    right_dofs = jnp.asarray(env.right.qvel[:7])
    right_tcp_body = int(env.model.mj_model.site_bodyid[env.right.tcp_site])

    def lift_action(state):
        """The right arm's joint actions that raise its TCP by LIFT_PER_STEP (damped least squares)."""
        data = state.data
        jacp, _ = mjx.jac(env.mjx_model_for(state.task), data, data.site_xpos[env.right.tcp_site], right_tcp_body)
        jac = jacp[right_dofs].T  # (3, 7)
        rise = jnp.array([0.0, 0.0, LIFT_PER_STEP])
        dq = jac.T @ jnp.linalg.solve(jac @ jac.T + 1e-4 * jnp.eye(3), rise)
        return jnp.clip(dq / JOINT_DELTA, -1.0, 1.0)

    def one_step(state, k):
        mean, log_std = trainer.actor.apply(params, network_input(state, encoder))
        action = mean + (jnp.exp(log_std) * jax.random.normal(k, mean.shape) if sample else 0.0)
        action = jnp.clip(action, -1.0, 1.0)
        data = state.data
        _, stage, _ = env.reward(data, state.task)
        cube = data.qpos[env.cube_qpos : env.cube_qpos + 3]
        tcp = data.site_xpos[env.right.tcp_site]
        in_box = in_grasp_box(cube - tcp)
        if close_in_grasp_box:
            action = action.at[-1].set(jnp.where(in_box, -1.0, action[-1]))
        if squeeze_when_grasped:
            action = action.at[-1].set(jnp.where(env.right_grasping(data), -1.0, action[-1]))
        if lift_when_grasped:
            held = (stage == 3) | (stage == 4)
            lifted = action.at[ACTION_PER_ARM : ACTION_PER_ARM + 7].set(lift_action(state)).at[-1].set(-1.0)
            action = jnp.where(held, lifted, action)
        pad_pos = data.geom_xpos[pads]
        # Pick YCB draws its object's geom per env; Pick Cube has the one cube.
        obj_geom = state.task.obj.active_geom if hasattr(state.task, "obj") else env.cube_geom
        touching = [contact_touching(data, int(p), obj_geom) for p in pads]
        # Normal force (N) of each right pad on the cube in the last physics step; the
        # grasp flag only asks for both pads within 5 mm.
        pad_force = [contact_impulse(data, int(p), obj_geom, 1.0) for p in pads]
        quat = data.qpos[env.cube_qpos + 3 : env.cube_qpos + 7]
        cube_yaw = jnp.arctan2(2 * (quat[0] * quat[3] + quat[1] * quat[2]), 1 - 2 * (quat[2] ** 2 + quat[3] ** 2))
        closing = pad_pos[1] - pad_pos[0]
        pad_yaw = jnp.arctan2(closing[1], closing[0])
        # Angle between the closing axis and the nearest cube face normal, in [0, 45] deg.
        misalign = jnp.abs(jnp.mod(pad_yaw - cube_yaw + jnp.pi / 4, jnp.pi / 2) - jnp.pi / 4)
        facts = dict(
            stage=stage,
            tcp_distance=jnp.linalg.norm(cube - tcp),
            tcp_xy_distance=jnp.linalg.norm((cube - tcp)[:2]),
            left_tcp_distance=jnp.linalg.norm(cube - data.site_xpos[env.left.tcp_site]),
            cube_y=cube[1],
            cube_z=cube[2],
            cube_speed=jnp.linalg.norm(data.qvel[obj_qvel : obj_qvel + 3]),
            goal_distance=jnp.linalg.norm(state.task.goal - cube),
            cube_minus_goal=cube - state.task.goal,
            goal_z=state.task.goal[2],
            yaw_misalign_deg=jnp.degrees(misalign),
            closing_axis_tilt_deg=jnp.degrees(jnp.arcsin(jnp.clip(jnp.abs(closing[2]) / (jnp.linalg.norm(closing) + 1e-9), 0, 1))),
            tcp_height=tcp[2] - cube[2],
            gap=jnp.linalg.norm(pad_pos[0] - pad_pos[1]),
            opening=env.finger_opening(data, env.right),
            grip_action=action[-1],
            grip_mean=mean[-1],
            grip_std=jnp.exp(log_std[-1]),
            in_grasp_box=in_box,
            pads_touching=touching[0].astype(jnp.int32) + touching[1].astype(jnp.int32),
            min_pad_force=jnp.minimum(pad_force[0], pad_force[1]),
            cube_on_table=contact_touching(data, obj_geom, table),
            cube_touching_left=contact_touching(data, obj_geom, left_geoms),
            right_arm_speed=jnp.linalg.norm(data.qvel[right_arm_qvel]),
            tcp_z=tcp[2],
            object_id=state.task.obj.object_id if hasattr(state.task, "obj") else jnp.int32(-1),
            density=state.task.obj.density if hasattr(state.task, "obj") else jnp.float32(1.0),
        )
        return env.step(state, action), facts

    @jax.jit
    def run(key):
        k_reset, k_steps = jax.random.split(key)
        states = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, num_envs), beta)

        def body(states, k):
            return jax.vmap(one_step)(states, jax.random.split(k, num_envs))

        _, facts = jax.lax.scan(body, states, jax.random.split(k_steps, env.episode_length))
        return facts  # each [T, N]

    f = jax.device_get(run(key))
    stage = np.asarray(f["stage"])
    in2 = stage == 2
    speed = np.asarray(f["cube_speed"])
    fastest = speed.argmax(axis=0)
    stage_at_fastest = stage[fastest, np.arange(num_envs)]
    mean2 = lambda x: float(np.asarray(x)[in2].mean()) if in2.any() else float("nan")  # noqa: E731

    # Grasp losses: a step in stage 3-4 (grasped) followed by one in stage 1-2. Whether the
    # gripper was commanded open (action > 0) on the step before tells an opening from a slip.
    grasped = (stage == 3) | (stage == 4)
    held_once = grasped.any(axis=0)
    closest = np.where(grasped, np.asarray(f["goal_distance"]), np.inf).min(axis=0)
    minus_goal = np.asarray(f["cube_minus_goal"])
    goal_z = np.asarray(f["goal_z"])[0]
    lost = grasped[:-1] & (stage[1:] <= 2)
    grip = np.asarray(f["grip_action"])
    grasped_force = np.asarray(f["min_pad_force"])[grasped]
    # The step after each loss: what the cube touches there (only the pads, hands and table
    # collide with it), how high and fast it is.
    after = np.zeros_like(grasped)
    after[1:] = lost
    at_loss = lambda k: np.asarray(f[k])[after]  # noqa: E731
    lift = lift_stats(f, grasped) if lift_when_grasped else {}
    return dict(
        num_envs=num_envs,
        sampled_actions=sample,
        lift_when_grasped=lift_when_grasped,
        **lift,
        stage34_grip_action=float(grip[grasped].mean()) if grasped.any() else float("nan"),
        grasp_losses_per_episode=float(lost.sum() / num_envs),
        # The weaker pad's normal force while the flag says grasped: ManiSkill's is_grasping
        # asks for at least 0.5 N on each finger.
        stage34_min_pad_force_n_10_50_90=quantiles(grasped_force),
        stage34_pad_force_below_half_newton=float((grasped_force < 0.5).mean()) if grasped_force.size else float("nan"),
        grasp_losses_with_open_command=float((grip[:-1][lost] > 0).mean()) if lost.any() else float("nan"),
        grasp_losses_cube_on_table=float(at_loss("cube_on_table").mean()) if lost.any() else float("nan"),
        grasp_losses_cube_touching_left_arm=float(at_loss("cube_touching_left").mean()) if lost.any() else float("nan"),
        grasp_losses_cube_z_10_50_90=quantiles(at_loss("cube_z")),
        grasp_losses_cube_speed_10_50_90=quantiles(at_loss("cube_speed")),
        stage34_right_arm_joint_speed_10_50_90=quantiles(np.asarray(f["right_arm_speed"])[grasped]),
        stage34_cube_speed_10_50_90=quantiles(speed[grasped]),
        # How far from the goal a held object is: placing asks for 0.025 m, stage 4 for 0.25.
        stage4_goal_distance_m_10_50_90=quantiles(np.asarray(f["goal_distance"])[stage == 4]),
        # Per episode, the closest the object came to the goal while grasped.
        grasped_closest_goal_distance_m_10_50_90=quantiles(closest[held_once]),
        # Where a held object is against the goal, per axis (a carry that does not lift
        # shows a negative z), and the closest approach by the goal's height.
        grasped_cube_minus_goal_m_median_xyz=[float(x) for x in np.median(minus_goal[grasped], axis=0)] if grasped.any() else [],
        grasped_closest_goal_distance_m_median_by_goal_z={
            f"{lo:.1f}-{hi:.1f}": dict(episodes=int(m.sum()), median=float(np.median(closest[m])))
            for lo, hi in ((0.0, 0.1), (0.1, 0.2), (0.2, 0.3), (0.3, 1.0))
            for m in [held_once & (goal_z >= lo) & (goal_z < hi)]
            if m.any()
        },
        close_in_grasp_box=close_in_grasp_box,
        squeeze_when_grasped=squeeze_when_grasped,
        stage2_in_grasp_box=mean2(f["in_grasp_box"]),
        stage_fraction=[float((stage == s).mean()) for s in range(1, STAGES + 1)],
        reached_stage=[float((stage >= s).any(axis=0).mean()) for s in range(1, STAGES + 1)],
        stage2_tcp_distance_m=mean2(f["tcp_distance"]),
        stage2_tcp_height_above_cube_m=mean2(f["tcp_height"]),
        stage2_pad_gap_m=mean2(f["gap"]),
        stage2_grip_action=mean2(f["grip_action"]),
        stage2_one_pad_touching=mean2(np.asarray(f["pads_touching"]) == 1),
        stage2_both_pads_touching=mean2(np.asarray(f["pads_touching"]) == 2),
        # The fastest the cube moved in each episode: a cube squeezed out of closing pads or
        # struck by a finger leaves at metres per second, a pushed one at centimetres.
        episode_max_cube_speed_10_50_90=quantiles(speed.max(axis=0)),
        # When (step) and in which stage that happened: a left-arm strike in stage 1 early on,
        # or the right arm's approach in stage 2.
        episode_max_cube_speed_step_10_50_90=quantiles(fastest),
        episode_max_cube_speed_stage_share=[
            float(x) for x in np.bincount(stage_at_fastest, minlength=STAGES + 1)[1:] / num_envs
        ],
        final_cube_y_10_50_90=quantiles(np.asarray(f["cube_y"])[-1]),
        stage2_quantiles_10_50_90={
            k: quantiles(np.asarray(f[k])[in2])
            for k in (
                "tcp_distance",
                "tcp_xy_distance",
                "tcp_height",
                "gap",
                "opening",
                "grip_action",
                "grip_mean",
                "grip_std",
                "yaw_misalign_deg",
                "closing_axis_tilt_deg",
                "left_tcp_distance",
                "cube_y",
                "cube_z",
                "cube_speed",
            )
        },
    )


def quantiles(v) -> list[float]:
    """10th, 50th and 90th percentile ([] for no values): a mean hides two postures."""
    v = np.asarray(v)
    return [float(q) for q in np.quantile(v, [0.1, 0.5, 0.9])] if v.size else []


def lift_stats(f: dict, grasped: np.ndarray) -> dict:
    """Per episode with a grasp under --lift-when-grasped: the object's and the TCP's rise
    from the first grasped step to the object's highest grasped point, and whether it held."""
    held_once = grasped.any(axis=0)
    envs = np.flatnonzero(held_once)
    if envs.size == 0:
        return dict(lift_episodes=0)
    first = grasped.argmax(axis=0)
    cube_z, tcp_z = np.asarray(f["cube_z"]), np.asarray(f["tcp_z"])
    object_rise, tcp_rise = [], []
    for e in envs:
        t0 = first[e]
        z = np.where(grasped[t0:, e], cube_z[t0:, e], -np.inf)
        top = t0 + int(z.argmax())
        object_rise.append(cube_z[top, e] - cube_z[t0, e])
        tcp_rise.append(tcp_z[top, e] - tcp_z[t0, e])
    object_rise = np.asarray(object_rise)
    object_id = np.asarray(f["object_id"])[0, envs]
    density = np.asarray(f["density"])[0, envs]
    return dict(
        lift_episodes=int(envs.size),
        lift_object_rise_m_10_50_90=quantiles(object_rise),
        lift_tcp_rise_m_10_50_90=quantiles(tcp_rise),
        lift_rose_5cm=float((object_rise >= 0.05).mean()),
        lift_still_grasped_at_end=float(grasped[-1, envs].mean()),
        lift_object_rise_m_median_by_object={
            str(int(o)): dict(episodes=int((object_id == o).sum()), median=float(np.median(object_rise[object_id == o])))
            for o in np.unique(object_id)
        },
        lift_object_rise_m_median_by_density={
            f"{lo:g}-{hi:g}": dict(episodes=int(m.sum()), median=float(np.median(object_rise[m])))
            for lo, hi in ((0.0, 1.0), (1.0, 2.0), (2.0, 3.5), (3.5, 10.0))
            for m in [(density >= lo) & (density < hi)]
            if m.any()
        },
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=pathlib.Path)
    parser.add_argument("--checkpoint", default="best")
    parser.add_argument("--envs", type=int, default=512)
    parser.add_argument("--sample", action="store_true", help="sample actions instead of the mean")
    parser.add_argument("--seed", type=int, default=0)
    starts = parser.add_mutually_exclusive_group()
    starts.add_argument(
        "--pregrasp-starts",
        action="store_true",
        help="start every episode from the pre-grasp curriculum's state (open right hand around the pushed cube)",
    )
    starts.add_argument(
        "--pushed-starts",
        action="store_true",
        help="start every episode from the pushed curriculum's state (the cube at rest across the midline)",
    )
    starts.add_argument(
        "--reach-starts",
        action="store_true",
        help="start every episode from the reach curriculum's state (the open right hand partway to the pushed cube)",
    )
    starts.add_argument(
        "--held-starts",
        action="store_true",
        help="start every episode from the held curriculum's state (the cube lifted in the closed right hand)",
    )
    parser.add_argument(
        "--close-in-grasp-box",
        action="store_true",
        help="counterfactual: close the gripper whenever the right TCP is inside the grasp box",
    )
    parser.add_argument(
        "--squeeze-when-grasped",
        action="store_true",
        help="counterfactual: close the gripper fully (-1) whenever the grasp flag is set",
    )
    parser.add_argument(
        "--lift-when-grasped",
        action="store_true",
        help="counterfactual: while the right hand holds the object, raise its TCP straight up with the gripper shut",
    )
    args = parser.parse_args()
    cfg, trainer = load_base_trainer(args.run_dir, args.checkpoint)
    env = None
    starts = {"pushed_starts": "pushed", "reach_starts": "reach", "pregrasp_starts": "pregrasp", "held_starts": "held"}
    start = next((f"{v}_start_fraction" for k, v in starts.items() if getattr(args, k)), None)
    if start is not None:
        env = _make_task({**cfg, "task": {**cfg["task"], start: 1.0}}, training=True)
    line = dict(
        run_dir=str(args.run_dir),
        checkpoint=args.checkpoint,
        pushed_starts=args.pushed_starts,
        reach_starts=args.reach_starts,
        pregrasp_starts=args.pregrasp_starts,
        held_starts=args.held_starts,
        global_env_steps=trainer.global_env_steps,
        device=jax.devices()[0].device_kind,
        **rollout_stats(
            trainer,
            args.envs,
            args.sample,
            jax.random.PRNGKey(args.seed),
            args.close_in_grasp_box,
            env,
            args.squeeze_when_grasped,
            args.lift_when_grasped,
        ),
    )
    print(json.dumps(line))


if __name__ == "__main__":
    main()
