"""reach the <colour> target: three flat coloured discs on the table, one of the named colour.

The discs are visual markers on mocap bodies (contype = conaffinity = 0: no contact pairs),
placed per episode. Success: the end effector (between the finger pads) within
SUCCESS_RADIUS of the target disc's centre point lifted by TARGET_Z. Object 0 is always the
target; layouts are random, so the index carries no position cue.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs_mjx.tasks import _common as C
from envs_mjx.tasks.base import TaskFamily, register

N_TARGETS = 3
DISC_RADIUS = 0.04
DISC_HALF_H = 0.004
TARGET_Z = 0.03  # the point to reach: this far above the disc centre
SUCCESS_RADIUS = 0.03
XY_LO, XY_HI = (0.38, -0.22), (0.66, 0.22)
MIN_DIST = 0.11


@register
class Reach(C.ObjectFamily, TaskFamily):
    name = "reach"
    n_colour_args = 1
    episode_length = 50
    instruction_templates = (
        "reach the {c0} target",
        "move the gripper to the {c0} disc",
        "touch the {c0} marker",
        "go to the {c0} circle",
        "reach for the {c0} spot on the table",
    )
    heldout_templates = (
        "bring the gripper over the {c0} disc",
        "put the fingers on the {c0} dot",
    )
    coloured_geoms = tuple(f"reach_disc{i}" for i in range(N_TARGETS))
    _mocaps = tuple(f"reach_target{i}" for i in range(N_TARGETS))

    def scene_xml(self) -> str:
        return "".join(
            f'<body name="reach_target{i}" mocap="true" pos="{0.4 + 0.1 * i} 0.3 {DISC_HALF_H}">'
            f'<geom name="reach_disc{i}" type="cylinder" size="{DISC_RADIUS} {DISC_HALF_H}" '
            f'rgba="{C.NEUTRAL_RGBA}" contype="0" conaffinity="0"/></body>'
            for i in range(N_TARGETS)
        )

    def sample(self, key, args, split, mj_model) -> dict:
        """info: qpos_objects [0], colour_ids int32 [3], target_xy float32 [3, 2]."""
        self._ensure(mj_model)
        kc, kp = jax.random.split(key)
        return {
            "qpos_objects": jnp.zeros((0,), jnp.float32),
            "colour_ids": C.sample_colours(kc, args, split, N_TARGETS),
            "target_xy": C.place_xy(kp, N_TARGETS, XY_LO, XY_HI, MIN_DIST),
        }

    def reset_data(self, data, info):
        for i in range(N_TARGETS):
            data = self.set_mocap(
                data, f"reach_target{i}", jnp.concatenate([info["target_xy"][i], jnp.full((1,), DISC_HALF_H)])
            )
        return data

    def _goals(self, info) -> jax.Array:
        """float32 [3, 3]: the point to reach above each disc."""
        xy = info["target_xy"].astype(jnp.float32)
        return jnp.concatenate([xy, jnp.full((N_TARGETS, 1), DISC_HALF_H + TARGET_Z)], axis=1)

    def success(self, data, info) -> jax.Array:
        ee = data.site_xpos[self._rob.ee_site]
        return jnp.linalg.norm(ee - self._goals(info)[0]) < SUCCESS_RADIUS

    def privileged_state(self, data, info) -> dict:
        g = self._goals(info)
        return {**self.robot_state(data), "target_pos": g[0], "distractor_pos": g[1:].reshape(-1)}

    def expert(self, state, expert_state):
        """Open gripper: above the target first (if far in xy), then straight down to it."""
        ee, tgt = state["ee_pos"], state["target_pos"]
        far = C.xy_dist(ee, tgt) > 0.04
        goal = jnp.where(far, tgt.at[2].set(jnp.maximum(ee[2], tgt[2] + 0.05)), tgt)
        return jnp.concatenate([C.move_to(ee, goal, 0.02), jnp.zeros(1)]), expert_state
