"""Env core: reset/step shapes, expert success, NaN handling, bad input, splits, rendering."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.env import SCENE_JITTER_MAX, SEEN_SCENE, UNSEEN_SCENES, EnvConfig, make_env


@pytest.fixture(scope="module")
def env(reach_env):
    return reach_env  # session-scoped (conftest.py): shared with other test files


@pytest.fixture(scope="module")
def fns(reach_fns):
    return reach_fns  # jit(vmap(reset)), jit(vmap(step)): compiled once per session


def test_bad_input_errors(env):
    with pytest.raises(ValueError, match="unknown task family"):
        make_env("fly/red")
    with pytest.raises(ValueError, match="unknown colour"):
        make_env("reach/mauve")
    with pytest.raises(ValueError, match="unknown split"):
        make_env("reach", "unseen")
    with pytest.raises(ValueError, match="image_size"):
        EnvConfig(image_size=0)
    with pytest.raises(ValueError, match="timestep"):
        EnvConfig(ctrl_dt=0.5, n_substeps=1)
    with pytest.raises(ValueError, match="camera"):
        make_env("reach", cfg=EnvConfig(render=False, cameras=("side",)))
    s = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        jax.eval_shape(env.step, s, jnp.zeros(3))
    with pytest.raises(TypeError, match="floating"):
        jax.eval_shape(env.step, s, jnp.zeros(4, jnp.int32))


def test_reset_step_expert_nan(env, fns):
    reset, step = fns
    s = reset(jax.random.split(jax.random.PRNGKey(0), 3))
    assert s.obs["front"].shape == (3, 64, 64, 3) and s.obs["front"].dtype == jnp.uint8
    assert s.obs["state"]["target_pos"].shape == (3, 3)
    assert s.info["geom_rgba"].shape == (3, env.mj_model.ngeom, 4)
    assert np.all(np.asarray(s.info["task"]["colour_ids"][:, 0]) == 0)  # reach/red: target red
    assert not np.any(s.done) and np.all(s.step_count == 0)

    # env 1 gets NaN actions; env 2 gets a NaN injected into its physics state.
    s = s.replace(data=s.data.replace(qvel=s.data.qvel.at[2, 0].set(jnp.nan)))
    es = jax.vmap(lambda _: env.expert_init())(jnp.arange(3))
    succ_step = np.full(3, -1)
    for t in range(env.episode_length):
        a, es = jax.vmap(env.expert)(s.obs["state"], es)
        a = a.at[1].set(jnp.nan)
        s = step(s, a)
        assert not np.any(np.isnan(np.asarray(s.data.qpos)))
        if t == 0:
            assert bool(s.info["nan"][2]) and bool(s.done[2]) and not bool(s.success[2])
            assert bool(s.info["nan_action"][1]) and not bool(s.info["nan_action"][0])
        succ_step[(succ_step < 0) & np.asarray(s.success)] = t
        if bool(s.done[0]):
            break
    assert bool(s.success[0]) and bool(s.done[0]), "the scripted expert should reach the target"
    ee, tgt = np.asarray(s.obs["state"]["ee_pos"][0]), np.asarray(s.obs["state"]["target_pos"][0])
    assert np.linalg.norm(ee - tgt) < 0.03
    assert int(s.step_count[2]) == 1  # frozen after the NaN ended it
    assert not bool(s.success[1])  # zero actions: stays put
    # done is sticky: one more step changes nothing for finished envs
    s2 = step(s, jnp.zeros((3, 4)))
    np.testing.assert_array_equal(s2.data.qpos[0], s.data.qpos[0])
    assert int(s2.step_count[0]) == int(s.step_count[0])


def test_splits_change_scene_colours_and_instruction():
    seen = make_env("reach", "seen", EnvConfig(render=False))
    unseen = make_env("reach", "unseen-scene", EnvConfig(render=False))
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    g = seen._scene_gids
    r_seen = jax.vmap(lambda k: seen._geom_rgba(k, jnp.zeros(3, jnp.int32)))(keys)
    r_unseen = jax.vmap(lambda k: unseen._geom_rgba(k, jnp.zeros(3, jnp.int32)))(keys)
    np.testing.assert_allclose(r_seen[:, g], np.broadcast_to(SEEN_SCENE, (4, 3, 4)))
    assert not np.any(np.all(np.isclose(r_unseen[:, g], SEEN_SCENE), axis=(1, 2)))
    # sample_task (what evaluation plans instructions with) = the layout reset draws
    tinfo = jax.vmap(unseen.sample_task)(keys)
    reset_task = jax.jit(jax.vmap(unseen.reset))(keys).info["task"]
    jax.tree_util.tree_map(np.testing.assert_array_equal, tinfo, reset_task)
    info = {"task": {"colour_ids": np.array([2, 0, 1])}}
    text = seen.instruction(info, np.random.default_rng(0))
    assert "blue" in text and "red" not in text


def test_scene_jitter_randomises_the_seen_scene_only():
    """EnvConfig.scene_jitter: per-episode scene colours within the bound of the seen palette and
    never within reach of an unseen one; object colours, the unseen split and evaluation's envs
    unchanged."""
    from hirt_jax.evaluate import _default_env_factory

    plain = make_env("reach", "seen", EnvConfig(render=False))
    cfg = EnvConfig(render=False, scene_jitter=SCENE_JITTER_MAX)
    jit = make_env("reach", "seen", cfg)
    keys = jax.random.split(jax.random.PRNGKey(5), 16)
    ids = jnp.array([2, 0, 1], jnp.int32)
    r_plain = np.asarray(jax.vmap(lambda k: plain._geom_rgba(k, ids))(keys))
    r_jit = np.asarray(jax.vmap(lambda k: jit._geom_rgba(k, ids))(keys))
    g = jit._scene_gids
    others = np.setdiff1d(np.arange(r_jit.shape[1]), g)
    np.testing.assert_array_equal(r_jit[:, others], r_plain[:, others])  # objects, robot: untouched
    off = r_jit[:, g] - SEEN_SCENE
    assert np.abs(off).max() <= SCENE_JITTER_MAX + 1e-6 and np.all(off[..., 3] == 0)
    assert len({tuple(np.round(x, 4).ravel()) for x in r_jit[:, g]}) == len(keys)  # one scene per episode
    gap = min(np.abs(u - SEEN_SCENE).max() for u in UNSEEN_SCENES) - SCENE_JITTER_MAX
    assert gap >= 0.09, gap
    unseen = make_env("reach", "unseen-scene", EnvConfig(render=False, scene_jitter=SCENE_JITTER_MAX))
    scenes = np.asarray(jax.vmap(lambda k: unseen._geom_rgba(k, ids))(keys))[:, g]
    assert all(any(np.allclose(x, u) for u in UNSEEN_SCENES) for x in scenes)
    assert "scene_jitter" not in EnvConfig().to_dict() and cfg.to_dict()["scene_jitter"] == SCENE_JITTER_MAX
    assert _default_env_factory(cfg.to_dict())("reach", "seen").cfg.scene_jitter == 0.0
    with pytest.raises(ValueError, match="scene_jitter=0.2 must be a number in"):
        EnvConfig(scene_jitter=0.2)


def test_render_uses_per_env_colours():
    env = make_env("reach/blue", "seen", EnvConfig(image_size=24))
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), 2))
    for cam in ("front", "wrist"):
        img = np.asarray(s.obs[cam])
        assert img.shape == (2, 24, 24, 3) and img.dtype == np.uint8
        assert img.std() > 5, f"{cam} image looks blank"
    # a blue-ish pixel (the target disc) must appear in the front view of every env
    f = np.asarray(s.obs["front"]).astype(int)
    blue = (f[..., 2] > f[..., 0] + 60) & (f[..., 2] > f[..., 1] + 40)
    assert blue.reshape(2, -1).any(axis=1).all()


def test_table_front_view_shows_the_objects_larger_and_keeps_the_wrist_view():
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    obs = {}
    for view in ("scene", "table"):
        env = make_env("reach/blue", "seen", EnvConfig(image_size=32, front_view=view))
        obs[view] = jax.jit(jax.vmap(env.reset))(keys).obs
    np.testing.assert_array_equal(obs["scene"]["wrist"], obs["table"]["wrist"])

    def blue_pixels(front):
        f = np.asarray(front).astype(int)
        return int(((f[..., 2] > f[..., 0] + 60) & (f[..., 2] > f[..., 1] + 40)).sum())

    assert blue_pixels(obs["table"]["front"]) > 2 * blue_pixels(obs["scene"]["front"]) > 0
    assert "front_view" not in EnvConfig().to_dict()  # recordings at the default keep their hash
    assert EnvConfig(front_view="table").to_dict()["front_view"] == "table"
    with pytest.raises(ValueError, match="front_view='top' must be one of scene, table"):
        EnvConfig(front_view="top")


def test_a_checkpoints_front_view_reaches_its_evaluation_envs():
    # Evaluation builds its envs from a checkpoint's env_config (its demos' EnvConfig.to_dict),
    # front view included.
    from hirt_jax.evaluate import _default_env_factory

    cfg = EnvConfig(image_size=16, render=False, front_view="table")
    env = _default_env_factory(cfg.to_dict())("reach", "seen")
    assert env.cfg == cfg and "0.92 0.26 0.48" in env.xml
