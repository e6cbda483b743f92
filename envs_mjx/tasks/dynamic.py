"""Moving-object tasks (the world moves while the policy thinks).

dynamic_pick/<colour>: the target block slides across the table at a constant speed (a
conveyor: its x/y slide velocities are set every control step while it rests on the table)
next to a distractor block of another colour moving alongside it; pick it up (lift 5 cm).
dynamic_reach/<colour>: three coloured spheres drift at a constant speed; touch the named one.

Speed is drawn per episode from `speed_range` (m/s, default 1-5 cm/s) times the env's
`EnvConfig.object_speed` (0: the same episodes with the objects still), direction along ±y
(pick) or any horizontal direction (reach); subclass and override `speed_range` to
configure. Positions are start + velocity * t * ctrl_dt (the env's EnvConfig.ctrl_dt), so
speeds are in m/s at any control rate. Objects move kinematically, so the motion is exactly constant speed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs_mjx.tasks import _common as C
from envs_mjx.tasks.base import TaskFamily, register

LIFT = 0.05


def _draw_speeds(family, key, shape) -> jax.Array:
    """Speeds (m/s) uniform in `family.speed_range`, times the env's object speed factor."""
    lo, hi = family.speed_range
    return family.speed_scale * jax.random.uniform(key, shape, minval=lo, maxval=hi)


@register
class DynamicPick(C.ObjectFamily, TaskFamily):
    name = "dynamic_pick"
    n_colour_args = 1
    episode_length = 80
    speed_range = (0.01, 0.05)
    instruction_templates = (
        "pick up the moving {c0} block",
        "grab the {c0} block as it slides by",
        "lift the sliding {c0} block",
        "catch and pick up the {c0} block",
    )
    heldout_templates = (
        "grasp the {c0} block while it moves",
        "snatch the moving {c0} cube",
    )
    coloured_geoms = ("block0_geom", "block1_geom")
    _joints = ("block0_x", "block0_y", "block0_z")
    _mocaps = ("block1",)

    def scene_xml(self) -> str:
        return C.block_xml("block0") + C.marker_xml(
            "block1", "box", f"{C.BLOCK_HALF} {C.BLOCK_HALF} {C.BLOCK_HALF}", C.BLOCK_HALF
        )

    def sample(self, key, args, split, mj_model) -> dict:
        """info: qpos_objects [3], colour_ids int32 [2], start_xy [2, 2], vel [2] (m/s)."""
        self._ensure(mj_model)
        kc, kx, ks, kd = jax.random.split(key, 4)
        sign = jnp.where(jax.random.bernoulli(kd), 1.0, -1.0)
        speed = _draw_speeds(self, ks, ())
        x = jax.random.uniform(kx, (2,), minval=0.42, maxval=0.58)
        x = x.at[1].set(jnp.where(x[0] < 0.5, x[0] + 0.10, x[0] - 0.10))
        y0 = -sign * 0.08
        start = jnp.stack([jnp.stack([x[0], y0]), jnp.stack([x[1], y0 - sign * 0.06])])
        return {
            "qpos_objects": jnp.concatenate([start[0], jnp.zeros(1)]).astype(jnp.float32),
            "colour_ids": C.sample_colours(kc, args, split, 2),
            "start_xy": start,
            "vel": jnp.stack([0.0, sign * speed]).astype(jnp.float32),
        }

    def _distractor(self, data, info, t):
        p = info["start_xy"][1] + info["vel"] * t * self.ctrl_dt
        return self.set_mocap(data, "block1", jnp.concatenate([p, jnp.full(1, C.BLOCK_HALF)]))

    def reset_data(self, data, info):
        return self._distractor(data, info, 0)

    def pre_step(self, data, info, t):
        on_table = self.qpos(data, "block0_z") < 0.003
        va = jnp.asarray([self._v["block0_x"], self._v["block0_y"]])
        qvel = data.qvel.at[va].set(jnp.where(on_table, info["vel"], data.qvel[va]))
        return self._distractor(data.replace(qvel=qvel), info, t)

    def success(self, data, info) -> jax.Array:
        return self.qpos(data, "block0_z") > LIFT

    def privileged_state(self, data, info) -> dict:
        return {
            "block_pos": C.block_pos(self, data, "block0"),
            "block_vel": info["vel"],
            "distractor_pos": jnp.concatenate([data.mocap_pos[self._mc["block1"]][:2]]).astype(jnp.float32),
        }

    def failure_points(self, state):
        """The moving block to pick, and the distractor block."""
        return C.block_points(state["block_pos"], state["distractor_pos"])

    def expert_init(self):
        return (jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    def expert(self, state, expert_state):
        b = state["block_pos"]
        on_table = b[2] < C.BLOCK_HALF + 0.003
        # Aim where the block will be when the command has taken effect (~2 control steps).
        lead = jnp.where(on_table, jnp.concatenate([state["block_vel"] * 2 * self.ctrl_dt, jnp.zeros(1)]), 0.0)
        return C.pick_place_expert(state["ee_pos"], state["finger_width"], b, b, expert_state, lead=lead)


N_TARGETS = 3


@register
class DynamicReach(C.ObjectFamily, TaskFamily):
    name = "dynamic_reach"
    n_colour_args = 1
    episode_length = 60
    speed_range = (0.01, 0.05)
    instruction_templates = (
        "reach the moving {c0} ball",
        "touch the {c0} sphere",
        "move the gripper to the drifting {c0} ball",
        "go to the {c0} target",
    )
    heldout_templates = (
        "follow and touch the {c0} ball",
        "chase the {c0} ball with the gripper",
    )
    coloured_geoms = tuple(f"ball{i}_geom" for i in range(N_TARGETS))
    _mocaps = tuple(f"ball{i}" for i in range(N_TARGETS))

    def scene_xml(self) -> str:
        return "".join(C.marker_xml(f"ball{i}", "sphere", "0.02", 0.1) for i in range(N_TARGETS))

    def sample(self, key, args, split, mj_model) -> dict:
        """info: qpos_objects [0], colour_ids int32 [3], start [3, 3], vel [3, 3] (m/s)."""
        self._ensure(mj_model)
        kc, kp, kz, ks, kd = jax.random.split(key, 5)
        span = self.episode_length * self.ctrl_dt
        speed = _draw_speeds(self, ks, (N_TARGETS, 1))
        ang = jax.random.uniform(kd, (N_TARGETS,), minval=0, maxval=2 * jnp.pi)
        vel = jnp.concatenate([jnp.stack([jnp.cos(ang), jnp.sin(ang)], 1) * speed, jnp.zeros((N_TARGETS, 1))], 1)
        mid = C.place_xy(kp, N_TARGETS, (0.42, -0.16), (0.60, 0.16), 0.10)
        z = jax.random.uniform(kz, (N_TARGETS, 1), minval=0.06, maxval=0.22)
        start = jnp.concatenate([mid, z], 1) - vel * span / 2
        return {
            "qpos_objects": jnp.zeros((0,), jnp.float32),
            "colour_ids": C.sample_colours(kc, args, split, N_TARGETS),
            "start": start.astype(jnp.float32),
            "vel": vel.astype(jnp.float32),
        }

    def _balls(self, info, t):
        return info["start"] + info["vel"] * t * self.ctrl_dt

    def _place(self, data, info, t):
        p = self._balls(info, t)
        ids = jnp.asarray([self._mc[b] for b in self._mocaps])
        return data.replace(mocap_pos=data.mocap_pos.at[ids].set(p))

    def reset_data(self, data, info):
        return self._place(data, info, 0)

    def pre_step(self, data, info, t):
        # The ball positions for the step being simulated (t -> t + 1 at its end).
        return self._place(data, info, t + 1)

    def success(self, data, info) -> jax.Array:
        ee = data.site_xpos[self._rob.ee_site]
        return jnp.linalg.norm(ee - data.mocap_pos[self._mc["ball0"]]) < 0.03

    def privileged_state(self, data, info) -> dict:
        ids = jnp.asarray([self._mc[b] for b in self._mocaps])
        p = data.mocap_pos[ids].astype(jnp.float32)
        return {"target_pos": p[0], "target_vel": info["vel"][0], "distractor_pos": p[1:].reshape(-1)}

    def expert(self, state, expert_state):
        goal = state["target_pos"] + state["target_vel"] * 2 * self.ctrl_dt
        return jnp.concatenate([C.move_to(state["ee_pos"], goal, 0.02), jnp.zeros(1)]), expert_state
