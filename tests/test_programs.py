"""The persistent program cache (`jax_kernels.programs`): a program traced and exported by one
process is what a later process with the same fingerprint calls, without tracing it again."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_kernels import programs
from jax_kernels.programs import PersistentProgram


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setattr(programs, "cache_directory", lambda: tmp_path)
    return tmp_path


def _step(state, action):
    """A stand-in for an env step: a dict state in, the same structure out."""
    pos = state["pos"] + 0.1 * jnp.tanh(action) @ state["gain"]
    return {"pos": pos, "gain": state["gain"] * 0.99, "count": state["count"] + 1}


def _state(n=3):
    return {"pos": jnp.arange(2 * n, dtype=jnp.float32).reshape(n, 2), "gain": jnp.eye(2) * 1.5, "count": jnp.int32(0)}


def test_an_exported_program_is_reused_across_instances_and_computes_the_jitted_bits(cache_dir):
    action = jax.random.normal(jax.random.PRNGKey(0), (3, 2))
    first = PersistentProgram(_step, "toy-step", "fingerprint A")
    out = first(_state(), action)
    assert first.traced == 1 and len(list(cache_dir.glob("toy-step-*.program"))) == 1
    want = jax.jit(_step)(_state(), action)
    assert jax.tree.structure(out) == jax.tree.structure(want)
    for got, ref in zip(jax.tree.leaves(out), jax.tree.leaves(want)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    # Same signature again in this process: no new trace. Inside another jit: the same.
    first(out, action)
    jax.jit(lambda s, a: first(s, a))(out, action)
    assert first.traced == 1

    # A new instance with the same name and fingerprint stands for a new process: it loads.
    second = PersistentProgram(_step, "toy-step", "fingerprint A")
    again = second(_state(), action)
    assert second.traced == 0
    for got, ref in zip(jax.tree.leaves(again), jax.tree.leaves(out)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    # Another fingerprint or another shape is another program.
    other = PersistentProgram(_step, "toy-step", "fingerprint B")
    other(_state(), action)
    second(_state(4), jnp.zeros((4, 2)))
    assert other.traced == 1 and second.traced == 1
    assert len(list(cache_dir.glob("toy-step-*.program"))) == 3


def test_a_damaged_program_file_is_traced_again_and_replaced(cache_dir):
    action = jnp.ones((3, 2))
    want = PersistentProgram(_step, "toy-step", "f")(_state(), action)
    (path,) = cache_dir.glob("toy-step-*.program")
    path.write_bytes(b"torn")
    program = PersistentProgram(_step, "toy-step", "f")
    with pytest.warns(RuntimeWarning, match="unreadable"):
        got = program(_state(), action)
    assert program.traced == 1 and path.read_bytes() != b"torn"
    np.testing.assert_array_equal(np.asarray(got["pos"]), np.asarray(want["pos"]))
    assert PersistentProgram(_step, "toy-step", "f")(_state(), action)["count"] == 1


def test_writing_a_program_removes_files_unused_for_two_weeks(cache_dir):
    import os
    import time

    stale, recent = cache_dir / "old-step-0.program", cache_dir / "other-step-0.program"
    for path, age in ((stale, programs.STALE_AFTER_S + 60), (recent, programs.STALE_AFTER_S - 3600)):
        path.write_bytes(b"x")
        os.utime(path, (time.time() - age, time.time() - age))
    PersistentProgram(_step, "toy-step", "f")(_state(), jnp.ones((3, 2)))
    assert not stale.exists() and recent.exists()
    assert len(list(cache_dir.glob("toy-step-*.program"))) == 1


@pytest.mark.parametrize("fingerprint, switch", [("f", "0"), (None, None)], ids=["switched-off", "no-fingerprint"])
def test_switched_off_or_without_a_fingerprint_it_jits_the_function_and_writes_nothing(
    cache_dir, monkeypatch, fingerprint, switch
):
    if switch is not None:
        monkeypatch.setenv(programs.CACHE_ENV, switch)
    program = PersistentProgram(_step, "toy-step", fingerprint)
    out = program(_state(), jnp.ones((3, 2)))
    assert program.traced == 0 and not list(cache_dir.iterdir())
    np.testing.assert_array_equal(np.asarray(out["pos"]), np.asarray(jax.jit(_step)(_state(), jnp.ones((3, 2)))["pos"]))


def test_make_env_persists_the_batched_mjx_step_and_reset(pick_cube_env):
    """The tasks' batched reset and step are persistent programs named after the task; a
    fresh program with the env's fingerprint loads the one on disk (no trace) and steps
    the MJX scene to the same bits."""
    env = pick_cube_env
    assert isinstance(env.batched_step, PersistentProgram) and isinstance(env.batched_reset, PersistentProgram)
    states = env.batched_reset(jax.random.split(jax.random.PRNGKey(3), 2))
    actions = jnp.full((2, env.spec.action_size), 0.3)
    stepped = env.batched_step(states, actions)
    fresh = PersistentProgram(env.batched_step.fn, env.batched_step.name, env.batched_step.fingerprint)
    again = fresh(states, actions)
    assert fresh.traced == 0, "the env's program was not on disk"
    for got, ref in zip(jax.tree.leaves(again), jax.tree.leaves(stepped)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    assert np.abs(np.asarray(stepped.data.qpos) - np.asarray(states.data.qpos)).max() > 0


def test_make_env_neither_shares_nor_persists_an_env_whose_arguments_json_cannot_hold(pick_cube_env):
    """A numpy scalar (or array) has no exact JSON form, and its repr may be truncated: such
    an env gets no key, so it is built anew and its programs are never written to disk."""
    from jax_kernels.envs import make_env

    first = make_env("two_robot_pick_cube", episode_length=6, pushed_start_fraction=np.float32(0.25))
    second = make_env("two_robot_pick_cube", episode_length=6, pushed_start_fraction=np.float32(0.25))
    assert first is not second
    assert first.batched_step.fingerprint is None and first.batched_reset.fingerprint is None
    # JSON-native arguments still key one shared, persisted env.
    assert make_env("two_robot_pick_cube", episode_length=6) is pick_cube_env
    assert pick_cube_env.batched_step.fingerprint is not None


def test_the_task_listing_is_built_once_and_then_read_from_the_cache(cache_dir, monkeypatch):
    import jax_kernels.api as api

    listing = api.task_infos()
    stored = list(cache_dir.glob("task-infos-*.json"))
    assert len(stored) == 1 and {t["name"] for t in listing} >= {"two_robot_pick_cube", "two_robot_lift_ycb"}
    by_name = {t["name"]: t for t in listing}
    assert by_name["two_robot_pick_cube"]["action_size"] == api.make_env("two_robot_pick_cube").spec.action_size

    # A later process (here: the same one) reads the file and builds no env.
    def no_build():
        raise AssertionError("the listing was built again")

    monkeypatch.setattr(api, "_build_task_infos", no_build)
    assert api.task_infos() == listing
    # A torn file is built again (with a warning) and replaced.
    stored[0].write_text('[{"name": ')
    monkeypatch.undo()
    monkeypatch.setattr(programs, "cache_directory", lambda: cache_dir)
    monkeypatch.setattr(programs, "_warned", set())
    with pytest.warns(RuntimeWarning, match="unreadable"):
        assert api.task_infos() == listing
    assert json.loads(stored[0].read_text()) == listing
    # With the cache off nothing is read or written.
    stored[0].unlink()
    monkeypatch.setenv(programs.CACHE_ENV, "0")
    assert api.task_infos() == listing and not list(cache_dir.glob("*.json"))
