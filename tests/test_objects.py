"""YCB catalog (stable ids, real masses), per-env objects in one model, the randomisation ramp."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from conftest import HISTORY_LENGTH, PICK_YCB_EPISODE

from jax_kernels.envs.objects import ramp
from mjx_scenes.ycb import BY_NAME, CATALOG, CATEGORIES, catalog_arrays, catalog_fingerprint


def test_catalog_has_30_plus_objects_with_stable_explicit_ids():
    assert len(CATALOG) >= 30
    ids = [o.object_id for o in CATALOG]
    assert len(set(ids)) == len(ids)
    # Pinned: renumbering would silently break every checkpoint.
    assert BY_NAME["002_master_chef_can"].object_id == 0
    assert BY_NAME["011_banana"].object_id == 9
    assert BY_NAME["077_rubiks_cube"].object_id == 38
    assert CATEGORIES["ball"] == 8 and BY_NAME["056_tennis_ball"].category_id == 8
    assert catalog_fingerprint() == "5d986329fe15663b"


@pytest.mark.parametrize("name", ["003_cracker_box", "011_banana", "013_apple", "005_tomato_soup_can"])
def test_nominal_mass_is_real_mass_and_inertia_matches_mujoco(name):
    obj = BY_NAME[name]
    arrays = catalog_arrays([obj.object_id])
    assert arrays["mass"][0] == pytest.approx(obj.mass_kg)
    # MuJoCo's own inertia for the same primitive, density = real mass / volume.
    size = " ".join(f"{x:.6f}" for x in obj.size)
    quat = ' quat="0.7071068 0 0.7071068 0"' if obj.primitive == "capsule" else ""
    xml = (
        f'<mujoco><worldbody><body><freejoint/><geom type="{obj.primitive}" size="{size}"{quat} '
        f'density="{obj.mass_kg / obj.volume()}"/></body></worldbody></mujoco>'
    )
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.body_mass[1] == pytest.approx(obj.mass_kg, rel=1e-4)
    # MuJoCo stores principal axes (sorted); compare as multisets.
    np.testing.assert_allclose(sorted(m.body_inertia[1]), sorted(obj.unit_inertia() * obj.mass_kg), rtol=1e-3)


def test_ramp_follows_algorithm_1():
    assert ramp(1.0, 0.5, 5.0, 0.0) == (1.0, 1.0)
    assert ramp(1.0, 0.5, 5.0, 0.5) == (0.75, 3.0)
    assert ramp(1.0, 0.5, 5.0, 1.0) == (0.5, 5.0)


def test_draws_stay_in_the_ramped_ranges(pick_ycb_env):
    table = pick_ycb_env.objects
    keys = jax.random.split(jax.random.PRNGKey(0), 2000)
    for beta in (0.0, 0.5, 1.0):
        draws = jax.jit(jax.vmap(lambda k: table.draw(k, beta)))(keys)
        for name, (default, lo, hi) in table.ranges.items():
            values = np.asarray(getattr(draws, name))
            rlo, rhi = ramp(default, lo, hi, beta)
            assert values.min() >= rlo - 1e-6 and values.max() <= rhi + 1e-6, (name, beta)
            if beta == 1.0:
                assert values.min() < rlo + 0.1 * (rhi - rlo) and values.max() > rhi - 0.1 * (rhi - rlo)
        mass = np.asarray(draws.mass)
        real = np.asarray(table.arrays["mass"])[np.asarray(draws.index)]
        np.testing.assert_allclose(mass, real * np.asarray(draws.density) * np.asarray(draws.scale) ** 3, rtol=1e-5)
    assert len(np.unique(np.asarray(draws.object_id))) == table.num_objects


def test_different_objects_rest_at_different_heights(pick_ycb_env, ycb_batched):
    """One compiled model, four envs, four balls dropped from 15 cm: each settles at its own radius."""
    reset, step = ycb_batched
    table = pick_ycb_env.objects
    names = ["058_golf_ball", "057_racquetball", "056_tennis_ball", "014_lemon"]
    ids = list(np.asarray(table.arrays["object_id"]))
    index = jnp.array([ids.index(BY_NAME[n].object_id) for n in names])
    state = reset(jax.random.split(jax.random.PRNGKey(7), 4))
    draws = jax.vmap(lambda k, i: table.draw(k, 0.0, i))(jax.random.split(jax.random.PRNGKey(8), 4), index)
    c = pick_ycb_env.cube_qpos
    qpos = state.data.qpos.at[:, c + 2].set(0.15)
    state = state.replace(data=state.data.replace(qpos=qpos), task=state.task.replace(obj=draws))
    for _ in range(20):
        state = step(state, jnp.zeros((4, 16)))
    assert not np.any(np.asarray(state.done))
    z = np.asarray(state.data.xpos[:, pick_ycb_env.object_body, 2])
    radii = np.array([BY_NAME[n].size[0] for n in names])
    np.testing.assert_allclose(z, radii, atol=2e-3)
    assert len(set(np.round(z, 3).tolist())) == 4, z


def test_pick_ycb_shapes_finite_rollout_and_success(pick_ycb_env, ycb_batched):
    reset, step = ycb_batched
    state = reset(jax.random.split(jax.random.PRNGKey(8), 4))
    assert state.obs.shape == (4, 68)
    priv = jax.vmap(pick_ycb_env.privileged)(state.data, state.task)
    assert priv.shape == (4, 11)
    key = jax.random.PRNGKey(9)
    for _ in range(60):
        key, k = jax.random.split(key)
        state = step(state, jax.random.uniform(k, (4, 16), minval=-1, maxval=1))
        assert np.all(np.isfinite(np.asarray(state.obs)))
        assert not np.any(np.asarray(state.success))
    # Scripted goal state: the object held at the goal (placed there, static arms) succeeds.
    c = pick_ycb_env.cube_qpos
    goal = jnp.array([0.0, 0.15, 0.06])
    state = reset(jax.random.split(jax.random.PRNGKey(10), 4))
    qpos = state.data.qpos.at[:2, c : c + 3].set(goal)
    task = state.task.replace(goal=jnp.broadcast_to(goal, (4, 3)))
    state = state.replace(data=state.data.replace(qpos=qpos), task=task)
    nxt = step(state, jnp.zeros((4, 16)))
    assert np.asarray(nxt.success).tolist() == [True, True, False, False]


def test_proprioception_history_holds_the_last_steps_oldest_first(pick_ycb_env, ycb_batched):
    HISTORY_LENGTH = pick_ycb_env.history_length
    assert HISTORY_LENGTH >= 2
    reset, step = ycb_batched
    state = reset(jax.random.split(jax.random.PRNGKey(11), 4))
    assert state.history.shape == (4, HISTORY_LENGTH, 56 + 16)
    assert not np.any(np.asarray(state.history))
    key = jax.random.PRNGKey(12)
    rows = []
    for _ in range(HISTORY_LENGTH + 2):
        key, k = jax.random.split(key)
        # Out-of-range actions are stored as applied (clipped to [-1, 1]).
        action = jax.random.uniform(k, (4, 16), minval=-1.5, maxval=1.5)
        state = step(state, action)
        rows.append(np.concatenate([np.asarray(state.obs)[:, :56], np.clip(np.asarray(action), -1, 1)], axis=1))
        if len(rows) == 2:
            hist = np.asarray(state.history)
            assert not np.any(hist[:, :-2]), "rows before the episode's first steps stay zero"
            np.testing.assert_allclose(hist[:, -2:], np.stack(rows, axis=1), atol=1e-6)
    np.testing.assert_allclose(np.asarray(state.history), np.stack(rows[-HISTORY_LENGTH:], axis=1), atol=1e-6)
    # An auto-reset starts the next episode with an empty history.
    done = step(state.replace(step_count=jnp.full(4, pick_ycb_env.episode_length - 1, jnp.int32)), jnp.zeros((4, 16)))
    assert np.all(np.asarray(done.done))
    assert not np.any(np.asarray(done.history))


def test_pick_ycb_pushed_starts_move_only_the_object_across(ycb_batched):
    """`task.pushed_start_fraction` on Pick YCB (the handover of issue 4): the object spawns
    across the midline; everything else in the reset is the default draw."""
    from jax_kernels.envs import make_env
    from jax_kernels.envs.pick_cube import CUBE_X, PUSHED_START_Y

    reset, _ = ycb_batched
    keys = jax.random.split(jax.random.PRNGKey(12), 4)
    env = make_env(
        "two_robot_pick_ycb",
        episode_length=PICK_YCB_EPISODE,
        history_length=HISTORY_LENGTH,
        pushed_start_fraction=1.0,
    )
    pushed = np.asarray(jax.vmap(env.reset)(keys).data.qpos)
    default = np.asarray(reset(keys).data.qpos)
    c = env.cube_qpos
    assert np.all((pushed[:, c + 1] >= PUSHED_START_Y[0]) & (pushed[:, c + 1] <= PUSHED_START_Y[1]))
    assert np.all((pushed[:, c] >= CUBE_X[0]) & (pushed[:, c] <= CUBE_X[1]))
    assert np.all(default[:, c + 1] < 0.0)
    rest = np.ones(pushed.shape[1], bool)
    rest[c : c + 2] = False
    np.testing.assert_array_equal(pushed[:, rest], default[:, rest])


def test_pick_ycb_held_starts_hold_every_kind_of_object_in_the_shut_hand(ycb_batched):
    """`task.held_start_fraction` on Pick YCB: the reset hangs the drawn object between the
    shut right pads over the pushed-start box (centred on the TCP, the pads across its
    narrowest side). With every joint held and the gripper shut, MJX keeps each kind of
    object (box, cylinder, sphere, lying capsule; the lightest, a 13 g cup, included) held
    in the air under the force check: the finger armature's stiff grip, no squeezing out."""
    from jax_kernels.envs import make_env
    from jax_kernels.envs.pick_cube import PUSHED_START_Y
    from jax_kernels.envs.pick_ycb import HELD_FINGER_SLACK, PickYcbEnv

    _, step = ycb_batched
    env = make_env(
        "two_robot_pick_ycb", episode_length=PICK_YCB_EPISODE, history_length=HISTORY_LENGTH, held_start_fraction=1.0
    )
    starts = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 128))
    c, right = env.cube_qpos, env.right
    obj = np.asarray(starts.data.qpos[:, c : c + 3])
    held = obj[:, 2] > np.asarray(starts.task.obj.half_height) + 0.02
    # At scale 1 only rows too low for the tallest boxes keep the ordinary start.
    assert held.mean() >= 0.9, held.mean()
    tcp = np.asarray(starts.data.site_xpos[:, right.tcp_site])
    np.testing.assert_allclose(obj[held, :2], tcp[held, :2], atol=1e-5)
    assert np.all((obj[held, 1] >= PUSHED_START_Y[0]) & (obj[held, 1] <= PUSHED_START_Y[1]))
    ids = np.asarray(starts.task.obj.object_id)
    names = ["004_sugar_box", "005_tomato_soup_can", "012_strawberry", "056_tennis_ball",
             "048_hammer", "065-a_cups", "061_foam_brick", "077_rubiks_cube"]  # fmt: skip
    chosen = [int(np.flatnonzero(held & (ids == BY_NAME[n].object_id))[0]) for n in names]
    width = {"004_sugar_box": 0.049, "005_tomato_soup_can": 0.069, "012_strawberry": 0.046, "056_tennis_ball": 0.068}
    opening = np.asarray(jax.vmap(lambda d: env.finger_opening(d, right))(starts.data))
    for n, e in zip(names, chosen):
        if n in width:
            np.testing.assert_allclose(opening[e], width[n] + 2 * HELD_FINGER_SLACK, atol=1e-6)
    shut = jnp.zeros((4, 16)).at[:, 15].set(-1.0)  # every joint held, the right gripper shut
    for batch in (chosen[:4], chosen[4:]):
        state = jax.tree.map(lambda x: x[np.array(batch)], starts)

        def below_tcp(s):  # the object's height under the TCP (the arm itself sags a little)
            return np.asarray(s.data.site_xpos[:, right.tcp_site, 2] - s.data.qpos[:, c + 2])

        start = below_tcp(state)
        for _ in range(20):  # one second
            state = step(state.replace(step_count=jnp.zeros(4, jnp.int32)), shut)
        grasped = np.asarray(jax.vmap(lambda d, t: env.grasping(d, t, right))(state.data, state.task))
        slipped = below_tcp(state) - start
        assert grasped.all(), (batch, grasped)
        assert np.all(np.abs(slipped) < 0.01), slipped
    with pytest.raises(ValueError, match="held_start_fraction"):
        PickYcbEnv(held_start_fraction=-0.5)
