"""Two Robot Pick Cube: kinematics, success, reward stages, auto-reset, non-finite handling."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jax_kernels.envs.pick_cube import (
    CLOSED_FINGER_OPENING,
    CUBE_HALF,
    GOAL_THRESHOLD,
    OPEN_FINGER_OPENING,
    pick_cube_reward,
)
from jax_kernels.envs.scripted import GRASP_GOAL, scripted_grasp
from jax_kernels.envs.two_panda import contact_impulse
from mjx_scenes.panda import ARM_HOME, TCP_OFFSET
from mjx_scenes.two_panda import LEFT_BASE, PHYSICS_DT, RIGHT_BASE

# Franka's published (Craig) DH parameters: a, d, alpha per joint, then the flange.
DH = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
]
FLANGE_D = 0.107


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def trans(x=0.0, y=0.0, z=0.0):
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def dh_tcp(q, base, yaw):
    """TCP position from the DH table: independent of the MJCF chain."""
    t = trans(*base) @ rot_z(yaw)
    for (a, d, alpha), theta in zip(DH, q):
        t = t @ rot_x(alpha) @ trans(x=a) @ rot_z(theta) @ trans(z=d)
    t = t @ trans(z=FLANGE_D) @ trans(z=TCP_OFFSET)
    return t[:3, 3]


def test_dh_reference_at_zero_pose_is_hand_computed():
    # q = 0: flange at x = 0.088, z = 0.333 + 0.316 + 0.384 - 0.107 (pointing down), TCP 0.1034 lower.
    tcp = dh_tcp(np.zeros(7), (0, 0, 0), 0.0)
    np.testing.assert_allclose(tcp, [0.088, 0.0, 0.926 - TCP_OFFSET], atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_forward_kinematics_matches_dh(pick_cube_env, seed):
    model = pick_cube_env.model
    m = model.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    qs = []
    for arm in model.arms:
        lo, hi = np.asarray(model.joint_low[:7]), np.asarray(model.joint_high[:7])
        q = np.asarray(ARM_HOME) if seed == 0 else rng.uniform(lo, hi)
        d.qpos[arm.qpos[:7]] = q
        qs.append(q)
    mujoco.mj_kinematics(m, d)
    left = d.site_xpos[model.arms[0].tcp_site]
    right = d.site_xpos[model.arms[1].tcp_site]
    np.testing.assert_allclose(left, dh_tcp(qs[0], LEFT_BASE, math.pi / 2), atol=2e-4)
    np.testing.assert_allclose(right, dh_tcp(qs[1], RIGHT_BASE, -math.pi / 2), atol=2e-4)


def test_home_pose_tcps_face_each_other_over_the_table(pick_cube_env):
    model = pick_cube_env.model
    d = mujoco.MjData(model.mj_model)
    for arm in model.arms:
        d.qpos[arm.qpos[:7]] = ARM_HOME
    mujoco.mj_kinematics(model.mj_model, d)
    left, right = (d.site_xpos[a.tcp_site] for a in model.arms)
    assert left[1] < 0 < right[1]
    np.testing.assert_allclose(left, right * [1, -1, 1], atol=1e-6)
    assert 0.1 < left[2] < 0.25


def test_tcp_orientation_obs_appends_both_hands_quaternions(pick_cube_env):
    """`task.tcp_orientation_obs`: the 61 entries as before, then each hand's orientation
    (w, x, y, z) as MuJoCo's own kinematics gives it at the reset's joints."""
    from jax_kernels.envs import make_env

    env = make_env("two_robot_pick_cube", episode_length=6, tcp_orientation_obs=True)
    assert env.spec.observation_size == pick_cube_env.spec.observation_size + 8 == 69
    key = jax.random.PRNGKey(3)
    state, plain = jax.jit(env.reset)(key), jax.jit(pick_cube_env.reset)(key)
    obs = np.asarray(state.obs)
    assert obs.shape == (69,)
    np.testing.assert_array_equal(obs[:61], np.asarray(plain.obs))
    d = mujoco.MjData(env.model.mj_model)
    d.qpos[:] = np.asarray(state.data.qpos)
    mujoco.mj_kinematics(env.model.mj_model, d)
    for i, arm in enumerate(env.model.arms):
        hand = env.model.mj_model.site_bodyid[arm.tcp_site]
        np.testing.assert_allclose(obs[61 + 4 * i : 65 + 4 * i], d.xquat[hand], atol=1e-5)
    # The arms face each other: their hands' orientations differ.
    assert not np.allclose(obs[61:65], obs[65:69], atol=1e-2)


def test_maniskill_arm_gains_slow_the_wrist_to_maniskills_response_and_still_hold_a_cube(pick_cube_env):
    """`task.maniskill_arm_gains`: every arm joint of both arms gets ManiSkill's PD (kp 1e3,
    kv 1e2, no joint damping, force limit 100). One full action then moves every joint
    0.25-0.55 of its delta within a control step, where mjx_panda's wrist moves about all of
    it. A cube held in the closed right hand stays held while the arm lifts it. The other
    gripper tasks take the same key."""
    from jax_kernels.api import _make_task
    from jax_kernels.envs import make_env
    from jax_kernels.envs.two_panda import joint_step_response

    env = make_env("two_robot_pick_cube", episode_length=6, maniskill_arm_gains=True, held_start_fraction=1.0)
    # The same gains on this env and, through the config's key, on every gripper task's env.
    gripper_tasks = ("two_robot_pick_cube", "two_robot_pick_ycb", "two_robot_lift_ycb", "two_robot_stack_cube",
                     "two_robot_lift_ycb_drawer")
    models = {"held starts": env.model}
    for name in gripper_tasks:
        models[name] = _make_task({"task": {"name": name, "maniskill_arm_gains": True}}).model
    for name, model in models.items():
        m = model.mj_model
        for arm in model.arms:
            acts, dofs = np.asarray(arm.ctrl[:7]), np.asarray(arm.qvel[:7])
            np.testing.assert_array_equal(m.actuator_gainprm[acts, 0], 1000.0, err_msg=name)
            np.testing.assert_array_equal(m.actuator_biasprm[acts, 1:3], [[-1000.0, -100.0]] * 7, err_msg=name)
            np.testing.assert_array_equal(m.actuator_forcerange[acts], [[-100.0, 100.0]] * 7, err_msg=name)
            np.testing.assert_array_equal(m.dof_damping[dofs], 0.0, err_msg=name)
    # The default keeps mjx_panda's gains.
    default = pick_cube_env.model.mj_model
    right_arm = np.asarray(env.right.ctrl[:7])
    np.testing.assert_array_equal(default.actuator_gainprm[right_arm, 0], [1e3, 1e3, 750, 750, 300, 300, 300])
    # One batched reset serves both checks (an unbatched one would be another MJX compile).
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), 2))
    qpos = np.asarray(states.data.qpos[0])
    maniskill = [joint_step_response(env.model, 1, qpos, j) for j in range(7)]
    mjx_panda = [joint_step_response(pick_cube_env.model, 1, qpos, j) for j in range(7)]
    assert all(0.25 <= r <= 0.55 for r in maniskill), maniskill
    assert all(r >= 0.85 for r in mjx_panda[4:]), mjx_panda
    # From held starts, lift with joint 2 for 8 control steps, the right gripper shut (MJX).
    start_z = np.asarray(states.data.qpos[:, env.cube_qpos + 2])
    lift = jnp.zeros((2, 16)).at[:, 9].set(-1.0).at[:, 15].set(-1.0)
    step = jax.jit(jax.vmap(env.step))
    for _ in range(8):
        states = step(states.replace(step_count=jnp.zeros(2, jnp.int32)), lift)
    assert np.asarray(jax.vmap(env.right_grasping)(states.data)).all()
    assert np.all(np.asarray(states.data.qpos[:, env.cube_qpos + 2]) > start_z + 0.1)


def _set_cube(state, i, pos):
    env_qpos = state.data.qpos
    c = 18  # cube free joint follows the two arms' 9 + 9 joints
    return env_qpos.at[i, c : c + 3].set(jnp.asarray(pos))


def test_cube_at_goal_with_static_right_arm_is_success(pick_cube_env, batched):
    reset, step = batched
    state = reset(jax.random.split(jax.random.PRNGKey(0), 4))
    assert pick_cube_env.cube_qpos == 18
    goal = jnp.array([0.0, 0.15, 0.05])
    qpos = state.data.qpos
    qpos = qpos.at[0, 18:21].set(goal)
    qpos = qpos.at[1, 18:21].set(goal + jnp.array([0.0, 0.0, 0.1]))
    qpos = qpos.at[2, 18:21].set(goal + jnp.array([0.05, 0.0, 0.0]))
    task = state.task.replace(goal=jnp.broadcast_to(goal, (4, 3)))
    state = state.replace(data=state.data.replace(qpos=qpos), task=task)
    nxt = step(state, jnp.zeros((4, 16)))
    cube = np.asarray(nxt.data.qpos[:, 18:21])
    dist = np.linalg.norm(cube - np.asarray(goal), axis=1)
    assert dist[0] < GOAL_THRESHOLD
    success = np.asarray(nxt.success)
    assert success[0], dist
    assert not success[1] and not success[2] and not success[3], (success, dist)
    assert float(nxt.reward[0]) == 1.0
    assert np.all(np.asarray(nxt.reward[1:]) < 1.0)


def _reward(**overrides):
    base = dict(
        cube_pos=jnp.array([0.0, -0.15, 0.02]),
        goal=jnp.array([0.0, 0.15, 0.2]),
        left_tcp=jnp.array([0.0, -0.15, 0.17]),
        right_tcp=jnp.array([0.0, 0.15, 0.17]),
        right_pad_z=jnp.array([0.1, 0.1]),
        right_opening=jnp.array(OPEN_FINGER_OPENING),
        right_grasping=jnp.array(False),
        left_arm_q=jnp.asarray(ARM_HOME),
        left_arm_init=jnp.asarray(ARM_HOME),
        left_arm_qvel=jnp.zeros(7),
        right_arm_qvel=jnp.zeros(7),
    )
    base.update(overrides)
    reward, stage, success = pick_cube_reward(**base)
    return float(reward) * 21.0, int(stage), bool(success)


def test_reward_stages_are_reached_in_order():
    goal = jnp.array([0.0, 0.15, 0.2])
    moving = jnp.full(7, 0.5)
    scripted = [
        # 1: cube on the left, left arm above it.
        dict(),
        # 2: pushed across the midline.
        dict(cube_pos=jnp.array([0.0, 0.02, 0.02])),
        # 3: right arm grasps it, far from the goal.
        dict(cube_pos=jnp.array([0.0, 0.3, 0.02]), right_tcp=jnp.array([0.0, 0.3, 0.02]), right_grasping=jnp.array(True),
             goal=jnp.array([0.0, 0.0, 0.32]) + jnp.array([0.0, 0.0, 0.3])),
        # 4: grasped within 0.25 of the goal.
        dict(cube_pos=goal - jnp.array([0.0, 0.0, 0.1]), right_grasping=jnp.array(True)),
        # 5: at the goal, right arm still moving.
        dict(cube_pos=goal, right_grasping=jnp.array(True), right_arm_qvel=moving),
        # 6: at the goal, right arm static: success.
        dict(cube_pos=goal, right_grasping=jnp.array(True)),
    ]
    bands = {1: (0, 1), 2: (2, 7), 3: (8, 11), 4: (12, 18), 5: (19, 20), 6: (21, 21)}
    results = [_reward(**s) for s in scripted]
    stages = [r[1] for r in results]
    assert stages == [1, 2, 3, 4, 5, 6], results
    rewards = [r[0] for r in results]
    assert all(a < b for a, b in zip(rewards, rewards[1:])), rewards
    for r, stage, _ in results:
        lo, hi = bands[stage]
        assert lo - 1e-5 <= r <= hi + 1e-5, (stage, r)
    assert [r[2] for r in results] == [False] * 5 + [True]


def test_grasp_shaping_pays_the_grasp_posture_and_closing_there():
    cube = jnp.array([0.0, 0.03, 0.02])
    pushed = dict(cube_pos=cube, left_tcp=jnp.array([0.0, -0.2, 0.17]))
    posture = lambda dz, gap, **kw: dict(  # noqa: E731  (right TCP dz above the cube, pads level)
        pushed, right_tcp=cube + jnp.array([0.0, 0.0, dz]), right_opening=jnp.array(gap), **kw
    )
    open_gap, closed_gap = OPEN_FINGER_OPENING, CLOSED_FINGER_OPENING
    plain = {k: _reward(**posture(*k)) for k in [(0.03, open_gap), (0.0, open_gap), (0.0, closed_gap)]}
    shaped = {k: _reward(**posture(*k, grasp_shaping=True)) for k in plain}
    # FACTS' reward barely tells hovering 3 cm above the cube from the grasp posture and
    # pays less for closing there; the shaping pays both.
    assert plain[(0.0, open_gap)][0] - plain[(0.03, open_gap)][0] < 0.15
    assert plain[(0.0, closed_gap)][0] < plain[(0.0, open_gap)][0]
    assert shaped[(0.0, open_gap)][0] - shaped[(0.03, open_gap)][0] > 0.25
    # Coming down beside the cube (TCP at its height, 2.6 cm off along the closing axis: a pad
    # pushes it) must pay less than hovering centred above it, ready to descend. FACTS'
    # reward pays the side posture more (it is nearer), which is where the 20M policy stood.
    side = dict(pushed, right_tcp=cube + jnp.array([0.026, 0.0, 0.0]), right_opening=jnp.array(open_gap))
    assert _reward(**side)[0] > plain[(0.03, open_gap)][0]
    assert _reward(**side, grasp_shaping=True)[0] < shaped[(0.03, open_gap)][0] - 0.08
    # 0.5 (1 - tanh(5 x 0.03)) = 0.074 of 21 at ManiSkill's scale 5.
    assert shaped[(0.0, closed_gap)][0] > shaped[(0.0, open_gap)][0] + 0.07
    # Closing above the grasp box (pads over the cube, not around it) still pays nothing.
    assert _reward(**posture(0.03, closed_gap, grasp_shaping=True))[0] < shaped[(0.03, open_gap)][0]
    # Still stage 2 and inside its band; the grasp itself leads on to stage 3 or 4 as before.
    for r, stage, _ in shaped.values():
        assert stage == 2 and 2.0 <= r <= 5.0 + 1e-5
    grasped = _reward(**posture(0.0, closed_gap, grasp_shaping=True, right_grasping=jnp.array(True)))
    assert grasped[1] >= 3 and grasped[0] >= 8.0


def test_the_rewarded_finger_opening_is_the_pad_clearance_and_clears_a_yawed_cube(pick_cube_env):
    """The finger-alignment term reads the distance between the finger frames (ManiSkill's
    measure): it must equal the gap between the pads' inner surfaces, and its target must
    let an open hand straddle the cube at any yaw (the widest footprint is at 45 deg)."""
    from types import SimpleNamespace

    from mjx_scenes.panda import PAD_RADIUS

    model = pick_cube_env.model.mj_model
    data = mujoco.MjData(model)
    arm = pick_cube_env.right
    for q in (0.02, 0.035, 0.04):
        data.qpos[arm.qpos[7]] = data.qpos[arm.qpos[8]] = q
        mujoco.mj_kinematics(model, data)
        pads = data.geom_xpos[list(arm.pad_geoms)]
        inner_gap = np.linalg.norm(pads[0] - pads[1]) - 2 * PAD_RADIUS
        opening = float(pick_cube_env.finger_opening(SimpleNamespace(qpos=jnp.asarray(data.qpos)), arm))
        assert opening == pytest.approx(2 * q, abs=1e-6)
        assert inner_gap == pytest.approx(opening, abs=1e-4), (q, inner_gap, opening)
    widest_footprint = 2 * math.sqrt(2) * CUBE_HALF
    assert OPEN_FINGER_OPENING >= widest_footprint + 0.01
    # The pad-centre gap the term read before: its 0.07 left less than the footprint.
    assert 0.07 - 2 * PAD_RADIUS < widest_footprint


def test_episodes_auto_reset_and_counters_restart(pick_cube_env, batched):
    reset, step = batched
    state = reset(jax.random.split(jax.random.PRNGKey(1), 4))
    first_cube = np.asarray(state.data.qpos[:, 18:21])
    key = jax.random.PRNGKey(2)
    for t in range(1, pick_cube_env.episode_length + 1):
        key, k = jax.random.split(key)
        state = step(state, jax.random.uniform(k, (4, 16), minval=-1, maxval=1))
        assert np.all(np.isfinite(np.asarray(state.obs)))
        assert np.all(np.asarray(state.done) == (t == pick_cube_env.episode_length))
    # The done step reports the finished episode; the env itself is already reset.
    assert np.all(np.asarray(state.step_count) == pick_cube_env.episode_length)
    assert not np.allclose(np.asarray(state.data.qpos[:, 18:21]), first_cube)
    np.testing.assert_allclose(np.asarray(state.data.qpos[:, 20]), 0.02)
    state = step(state, jnp.zeros((4, 16)))
    assert np.all(np.asarray(state.step_count) == 1)
    assert not np.any(np.asarray(state.done))


def test_non_finite_env_is_reset_alone(batched):
    """A NaN state and an exploding but finite one (qvel 1e20) are both reset, alone."""
    reset, step = batched
    state = reset(jax.random.split(jax.random.PRNGKey(3), 4))
    qvel = state.data.qvel.at[2, 0].set(jnp.nan).at[3, 20].set(1e20)
    state = state.replace(data=state.data.replace(qvel=qvel))
    nxt = step(state, jnp.zeros((4, 16)))
    assert np.asarray(nxt.terminated).tolist() == [False, False, True, True]
    assert np.asarray(nxt.done).tolist() == [False, False, True, True]
    assert float(nxt.reward[2]) == 0.0 and float(nxt.reward[3]) == 0.0
    assert np.abs(np.asarray(nxt.obs)).max() < 1e3
    assert np.all(np.isfinite(np.asarray(nxt.obs)))
    assert np.all(np.isfinite(np.asarray(nxt.data.qvel)))


def test_scripted_right_arm_grasp_carries_cube_to_goal(pick_cube_env, batched):
    """Real MJX contacts: the right gripper closes on the cube, holds it and succeeds, also
    when the cube's yaw differs from the gripper's (the 200 Hz physics; at 100 Hz only the
    aligned cube is held)."""
    reset, step = batched
    m = pick_cube_env.model.mj_model
    run = scripted_grasp(pick_cube_env, reset, step, [0.0, 15.0, 30.0, 40.0])
    grasped, success, squeeze, final_cube = run["grasped"], run["success"], run["squeeze"], run["final_cube"]
    goal = GRASP_GOAL
    assert not grasped[:45].any(), "no grasp before the gripper closes"
    # Held while carried: the cube stays between the pads (within 1.5 cm of the TCP) at every
    # step and reaches the goal. Under the suite's low-optimisation XLA flags a pad's contact
    # flickers every third step for some yaws (with default flags it holds
    # throughout), so the pad-contact bar is 60% of the carried steps.
    assert (run["tcp_distance"][-30:] < 0.015).all(), run["tcp_distance"][-30:].max(axis=0)
    assert (grasped[-30:].mean(axis=0) >= 0.6).all(), grasped[-30:].mean(axis=0)
    assert np.all(np.linalg.norm(final_cube - goal, axis=1) < GOAL_THRESHOLD), final_cube
    assert success[-1].all(), success[-1]
    # The privileged contact impulse: none before the gripper closes, a squeeze (N s per
    # physics step) that at least carries the cube's weight by friction while it is held.
    weight_impulse = float(m.body_mass[pick_cube_env.cube_body]) * 9.81 * PHYSICS_DT
    assert squeeze[:45].max() == 0.0
    assert (np.median(squeeze[-30:], axis=0) > weight_impulse).all(), np.median(squeeze[-30:], axis=0)


def test_cube_resting_on_the_table_presses_with_its_weight(pick_cube_env, batched):
    """Decoded solver contact forces are physical: table normal impulse = m g dt at rest."""
    reset, step = batched
    state = reset(jax.random.split(jax.random.PRNGKey(5), 4))
    for _ in range(4):
        state = step(state, jnp.zeros((4, 16)))
    data = jax.tree.map(lambda x: x[0], state.data)
    table = pick_cube_env.model.geom_id("table")
    impulse = float(contact_impulse(data, pick_cube_env.cube_geom, table, PHYSICS_DT))
    weight = float(pick_cube_env.model.mj_model.body_mass[pick_cube_env.cube_body]) * 9.81
    assert impulse == pytest.approx(weight * PHYSICS_DT, rel=0.02)


def test_physics_is_traced_at_highest_matmul_precision(pick_cube_env):
    """GPUs run float32 matmuls in TF32 unless told otherwise; the MJX step must not."""
    import re

    state = pick_cube_env.reset(jax.random.PRNGKey(0))
    text = pick_cube_env.step.lower(state, jnp.zeros(16)).as_text()
    dots = re.findall(r"stablehlo\.dot_general.*", text)
    assert dots, "the physics step has matmuls"
    precisions = [re.search(r"precision = \[(\w+)", d) for d in dots]
    assert all(p is not None and p.group(1) in ("HIGHEST", "HIGH") for p in precisions), {
        p.group(1) if p else "unset" for p in precisions
    }


def test_start_curricula_train_on_a_cube_across_the_midline_and_leave_evaluation_alone():
    """`task.pushed_start_fraction` and `task.pregrasp_start_fraction`: those shares of the PPO
    trainer's training resets put the cube across the midline, the pre-grasp ones with the
    right arm at a row of the pre-grasp table; the others, and the envs evaluation runs, draw
    exactly as the default spawn does."""
    import json

    from bigrasp import resolve_config
    from conftest import ROOT

    from jax_kernels.api import PpoTrainer
    from jax_kernels.envs.pick_cube import CUBE_X, CUBE_Y, PUSHED_START_Y, pregrasp_poses

    n = 16
    overrides = [f"task.num_envs={n}", "task.pushed_start_fraction=0.5", "task.pregrasp_start_fraction=0.25"]
    cfg = resolve_config(ROOT / "pipelines" / "smoke.toml", overrides)
    trainer = PpoTrainer(json.dumps(cfg))
    # What `evaluate` and later phases run.
    assert trainer.env.pushed_start_fraction == 0.0 and trainer.env.pregrasp_start_fraction == 0.0
    c = trainer.env.cube_qpos
    right = trainer.env.right.qpos[:7]
    trained_qpos = np.asarray(trainer.state.env_state.data.qpos)
    trained = trained_qpos[:, c : c + 2]
    # The same keys as the trainer's `init`, through the evaluation env's reset.
    _, _, k_env, _ = jax.random.split(trainer._train_key, 4)
    default = jax.vmap(trainer.env.reset)(jax.random.split(k_env, n))
    default_qpos = np.asarray(default.data.qpos)
    spawn = default_qpos[:, c : c + 2]
    assert np.all((spawn[:, 1] >= CUBE_Y[0]) & (spawn[:, 1] <= CUBE_Y[1]))
    pushed = trained[:, 1] >= PUSHED_START_Y[0]
    pregrasp = np.any(trained_qpos[:, right] != default_qpos[:, right], axis=1)
    assert 0 < pregrasp.sum() < pushed.sum() < n, (pregrasp, pushed)
    assert np.all(trained[pushed, 1] <= PUSHED_START_Y[1])
    assert np.all((trained[pushed, 0] >= CUBE_X[0]) & (trained[pushed, 0] <= CUBE_X[1]))
    np.testing.assert_array_equal(trained[~pushed], spawn[~pushed])
    table_q, table_xyz, _ = pregrasp_poses(trainer.env.model, trainer.env.right)
    for q, xyz in zip(trained_qpos[pregrasp][:, right], trained_qpos[pregrasp][:, c : c + 3]):
        row = np.flatnonzero(np.all(table_q == q, axis=1))
        assert row.size == 1 and np.array_equal(table_xyz[row[0]], xyz), (q, xyz)
    # Only the cube and the pre-grasp rows' right arm move: goals and the left arm are the
    # default draw's.
    np.testing.assert_array_equal(np.asarray(trainer.state.env_state.task.goal), np.asarray(default.task.goal))
    left = trainer.env.left.qpos
    np.testing.assert_array_equal(trained_qpos[:, left], default_qpos[:, left])
    with pytest.raises(ValueError, match="pushed_start_fraction"):
        type(trainer.env)(pushed_start_fraction=1.5)


def _four_starts(env):
    """Four reset states of `env` and their cube positions and right TCP positions."""
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(7), 4))
    cube = np.asarray(state.data.qpos[:, env.cube_qpos : env.cube_qpos + 3])
    return state, cube, np.asarray(state.data.site_xpos[:, env.right.tcp_site])


def test_pregrasp_starts_put_the_open_right_hand_around_the_cube_so_closing_grasps(pick_cube_env, batched):
    """`task.pregrasp_start_fraction`: the reset puts the cube in the pushed-start box with the
    right TCP at its centre and the fingers open around it (no contact yet); closing the
    gripper alone then grasps it (real MJX contacts, the suite's compiled step)."""
    from jax_kernels.envs.pick_cube import CUBE_X, GRASP_BOX_XY, GRASP_BOX_Z, PUSHED_START_Y, PickCubeEnv

    _, step = batched
    env = PickCubeEnv(episode_length=6, pregrasp_start_fraction=1.0)
    state, cube, tcp = _four_starts(env)
    right = env.right
    assert np.all((cube[:, 1] >= PUSHED_START_Y[0]) & (cube[:, 1] <= PUSHED_START_Y[1])), cube
    assert np.all((cube[:, 0] >= CUBE_X[0]) & (cube[:, 0] <= CUBE_X[1])), cube
    assert np.all(np.linalg.norm(cube[:, :2] - tcp[:, :2], axis=1) < GRASP_BOX_XY), cube - tcp
    assert np.all(np.abs(cube[:, 2] - tcp[:, 2]) < GRASP_BOX_Z), cube - tcp
    # Fingers open, as at home: the pads straddle the cube without touching it.
    opening = np.asarray(jax.vmap(lambda d: env.finger_opening(d, right))(state.data))
    np.testing.assert_allclose(opening, 0.08, atol=1e-6)
    grasping = jax.vmap(env.right_grasping)
    close = jnp.zeros((4, 16)).at[:, 15].set(-1.0)  # every joint held, the right gripper closing
    first = step(state.replace(step_count=jnp.zeros(4, jnp.int32)), jnp.zeros((4, 16)))
    assert not np.asarray(grasping(first.data)).any(), "no contact while the fingers stay open"
    for _ in range(8):
        state = step(state.replace(step_count=jnp.zeros(4, jnp.int32)), close)
    assert np.asarray(grasping(state.data)).all()
    with pytest.raises(ValueError, match="pregrasp_start_fraction"):
        PickCubeEnv(pregrasp_start_fraction=-0.5)


def test_reach_starts_put_the_open_right_hand_partway_to_a_pregrasp_pose_without_touching(batched):
    """`task.reach_start_fraction`: the reset puts the cube resting in the pushed-start box
    and the right arm on the joint-space line from its (noisy) home pose to the pre-grasp
    row of that cube, at shares spread over [0, 1], fingers open. Held there for 8 steps
    (real MJX contacts), the hand touches nothing: the cube neither moves nor is grasped."""
    from jax_kernels.envs.pick_cube import CUBE_HALF, PUSHED_START_Y, START_NOISE, PickCubeEnv
    from jax_kernels.envs.two_panda import HOME_QPOS

    _, step = batched
    env = PickCubeEnv(episode_length=6, reach_start_fraction=1.0)
    state, cube, tcp = _four_starts(env)
    right = env.right
    assert np.all((cube[:, 1] >= PUSHED_START_Y[0]) & (cube[:, 1] <= PUSHED_START_Y[1])), cube
    np.testing.assert_allclose(cube[:, 2], CUBE_HALF, atol=1e-6)
    table_q, table_cube, _ = env.pregrasp_table
    q = np.asarray(state.data.qpos[:, right.qpos[:7]])
    shares = []
    for k in range(4):
        row = int(np.argmin(np.linalg.norm(table_cube - cube[k], axis=1)))
        np.testing.assert_allclose(table_cube[row], cube[k], atol=1e-6)
        line = table_q[row] - HOME_QPOS[:7]
        share = float(np.dot(q[k] - HOME_QPOS[:7], line) / np.dot(line, line))
        # Off the line by no more than the home pose's joint noise (4 sigma, shrunk by 1 - u).
        assert np.abs(q[k] - HOME_QPOS[:7] - share * line).max() < 4 * START_NOISE, (k, share)
        shares.append(share)
    assert min(shares) > -0.1 and max(shares) < 1.1 and max(shares) - min(shares) > 0.2, shares
    # The TCP is on its way: no farther from the cube than at home (15-16 cm), and the nearer the larger u.
    dist = np.linalg.norm(tcp - cube, axis=1)
    assert np.all(dist < 0.2), dist
    assert np.argmin(dist) == np.argmax(shares), (dist, shares)
    opening = np.asarray(jax.vmap(lambda d: env.finger_opening(d, right))(state.data))
    np.testing.assert_allclose(opening, 0.08, atol=1e-6)
    hold = jnp.zeros((4, 16)).at[:, 15].set(1.0)  # every joint held, the right gripper open
    for _ in range(8):
        state = step(state.replace(step_count=jnp.zeros(4, jnp.int32)), hold)
    moved = np.linalg.norm(np.asarray(state.data.qpos[:, env.cube_qpos : env.cube_qpos + 3]) - cube, axis=1)
    assert np.all(moved < 2e-3), moved
    assert not np.asarray(jax.vmap(env.right_grasping)(state.data)).any()
    with pytest.raises(ValueError, match="reach_start_fraction"):
        PickCubeEnv(reach_start_fraction=1.5)


def test_pushed_start_y_moves_every_start_curriculums_box():
    """`task.pushed_start_y`: the pushed, reach, pre-grasp and held starts all draw the
    cube's y from the given range (here [0, 0.05], below the default box, where the GPU
    policy's own pushes left it), and the pre-grasp IK still puts the TCP at the cube."""
    from jax_kernels.api import _make_task
    from jax_kernels.envs.pick_cube import PickCubeEnv

    box = (0.0, 0.05)
    for start in ("pushed", "reach", "pregrasp", "held"):
        env = PickCubeEnv(episode_length=6, pushed_start_y=box, **{f"{start}_start_fraction": 1.0})
        _, cube, tcp = _four_starts(env)
        assert np.all((cube[:, 1] >= box[0]) & (cube[:, 1] <= box[1])), (start, cube)
        if start in ("pregrasp", "held"):
            np.testing.assert_allclose(tcp, cube, atol=2e-3)
    # The config's key reaches the training env only, and the default builds the default env.
    cfg = {"task": {"name": "two_robot_pick_cube", "pushed_start_fraction": 1.0, "pushed_start_y": [0.0, 0.05]}}
    assert _make_task(cfg, training=True).pushed_start_y == box
    assert _make_task(cfg).pushed_start_y == (0.05, 0.15)
    cfg["task"]["pushed_start_y"] = [0.05, 0.15]
    assert _make_task(cfg, training=True) is _make_task({"task": {**cfg["task"], "pushed_start_y": None}}, training=True)
    with pytest.raises(ValueError, match="pushed_start_y"):
        PickCubeEnv(pushed_start_y=(0.1, 0.05))


def test_held_starts_put_the_lifted_cube_in_the_closed_right_hand_and_it_stays(batched):
    """`task.held_start_fraction`: the reset puts the cube above the pushed-start box, lifted
    by HELD_LIFT, with the right TCP at its centre, the pads on its faces and the gripper
    commanded shut. With every joint held and the gripper closed, MJX keeps it grasped in
    the air (reward stage 3 or 4): the carry is all that is left."""
    from jax_kernels.envs.pick_cube import CUBE_HALF, HELD_LIFT, PUSHED_START_Y, PickCubeEnv

    from jax_kernels.envs import make_env

    _, step = batched
    env = make_env("two_robot_pick_cube", episode_length=6, held_start_fraction=1.0)
    state, cube, tcp = _four_starts(env)
    c, right = env.cube_qpos, env.right
    assert np.all((cube[:, 1] >= PUSHED_START_Y[0]) & (cube[:, 1] <= PUSHED_START_Y[1])), cube
    assert np.all((cube[:, 2] >= CUBE_HALF + HELD_LIFT[0]) & (cube[:, 2] <= CUBE_HALF + HELD_LIFT[1])), cube
    np.testing.assert_allclose(tcp, cube, atol=2e-3)
    opening = np.asarray(jax.vmap(lambda d: env.finger_opening(d, right))(state.data))
    np.testing.assert_allclose(opening, 2 * CUBE_HALF, atol=1e-6)
    hold = jnp.zeros((4, 16)).at[:, 15].set(-1.0)  # every joint held, the right gripper shut
    for _ in range(10):
        state = step(state.replace(step_count=jnp.zeros(4, jnp.int32)), hold)
    lifted = np.asarray(state.data.qpos[:, c + 2])
    assert np.asarray(jax.vmap(env.right_grasping)(state.data)).all()
    assert np.all(lifted > CUBE_HALF + 0.8 * HELD_LIFT[0]), lifted
    # The shut pads sink under 1.5 mm into the cube (FINGER_ARMATURE; with the earlier 0.01
    # they sank about 1 cm into every object and squeezed round ones out).
    gripped = np.asarray(jax.vmap(lambda d: env.finger_opening(d, right))(state.data))
    assert np.all(gripped > 2 * CUBE_HALF - 2 * 1.5e-3), gripped
    stages = np.asarray(jax.vmap(lambda d, t: env.reward(d, t)[1])(state.data, state.task))
    assert np.all((stages == 3) | (stages == 4)), stages
    with pytest.raises(ValueError, match="held_start_fraction"):
        PickCubeEnv(held_start_fraction=2.0)


def test_closed_fingers_pressed_on_top_of_the_cube_are_no_grasp():
    """`task.grasp_check`: the default flag asks that the cube push both pads apart. Closed
    fingers pressed down on the cube's top face touch it with both pads (the old 5 mm flag,
    "pads_touching", says grasped) and push on it, but straight down, so it is no grasp.
    Contact forces from MJX's solver; the held-start test above shows the cube held between
    the pads passing the same flag."""
    from mujoco import mjx

    from jax_kernels.api import _make_task
    from jax_kernels.envs import make_env
    from jax_kernels.envs.pick_cube import PickCubeEnv
    from jax_kernels.envs.two_panda import contact_touching, pads_grasp

    env = make_env("two_robot_pick_cube", episode_length=6, held_start_fraction=1.0)
    assert env.grasp_check == "force_direction"
    data = jax.jit(env.reset)(jax.random.PRNGKey(3)).data
    pads, cube = env.right.pad_geoms, env.cube_geom
    forward = jax.jit(lambda d: mjx.forward(env.model.mjx_model, d))

    # The same hand with its fingers shut, the cube moved under the pads, 2 mm into them.
    c, fingers = env.cube_qpos, env.right.qpos[7:]
    qpos = data.qpos.at[fingers].set(0.0)
    pad_pos = mjx.kinematics(env.model.mjx_model, data.replace(qpos=qpos)).geom_xpos[pads]
    pad_radius = float(env.model.mj_model.geom_size[int(pads[0]), 0])
    below = jnp.array([*pad_pos[:, :2].mean(axis=0), pad_pos[:, 2].min() - pad_radius - CUBE_HALF + 0.002])
    pressed = forward(data.replace(qpos=qpos.at[c : c + 3].set(below)))
    touching = [bool(contact_touching(pressed, int(p), cube)) for p in pads]
    pushes = [float(contact_impulse(pressed, int(p), cube, 1.0)) for p in pads]
    assert all(touching) and min(pushes) > 0.0, (touching, pushes)
    assert not bool(pads_grasp(pressed, pads, cube, min_force=0.0))  # the direction, not the force
    assert not bool(env.right_grasping(pressed))
    # The old flag, as a config with `task.grasp_check = "pads_touching"` builds it, says grasped.
    old = _make_task({"task": {"name": "two_robot_pick_cube", "episode_length": 6, "grasp_check": "pads_touching"}})
    assert old.grasp_check == "pads_touching" and bool(old.right_grasping(pressed))
    with pytest.raises(ValueError, match="grasp_check"):
        PickCubeEnv(grasp_check="pads")


def test_make_env_builds_each_task_once_per_set_of_arguments(pick_cube_env):
    """The trainers and phases of one process share an env (and its traced MJX step)
    exactly when they ask for the same task with the same arguments."""
    from jax_kernels.envs import make_env

    assert make_env("two_robot_pick_cube", episode_length=6) is pick_cube_env
    other = make_env("two_robot_pick_cube", episode_length=7)
    assert other is not pick_cube_env and other.episode_length == 7
    assert make_env("two_robot_pick_cube", episode_length=6, physics_precision=None) is not pick_cube_env
