"""Third-person RGB renders and the cylinder-aware ray caster (CPU, no OpenGL)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from jax_kernels.envs.raycast import RayCaster, ray_cylinder
from mjx_scenes.ycb import BY_NAME


@pytest.mark.parametrize(
    "pnt, vec, expected",
    [
        ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), 0.7),  # side
        ((0.0, 0.0, 2.0), (0.0, 0.0, -1.0), 1.5),  # top cap
        ((0.1, 0.1, -1.0), (0.0, 0.0, 1.0), 0.5),  # bottom cap
        ((1.0, 0.0, 0.6), (-1.0, 0.0, 0.0), np.inf),  # passes above the top
        ((1.0, 1.0, 0.0), (0.0, 1.0, 0.0), np.inf),  # parallel, outside
    ],
)
def test_ray_cylinder_matches_geometry(pnt, vec, expected):
    dist = float(ray_cylinder(jnp.array([0.3, 0.5]), jnp.array(pnt), jnp.array(vec)))
    assert dist == pytest.approx(expected, abs=1e-5)


def test_caster_sees_a_cylinder_object_that_mjx_ray_skips(pick_ycb_env, ycb_batched):
    env = pick_ycb_env
    reset, _ = ycb_batched
    state = jax.tree.map(lambda x: x[0], reset(jax.random.split(jax.random.PRNGKey(3), 4)))
    index = env.objects.arrays["object_id"].tolist().index(BY_NAME["005_tomato_soup_can"].object_id)
    obj = env.objects.draw(jax.random.PRNGKey(0), 0.0, index=index)
    task = state.task.replace(obj=obj)
    m = env.mjx_model_for(task)
    c = env.cube_qpos
    qpos = state.data.qpos.at[c : c + 3].set(jnp.array([-0.2, 0.0, obj.half_height])).at[c + 3 : c + 7].set(jnp.array([1.0, 0, 0, 0]))
    data = mjx.kinematics(m, state.data.replace(qpos=qpos))
    origin, down = jnp.array([-0.2, 0.0, 0.5]), jnp.array([0.0, 0.0, -1.0])
    dist, geom = RayCaster(env.model.mj_model).cast(m, data, origin, down)
    assert int(geom) == int(obj.active_geom)
    assert float(dist) == pytest.approx(0.5 - 2 * float(obj.half_height), abs=1e-4)
    plain_dist, plain_geom = mjx.ray(m, data, origin, down)
    assert int(plain_geom) != int(obj.active_geom)  # mjx.ray goes through it to the table


def test_caster_hits_the_infinite_table_plane_anywhere_as_mjx_ray_does(pick_cube_env, batched):
    # The caster gives infinite planes a finite half-size (10 km) for `mjx.ray`, so that a
    # ray batch from a constant pose does not make XLA fold the in-rectangle test over the
    # whole batch (16 s a fold at 8,192 envs); hits and misses must stay those of the plane.
    env = pick_cube_env
    reset, _ = batched
    data = jax.tree.map(lambda x: x[0], reset(jax.random.split(jax.random.PRNGKey(0), 4))).data
    m = env.model.mjx_model
    table = env.model.mj_model.geom("table").id
    caster = RayCaster(env.model.mj_model)
    assert caster.infinite_planes.tolist() == [table]
    down, up = jnp.array([0.0, 0.0, -1.0]), jnp.array([0.0, 0.0, 1.0])
    for origin, vec, expected_dist, expected_geom in [
        ((50.0, -40.0, 0.7), down, 0.7, table),  # far past the table top and any scene geom
        ((3.0, 0.0, 0.5), jnp.array([0.6, 0.0, -0.8]), 0.625, table),  # slanted
        ((50.0, -40.0, 0.7), up, -1.0, -1),  # away from the plane: no hit
    ]:
        dist, geom = jax.jit(caster.cast)(m, data, jnp.array(origin), vec)
        plain_dist, plain_geom = mjx.ray(m, data, jnp.array(origin), vec)
        assert (int(geom), int(plain_geom)) == (expected_geom, expected_geom)
        assert float(dist) == pytest.approx(expected_dist, abs=1e-5)
        assert float(plain_dist) == pytest.approx(expected_dist, abs=1e-5)


@pytest.fixture(scope="module")
def camera_and_render(pick_cube_env):
    cam = pick_cube_env.scene_camera(width=64, height=48)
    return cam, jax.jit(lambda s: cam.render_with_ids(pick_cube_env.mjx_model_for(s.task), s.data))


def test_third_person_render_shows_the_cube_where_it_projects(pick_cube_env, batched, camera_and_render):
    cam, render = camera_and_render
    reset, _ = batched
    state = jax.tree.map(lambda x: x[0], reset(jax.random.split(jax.random.PRNGKey(6), 4)))
    image, ids = render(state)
    assert image.shape == (48, 64, 3) and image.dtype == jnp.uint8
    cube = np.asarray(state.data.qpos[pick_cube_env.cube_qpos : pick_cube_env.cube_qpos + 3])
    row, col = cam.project(cube)
    assert 0 <= row < 48 and 0 <= col < 64
    # The cube's pixel (or a neighbour, for the pixel grid) shows the cube, and it is red.
    window = np.asarray(ids)[max(row - 1, 0) : row + 2, max(col - 1, 0) : col + 2]
    assert pick_cube_env.cube_geom in window
    r, g, b = np.asarray(image)[np.asarray(ids) == pick_cube_env.cube_geom].mean(axis=0)
    assert r > 1.5 * g and r > 1.5 * b
    assert np.any(np.asarray(ids) == -1), "the sky is in view above the table"
    # Moving the cube changes the picture; the same state renders identically.
    c = pick_cube_env.cube_qpos
    moved = state.replace(data=mjx.kinematics(pick_cube_env.model.mjx_model, state.data.replace(qpos=state.data.qpos.at[c + 1].add(0.2))))
    assert not np.array_equal(np.asarray(render(moved)[0]), np.asarray(image))
    np.testing.assert_array_equal(np.asarray(render(state)[0]), np.asarray(image))


def test_a_render_snapshot_reproduces_the_state_and_encodes_to_png(pick_ycb_env, ycb_batched):
    """Preference queries render stored snapshots (qpos, mocap, task), not live states."""
    import zlib

    from jax_kernels.preference.trainer import encode_png

    env = pick_ycb_env
    reset, step = ycb_batched
    states = reset(jax.random.split(jax.random.PRNGKey(5), 4))
    states = step(states, jnp.full((4, env.spec.action_size), 0.5))
    state = jax.tree.map(lambda x: x[1], states)
    camera = env.scene_camera(24, 24, shadows=False)

    # One program (run eagerly, the MJX calls would compile op by op).
    @jax.jit
    def live_and_again(state):
        # A stepped state's positions are one physics substep behind its qpos: refresh them.
        state = state.replace(data=mjx.kinematics(env.mjx_model_for(state.task), state.data))
        return env.render_rgb(camera, state), env.render_from_snapshot(camera, env.render_snapshot(state))

    live, again = (np.asarray(x) for x in live_and_again(state))
    assert np.abs(live.astype(int) - again.astype(int)).max() <= 1
    png = encode_png(again)
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and png[12:16] == b"IHDR"
    # The IDAT payload decompresses to the filter byte + RGB of every row.
    idat = png.index(b"IDAT")
    length = int.from_bytes(png[idat - 4 : idat], "big")
    raw = zlib.decompress(png[idat + 4 : idat + 4 + length])
    rows = np.frombuffer(raw, np.uint8).reshape(24, 1 + 24 * 3)
    assert np.all(rows[:, 0] == 0)
    np.testing.assert_array_equal(rows[:, 1:].reshape(24, 24, 3), again)
