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
    np.testing.assert_allclose(ctl.update_target(t, jnp.array([1.0, -1.0, 0.005]), CFG),
                               [0.52, -0.02, 0.205], atol=1e-7)
    np.testing.assert_allclose(ctl.update_target(jnp.array([0.75, 0.35, 0.45]), jnp.ones(3), CFG),
                               CFG.workspace_hi, atol=1e-7)


def test_bad_config():
    with pytest.raises(ValueError, match="max_delta"):
        ctl.ControllerConfig(max_delta=0.0)
    with pytest.raises(ValueError, match="workspace_lo"):
        ctl.ControllerConfig(workspace_lo=(1, 0, 0), workspace_hi=(0, 1, 1))


def test_reaches_commanded_displacements_within_5mm():
    m = panda.load_model()
    mx = mjx.put_model(m)
    idx = panda.robot_index(m)
    fwd = lambda d: mjx.com_pos(mx, mjx.kinematics(mx, d))

    # Start points and commanded displacements spanning the workspace (corners, centre, low/high).
    starts = jnp.array([[0.45, 0.0, 0.25], [0.35, -0.2, 0.1], [0.6, 0.2, 0.3], [0.7, -0.25, 0.05]])
    deltas = np.array([[0.10, 0.15, -0.10], [0.25, 0.35, 0.2], [-0.2, -0.35, -0.25], [-0.35, 0.4, 0.3]])

    def run(start, delta):
        d = mjx.make_data(mx).replace(qpos=jnp.asarray(panda.HOME_QPOS))
        d = ctl.solve_ik(mx, d, start, idx, CFG)
        d = d.replace(ctrl=jnp.zeros(m.nu).at[:7].set(d.qpos[:7]).at[7].set(panda.FINGER_OPEN))
        target0 = d.site_xpos[idx.ee_site]
        steps = int(np.ceil(np.abs(np.asarray(deltas)).max() / CFG.max_delta)) + 30   # move + settle
        per_step = delta / (steps - 30)

        def body(carry, t):
            d, tgt = carry
            tgt = ctl.update_target(tgt, jnp.where(t < steps - 30, per_step, 0.0), CFG)
            d = d.replace(ctrl=ctl.compute_ctrl(mx, d, tgt, jnp.zeros(()), idx, CFG))
            d = fwd(jax.lax.fori_loop(0, 10, lambda _, x: mjx.step(mx, x), d))
            return (d, tgt), d.qpos[:7]
        (d, tgt), qs = jax.lax.scan(body, (d, target0), jnp.arange(steps))
        return target0, tgt, d.site_xpos[idx.ee_site], qs

    t0, tgt, ee, qs = jax.jit(jax.vmap(run))(starts, deltas)
    want = np.clip(np.asarray(t0) + np.asarray(deltas), CFG.workspace_lo, CFG.workspace_hi)
    np.testing.assert_allclose(tgt, want, atol=1e-5)
    err = np.linalg.norm(np.asarray(ee) - want, axis=1)
    assert np.all(err < 0.005), f"EE errors after settling (m): {err}"
    assert np.all(np.asarray(qs) >= idx.jnt_lo - 1e-3) and np.all(np.asarray(qs) <= idx.jnt_hi + 1e-3)
