"""push / drawer_open / drawer_close task families: registration, layouts,
colours, instructions and success predicates, all host-side or on small jitted-free calls
(no env compile). The expert success rates are measured with
`python -m envs_mjx.check_experts --tasks push,drawer_open,drawer_close` (a compiled
rollout costs ~1-2 min per family on CPU, so no expert rollout runs here)."""

import numpy as np
import pytest
import jax
import jax.numpy as jnp

from envs_mjx.tasks import FAMILIES, parse_task
from envs_mjx.tasks import _common as C

MINE = ("push", "drawer_open", "drawer_close")


def _model(fam):
    import mujoco
    from envs_mjx import panda

    return mujoco.MjModel.from_xml_string(panda.build_scene_xml(fam.scene_xml()))


def test_registered_with_templates():
    for f in MINE:
        assert f in FAMILIES
        assert len(FAMILIES[f].instruction_templates) >= 3
    assert FAMILIES["push"].n_colour_args == 2
    assert parse_task("drawer_open/red").colours == (0,)


@pytest.mark.parametrize("task", MINE)
@pytest.mark.parametrize("split", ["seen", "unseen-combo"])
def test_sample_layout_and_colours(task, split):
    from envs_mjx import panda

    fam = FAMILIES[task]()
    m = _model(fam)
    fam.bind(m)
    args = parse_task(task)
    keys = jax.random.split(jax.random.PRNGKey(3), 32)
    info = jax.vmap(lambda k: fam.sample(k, args, split, m))(keys)
    assert info["qpos_objects"].shape == (32, m.nq - panda.N_ROBOT_QPOS)
    ids = np.asarray(info["colour_ids"])
    assert ids.shape[1] == len(fam.coloured_geoms)
    assert all(len(set(r)) == len(r) for r in ids)  # wrong-colour object present
    held = np.array([C.held_out(a, b) for a, b in ids[:, :2]])
    assert held.all() if split == "unseen-combo" else not held.any()
    q = np.asarray(info["qpos_objects"])
    assert np.ptp(q[:, 0]) > 0.02 and np.ptp(q[:, 1]) > 0.02  # layouts are randomised
    if task == "push":
        xy = np.asarray(info["xy"])
        assert (np.linalg.norm(xy[:, 0] - xy[:, 1], axis=-1) > 0.1).all()  # block starts off its goal
    else:
        slide = q.reshape(32, 2, 3)[:, :, 2]
        assert ((slide < 0.02) if task == "drawer_open" else ((slide >= 0.1) & (slide <= 0.14))).all()


def test_instructions_name_the_colours():
    rng = np.random.default_rng(0)
    s = FAMILIES["push"]().instruction({"colour_ids": np.array([3, 4, 0, 1])}, rng)
    assert "yellow" in s and "purple" in s and "red" not in s
    s = FAMILIES["drawer_close"]().instruction({"colour_ids": np.array([2, 5])}, rng)
    assert "blue" in s and "orange" not in s


@pytest.mark.parametrize("task", ["drawer_open", "drawer_close"])
def test_drawer_success_predicate(task):
    import mujoco

    fam = FAMILIES[task]()
    m = _model(fam)
    fam.bind(m)
    d = mujoco.MjData(m)
    info = fam.sample(jax.random.PRNGKey(0), parse_task(task), "seen", m)

    def succ(q0, q1):
        qpos = np.array(d.qpos)
        qpos[fam._q["drawer0_slide"]], qpos[fam._q["drawer1_slide"]] = q0, q1
        return bool(fam.success(type("D", (), {"qpos": jnp.asarray(qpos)})(), info))

    if task == "drawer_open":
        assert succ(0.09, 0.0) and not succ(0.05, 0.0) and not succ(0.0, 0.15)  # wrong drawer: no
    else:
        assert succ(0.005, 0.12) and not succ(0.03, 0.12) and not succ(0.12, 0.0)


# The failure analysis's points (`TaskFamily.failure_points`) of the families whose privileged
# state has no `target_pos`: the named object and the distractor object, located through the
# rendered geoms of their colours (the geoms named first and as the distractor). A reset
# compiles for ~15-25 s on CPU, so two families run it; the other block families share
# `block_points` and are checked on a privileged state of known values below.
_FAILURE_GEOMS = {"push": (0, 2), "drawer_open": (0, 1)}


def test_failure_points_of_the_other_block_families():
    st = {
        "block_pos": jnp.array([[0.5, 0.1, 0.02]]),
        "distractor_xy": jnp.array([[0.4, -0.1, 0.6, 0.0]]),  # pick_place: block1 xy, plate1 xy
        "distractor_pos": jnp.array([[0.45, 0.05]]),  # dynamic_pick: block1 xy
    }
    for task, d_xy in (("pick_place", [0.4, -0.1]), ("dynamic_pick", [0.45, 0.05])):
        target, distractors = FAMILIES[task]().failure_points(st)
        np.testing.assert_allclose(target, st["block_pos"])
        np.testing.assert_allclose(distractors, [[[*d_xy, C.BLOCK_HALF]]], rtol=1e-6)


@pytest.mark.parametrize("task", sorted(_FAILURE_GEOMS))
def test_failure_points_are_the_named_and_the_distractor_object(task):
    from envs_mjx import panda
    from envs_mjx.env import EnvConfig, make_env

    env = make_env(task, "seen", EnvConfig(render=False))
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(5), 3))
    target, distractors = env.failure_points(s.obs["state"])
    assert target.shape == (3, 3) and distractors.shape == (3, 1, 3)
    named, other = (panda.geom_id(env.mj_model, env.family.coloured_geoms[i]) for i in _FAILURE_GEOMS[task])
    xy = np.asarray(s.data.geom_xpos)[:, :, :2]
    for pt, near, far in ((np.asarray(target), named, other), (np.asarray(distractors[:, 0]), other, named)):
        d_near = np.linalg.norm(pt[:, :2] - xy[:, near], axis=-1)
        d_far = np.linalg.norm(pt[:, :2] - xy[:, far], axis=-1)
        assert (d_near < 0.06).all() and (d_near < d_far).all(), (task, d_near, d_far)


@pytest.mark.parametrize("task", ["push", "pick_place"])
def test_goal_points_are_the_block_its_named_goal_and_the_other_goal(task):
    from envs_mjx import panda
    from envs_mjx.env import EnvConfig, make_env

    env = make_env(task, "seen", EnvConfig(render=False))
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(5), 3))
    obj, goal, others = env.goal_points(s.obs["state"])
    assert obj.shape == goal.shape == (3, 3) and others.shape == (3, 1, 3)
    xy = np.asarray(s.data.geom_xpos)[:, :, :2]
    block, named, other = (panda.geom_id(env.mj_model, env.family.coloured_geoms[i]) for i in (0, 1, 3))
    for pt, gid in ((obj, block), (goal, named), (others[:, 0], other)):
        np.testing.assert_allclose(np.asarray(pt)[:, :2], xy[:, gid], atol=1e-5)
    assert FAMILIES["reach"]().goal_points({}) is None
