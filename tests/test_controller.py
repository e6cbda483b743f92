"""DLS IK controller: commanded EE displacements are reached, joint limits hold."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import controller as ctl
from envs_mjx import panda

CFG = ctl.ControllerConfig()


def test_update_target_clips_and_clamps():
    t = jnp.array([0.5, 0.0, 0.2])
    np.testing.assert_allclose(
        ctl.update_target(t, jnp.array([1.0, -1.0, 0.005]), CFG), [0.52, -0.02, 0.205], atol=1e-7
    )
    np.testing.assert_allclose(
        ctl.update_target(jnp.array([0.75, 0.35, 0.45]), jnp.ones(3), CFG), CFG.workspace_hi, atol=1e-7
    )


def test_bad_config():
    with pytest.raises(ValueError, match="max_delta"):
        ctl.ControllerConfig(max_delta=0.0)
    with pytest.raises(ValueError, match="workspace_lo"):
        ctl.ControllerConfig(workspace_lo=(1, 0, 0), workspace_hi=(0, 1, 1))


def _drive(step, s, actions_fn, n):
    """n env steps (fresh episode clock, so episode_length never ends them); returns the
    final state and the arm qpos of every step [n, B, 7]."""
    s = s.replace(step_count=jnp.zeros_like(s.step_count))
    qs = []
    for t in range(n):
        s = step(s, actions_fn(s, t))
        qs.append(np.asarray(s.data.qpos[:, :7]))
    assert not np.any(np.asarray(s.done)), "an episode ended while driving the arm"
    return s, np.stack(qs)


def test_reaches_commanded_displacements_within_5mm(reach_env, reach_fns):
    """Through the compiled env step (shared with test_env, same batch of 3: no extra compile):
    drive the EE target to each start, settle, then command the displacement in max_delta
    steps and settle."""
    env, (reset, step) = reach_env, reach_fns
    idx = env.idx
    # Start points and commanded displacements spanning the workspace (corners, centre, low/high).
    starts = np.array([[0.45, 0.0, 0.25], [0.35, -0.2, 0.1], [0.6, 0.2, 0.3], [0.7, -0.25, 0.05]], np.float32)
    deltas = np.array([[0.10, 0.15, -0.10], [0.25, 0.35, 0.2], [-0.2, -0.35, -0.25], [-0.35, 0.4, 0.3]], np.float32)
    steps = int(np.ceil(np.abs(deltas).max() / CFG.max_delta)) + 30  # move + settle
    grip0 = lambda d: jnp.concatenate([d, jnp.zeros((d.shape[0], 1), d.dtype)], 1)
    zeros = jnp.zeros((3, 4))

    for group in ([0, 1, 2], [3, 0, 1]):  # batches of 3, like test_env's
        st, de = starts[group], deltas[group]
        s = reset(jax.random.split(jax.random.PRNGKey(0), 3))
        task = dict(s.info["task"], target_xy=jnp.full_like(s.info["task"]["target_xy"], 5.0))  # never "success"
        s = s.replace(info=dict(s.info, task=task))
        # to the start points, then settle
        s, q1 = _drive(step, s, lambda s, t: grip0(jnp.asarray(st) - s.info["ee_target"]), 25)
        s, q2 = _drive(step, s, lambda s, t: zeros, 30)
        target0 = np.asarray(s.info["ee_target"])
        np.testing.assert_allclose(target0, st, atol=1e-6)
        per_step = grip0(jnp.asarray(de / (steps - 30)))
        s, q3 = _drive(step, s, lambda s, t: per_step, steps - 30)
        s, q4 = _drive(step, s, lambda s, t: zeros, 30)
        want = np.clip(target0 + de, CFG.workspace_lo, CFG.workspace_hi)
        np.testing.assert_allclose(s.info["ee_target"], want, atol=1e-5)
        err = np.linalg.norm(np.asarray(s.data.site_xpos[:, idx.ee_site]) - want, axis=1)
        assert np.all(err < 0.005), f"EE errors after settling (m): {err}"
        qs = np.concatenate([q1, q2, q3, q4])
        assert np.all(qs >= idx.jnt_lo - 1e-3) and np.all(qs <= idx.jnt_hi + 1e-3)


def test_solve_ik_places_the_ee():
    """Kinematics-only IK used at reset (no dynamics): the EE lands on the target."""
    m = panda.load_model()
    mx = mjx.put_model(m)
    idx = panda.robot_index(m)
    starts = jnp.array([[0.45, 0.0, 0.25], [0.35, -0.2, 0.1], [0.6, 0.2, 0.3], [0.7, -0.25, 0.05]])

    def place(start):
        d = mjx.make_data(mx).replace(qpos=jnp.asarray(panda.HOME_QPOS))
        return ctl.solve_ik(mx, d, start, idx, CFG).site_xpos[idx.ee_site]

    ee = jax.jit(jax.vmap(place))(starts)
    assert np.all(np.linalg.norm(np.asarray(ee) - np.asarray(starts), axis=1) < 0.005)
