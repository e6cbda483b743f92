"""End-effector delta controller for the Panda, pure JAX (one env; vmap for batches).

Action `[4] = (dx, dy, dz, grip)`: Δ end-effector position in metres (world frame), each
axis clipped to `ControllerConfig.max_delta` (0.02 m per control step = 0.4 m/s at
ctrl_dt 0.05 s), then added to a desired EE target carried in the env state and clamped to
the workspace box. Tracking the target (not the current pose) means errors do not
accumulate. `grip > 0.5` closes the gripper.

Each control step (ctrl_dt = 0.05 s = 10 physics substeps × 5 ms) the target is turned
into arm joint position targets by one damped-least-squares IK step on the MJX site
Jacobian (6-D: position + keep the gripper pointing down with fixed yaw), with a null-space
pull toward the home posture; the joint targets are clamped inside the joint limits and
held by the position servos (gravity-compensated) over the substeps. One DLS step per
control step converges because the target moves at most `max_delta` per step.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs_mjx import panda

# Desired EE orientation (site frame in world): the home posture's, gripper pointing down,
# fingers opening along world x.
R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], np.float32)


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    max_delta: float = 0.02  # m per axis per control step
    workspace_lo: tuple[float, float, float] = (0.25, -0.35, 0.015)  # EE target box (m)
    workspace_hi: tuple[float, float, float] = (0.75, 0.35, 0.45)
    damping: float = 0.05  # DLS lambda
    rot_weight: float = 0.5  # m per rad in the 6-D error
    nullspace_gain: float = 0.1
    max_dq: float = 0.3  # rad per control step (joint target step)
    limit_margin: float = 0.02  # rad kept away from joint limits

    def __post_init__(self):
        if not 0 < self.max_delta <= 0.1:
            raise ValueError(f"ControllerConfig.max_delta={self.max_delta} must be in (0, 0.1] m")
        if any(lo >= hi for lo, hi in zip(self.workspace_lo, self.workspace_hi)):
            raise ValueError("ControllerConfig.workspace_lo must be < workspace_hi on every axis")
        if self.damping <= 0:
            raise ValueError("ControllerConfig.damping must be > 0")


def ee_pose(d: mjx.Data, idx: panda.RobotIndex) -> tuple[jax.Array, jax.Array]:
    """EE site position [3] and rotation [3, 3] (needs kinematics to be current)."""
    return d.site_xpos[idx.ee_site], d.site_xmat[idx.ee_site].reshape(3, 3)


def update_target(ee_target: jax.Array, delta: jax.Array, cfg: ControllerConfig) -> jax.Array:
    """ee_target [3] += clip(delta [3]), clamped to the workspace box."""
    delta = jnp.clip(delta, -cfg.max_delta, cfg.max_delta)
    return jnp.clip(ee_target + delta, jnp.asarray(cfg.workspace_lo), jnp.asarray(cfg.workspace_hi))


def _rot_error(r: jax.Array, r_des: jax.Array) -> jax.Array:
    """Small-angle rotation error (world frame) taking r [3,3] to r_des [3,3]."""
    return 0.5 * jnp.sum(jnp.cross(r.T, r_des.T), axis=0)


def ik_step(m: mjx.Model, d: mjx.Data, ee_target: jax.Array, idx: panda.RobotIndex, cfg: ControllerConfig) -> jax.Array:
    """One DLS IK step from the current arm qpos toward `ee_target` [3] -> joint targets [7].

    `d` must have current kinematics and com_pos (cdof), e.g. after mjx.forward.
    """
    q = d.qpos[idx.arm_qpos]
    pos, rot = ee_pose(d, idx)
    jacp, jacr = mjx.jac(m, d, pos, idx.ee_body)  # [nv, 3] each
    jac = jnp.concatenate([jacp[idx.arm_dof].T, cfg.rot_weight * jacr[idx.arm_dof].T])  # [6, 7]
    err = jnp.concatenate([ee_target - pos, cfg.rot_weight * _rot_error(rot, jnp.asarray(R_DOWN))])
    jjt = jac @ jac.T + cfg.damping**2 * jnp.eye(6)
    jpinv = jac.T @ jnp.linalg.solve(jjt, jnp.eye(6))  # [7, 6]
    dq = jpinv @ err
    null = jnp.eye(7) - jpinv @ jac
    dq = dq + null @ (cfg.nullspace_gain * (jnp.asarray(panda.HOME_QPOS[:7]) - q))
    # Scale the whole step (keeps its direction) so no joint moves more than max_dq.
    dq = dq * jnp.minimum(1.0, cfg.max_dq / (jnp.max(jnp.abs(dq)) + 1e-9))
    lo = jnp.asarray(idx.jnt_lo) + cfg.limit_margin
    hi = jnp.asarray(idx.jnt_hi) - cfg.limit_margin
    return jnp.clip(q + dq, lo, hi)


def compute_ctrl(
    m: mjx.Model, d: mjx.Data, ee_target: jax.Array, grip: jax.Array, idx: panda.RobotIndex, cfg: ControllerConfig
) -> jax.Array:
    """Actuator controls [nu]: arm joint targets from IK + gripper opening (grip > 0.5 closes)."""
    q_des = ik_step(m, d, ee_target, idx, cfg)
    finger = jnp.where(grip > 0.5, 0.0, panda.FINGER_OPEN)
    ctrl = jnp.zeros((idx.n_act,), q_des.dtype)
    return ctrl.at[:7].set(q_des).at[7].set(finger)


def solve_ik(
    m: mjx.Model, d: mjx.Data, ee_target: jax.Array, idx: panda.RobotIndex, cfg: ControllerConfig, iters: int = 30
) -> mjx.Data:
    """Kinematics-only IK (no dynamics): set the arm qpos so the EE sits at `ee_target`.

    Used at reset to place the gripper; returns data with qpos updated and kinematics current.
    The loop runs iters + 1 kinematics passes and skips the last IK update, so the (costly to
    compile) kinematics appears once in the program instead of twice.
    """

    def body(i, d):
        d = mjx.com_pos(m, mjx.kinematics(m, d))
        q = ik_step(m, d, ee_target, idx, cfg)
        q = jnp.where(i < iters, q, d.qpos[idx.arm_qpos])
        return d.replace(qpos=d.qpos.at[idx.arm_qpos].set(q))

    return jax.lax.fori_loop(0, iters + 1, body, d)
