"""press the <colour> button: three spring-loaded buttons, one of the named colour.

Each button is a mocap housing (placed per episode) with a cap on a vertical slide joint
held up by a spring. The cap collides with the robot only (contype 0, conaffinity 1), so
each button adds few contact pairs. Success: the target cap is pressed down PRESS_DEPTH.
Object 0 is always the target; layouts are random, so the index carries no position cue.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs_mjx.tasks import _common as C
from envs_mjx.tasks.base import TaskFamily, register

N_BUTTONS = 3
CAP_HALF = (0.022, 0.022, 0.01)
CAP_REST_Z = 0.03  # cap centre at rest (housing top at 0.02)
TRAVEL = 0.015
PRESS_DEPTH = 0.009
XY_LO, XY_HI = (0.40, -0.20), (0.62, 0.20)
HOVER = 0.06


def button_xml(i: int) -> str:
    # MJX applies mocap poses after the kinematic tree pass, so a mocap body's children do
    # not follow it: the housing is a childless mocap marker and the cap rides on its own
    # x/y slide joints, pinned to the layout every control step (pre_step).
    return f"""
<body name="button{i}_base" mocap="true" pos="{0.45 + 0.1 * i} 0.3 0">
  <geom name="button{i}_housing" type="box" size="0.032 0.032 0.01" pos="0 0 0.01"
        rgba="0.25 0.25 0.27 1" contype="0" conaffinity="0"/>
</body>
<body name="button{i}" pos="0 0 {CAP_REST_Z}">
  <joint name="button{i}_x" type="slide" axis="1 0 0" damping="100"/>
  <joint name="button{i}_y" type="slide" axis="0 1 0" damping="100"/>
  <joint name="button{i}_press" type="slide" axis="0 0 1" range="-{TRAVEL} 0" stiffness="200"
         springref="0.005" damping="3"/>
  <geom name="button{i}_cap" type="box" size="{CAP_HALF[0]} {CAP_HALF[1]} {CAP_HALF[2]}"
        mass="0.03" rgba="{C.NEUTRAL_RGBA}" contype="0" conaffinity="1" condim="3"/>
</body>"""


@register
class Button(C.ObjectFamily, TaskFamily):
    name = "button"
    n_colour_args = 1
    episode_length = 60
    instruction_templates = (
        "press the {c0} button",
        "push down the {c0} button",
        "press the {c0} button with the gripper",
        "hit the {c0} button",
    )
    heldout_templates = (
        "push the {c0} switch down",
        "activate the {c0} button",
    )
    coloured_geoms = tuple(f"button{i}_cap" for i in range(N_BUTTONS))
    _joints = tuple(f"button{i}_{a}" for i in range(N_BUTTONS) for a in ("x", "y", "press"))
    _mocaps = tuple(f"button{i}_base" for i in range(N_BUTTONS))

    def scene_xml(self) -> str:
        return "".join(button_xml(i) for i in range(N_BUTTONS))

    def sample(self, key, args, split, mj_model) -> dict:
        """info: qpos_objects [9] (x, y, press per button), colour_ids int32 [3], button_xy [3, 2]."""
        self._ensure(mj_model)
        kc, kp = jax.random.split(key)
        xy = C.place_xy(kp, N_BUTTONS, XY_LO, XY_HI, 0.10)
        qpos = jnp.concatenate([xy, jnp.zeros((N_BUTTONS, 1))], axis=1).reshape(-1)
        return {
            "qpos_objects": qpos.astype(jnp.float32),
            "colour_ids": C.sample_colours(kc, args, split, N_BUTTONS),
            "button_xy": xy,
        }

    def _place(self, data, info):
        for i in range(N_BUTTONS):
            data = self.set_mocap(data, f"button{i}_base", jnp.concatenate([info["button_xy"][i], jnp.zeros(1)]))
            data = C.pin(self, data, (f"button{i}_x", f"button{i}_y"), info["button_xy"][i])
        return data

    def reset_data(self, data, info):
        return self._place(data, info)

    def pre_step(self, data, info, t):
        return self._place(data, info)

    def _press(self, data) -> jax.Array:
        return -jnp.stack([self.qpos(data, f"button{i}_press") for i in range(N_BUTTONS)])

    def success(self, data, info) -> jax.Array:
        return self._press(data)[0] > PRESS_DEPTH

    def privileged_state(self, data, info) -> dict:
        xy = info["button_xy"]
        press = self._press(data)
        top = jnp.concatenate([xy, (CAP_REST_Z + CAP_HALF[2] - press)[:, None]], axis=1)
        return {
            "target_pos": top[0].astype(jnp.float32),
            "press": press.astype(jnp.float32),
            "distractor_pos": top[1:].reshape(-1).astype(jnp.float32),
        }

    def expert(self, state, expert_state):
        """Closed gripper: hover over the target cap, then push through it."""
        ee, tgt = state["ee_pos"], state["target_pos"]
        aligned = C.xy_dist(ee, tgt) < 0.008
        # The pads' lower edge is 0.011 m below ee; aim it 0.013 m below the resting cap top
        # (a fixed goal, so the arm does not drive the cap through its joint limit).
        press_at = tgt.at[2].set(CAP_REST_Z + CAP_HALF[2] + 0.011 - 0.013)
        goal = jnp.where(aligned, press_at, tgt + jnp.array([0.0, 0.0, HOVER]))
        # Far away: stay high first so the fingers never sweep a distractor cap.
        high = jnp.maximum(goal[2], jnp.where(C.xy_dist(ee, tgt) > 0.03, tgt[2] + HOVER, goal[2]))
        goal = goal.at[2].set(high)
        return jnp.concatenate([C.move_to(ee, goal, 0.02), jnp.ones(1)]), expert_state
