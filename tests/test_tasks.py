"""Task families: colour/split draws, instructions, and a small expert check.

The expert check is the CI-sized version of `python -m envs_mjx.check_experts`: 4
episodes per family, physics only (no rendering), each family must succeed on all but at
most one (the full 200-episode run asks for >= 90%)."""

import numpy as np
import pytest
import jax

from envs_mjx.tasks import FAMILIES, episode_counts, episodes_meta, parse_task
from envs_mjx.tasks import _common as C

MINE = ("button", "pick_place", "dynamic_pick", "dynamic_reach")


def test_registered_and_listed():
    from envs_mjx.tasks import describe

    text = describe()
    for f in MINE:
        assert f in FAMILIES and f in text
        assert len(FAMILIES[f].instruction_templates) >= 3


def test_episode_counts_give_one_count_or_more_to_named_families():
    tasks = ["reach", "push", "pick_place/red/green", "pick_place"]
    assert episode_counts(tasks, 5) == dict.fromkeys(tasks, 5)
    got = episode_counts(tasks, "5, push=9, pick_place=7, pick_place/red/green=8, button=3")
    assert got == {"reach": 5, "push": 9, "pick_place/red/green": 8, "pick_place": 7}  # task beats family
    assert episodes_meta(got) == got and episodes_meta(episode_counts(tasks, "4")) == 4
    for bad, words in (
        ("lots", "want N or N,FAMILY=M"),
        ("5,push", "want N or N,FAMILY=M"),
        ("5,push=3,push=4", "push is named twice"),
        (True, "want N or N,FAMILY=M"),
        ("5,psh=3", "unknown task family 'psh'"),
        ("0", "every task asks for 0"),
        ("5,push=-1", "push asks for -1"),
    ):
        with pytest.raises(ValueError, match=words):
            episode_counts(tasks, bad)


@pytest.mark.parametrize("split", ["seen", "unseen-scene", "unseen-combo"])
def test_colour_pairings_follow_split(split):
    args = parse_task("pick_place")
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    ids = np.asarray(jax.vmap(lambda k: C.sample_colours(k, args, split, 4))(keys))
    assert all(len(set(r)) == 4 for r in ids)  # all distinct: a wrong-colour object is present
    held = np.array([C.held_out(a, b) for a, b in ids[:, :2]])
    assert held.all() if split == "unseen-combo" else not held.any()


def test_fixed_colours_honoured():
    args = parse_task("pick_place/red/green")
    ids = np.asarray(C.sample_colours(jax.random.PRNGKey(1), args, "seen", 4))
    assert tuple(ids[:2]) == (0, 1)
    args = parse_task("button/blue")
    ids = np.asarray(
        jax.vmap(lambda k: C.sample_colours(k, args, "seen", 3))(jax.random.split(jax.random.PRNGKey(2), 16))
    )
    assert (ids[:, 0] == 2).all()


def test_instruction_uses_target_colour():
    fam = FAMILIES["pick_place"]()
    rng = np.random.default_rng(0)
    s = fam.instruction({"colour_ids": np.array([3, 4, 0, 1])}, rng)
    assert "yellow" in s and "purple" in s and "red" not in s


@pytest.mark.parametrize("task", [pytest.param(t, marks=() if t == "button" else pytest.mark.slow) for t in MINE])
def test_expert_small(task):
    from envs_mjx.check_experts import check_task

    r = check_task(task, "seen", episodes=4, batch=4, seed_base=0)
    assert r["success_rate"] >= 0.75, r
    assert r["mean_length"] < FAMILIES[task].episode_length


def test_dynamic_motion_follows_env_ctrl_dt():
    """Moving targets advance velocity * ctrl_dt per control step at any configured rate."""
    from envs_mjx.env import EnvConfig, make_env

    for dt in (0.05, 0.1):
        env = make_env("dynamic_reach", "seen", EnvConfig(ctrl_dt=dt, n_substeps=10, render=False))
        fam = env.family
        assert fam.ctrl_dt == dt
        info = fam.sample(jax.random.PRNGKey(0), env.args, "seen", env.mj_model)
        moved = np.asarray(fam._balls(info, 4) - fam._balls(info, 0))
        np.testing.assert_allclose(moved, np.asarray(info["vel"]) * 4 * dt, rtol=1e-5, atol=1e-7)


def test_object_speed_scales_the_drawn_motion_and_zero_holds_objects_still():
    """EnvConfig.object_speed multiplies the moving tasks' drawn velocities (0: objects still);
    a default config's dict (recordings' meta and hashes) does not name it."""
    from envs_mjx.env import EnvConfig, make_env

    for task in ("dynamic_reach", "dynamic_pick"):
        vels = {}
        for speed in (1.0, 0.5, 0.0):
            env = make_env(task, "seen", EnvConfig(object_speed=speed, render=False))
            info = env.family.sample(jax.random.PRNGKey(3), env.args, "seen", env.mj_model)
            vels[speed] = np.asarray(info["vel"])
        assert np.abs(vels[1.0]).max() > 0.005
        np.testing.assert_allclose(vels[0.5], 0.5 * vels[1.0], rtol=1e-5, atol=1e-8)
        np.testing.assert_array_equal(vels[0.0], 0.0)
    env = make_env("dynamic_reach", "seen", EnvConfig(object_speed=0.0, render=False))
    info = env.family.sample(jax.random.PRNGKey(3), env.args, "seen", env.mj_model)
    np.testing.assert_array_equal(np.asarray(env.family._balls(info, 30)), np.asarray(env.family._balls(info, 0)))
    assert "object_speed" not in EnvConfig().to_dict() and EnvConfig(object_speed=0.0).to_dict()["object_speed"] == 0
    for bad in (-1.0, True, "fast"):
        with pytest.raises(ValueError, match="object_speed"):
            EnvConfig(object_speed=bad)
