"""open / close the <colour> drawer: a low cabinet with two coloured drawers.

drawer_open/<colour>: both drawers start (nearly) closed; pull the named one out beyond
OPEN_Q. drawer_close/<colour>: both start open 10-14 cm; push the named one in to within
CLOSE_Q. The other drawer has another colour (the distractor), so the colour word matters.

Each drawer is a body on three slide joints: x/y placement joints pinned to the layout
every control step (pre_step; as in button.py, because a mocap body's children do not
follow it in MJX) and the drawer slide itself (axis -x: the drawer opens towards the robot,
damped so it never flies). Only the handle bar collides (with the robot only: contype 0,
conaffinity 1); the front plate, the drawer box and the cabinet (a childless mocap marker)
are visual, which keeps MJX's contact list to two robot-vs-bar box pairs per robot geom.
The layout (cabinet position, which side the target drawer is on) is drawn per episode.
Colour ids: (target drawer, distractor drawer); the pairing is what `unseen-combo` holds out.

Expert (closed gripper, hook style, phase machine re-planned from the current handle
position every step): rise, go above the hook point (open: in the gap between the bar and
the front plate; close: in front of the bar), lower to bar height, pull / push along the
slide axis while holding the fingertip on the bar's line; re-approach if it slips off.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs_mjx.tasks import _common as C
from envs_mjx.tasks.base import TaskFamily, register

N_DRAWERS = 2
SLOT_DY = 0.085  # drawer centres at cabinet y +- SLOT_DY
PLATE = (0.008, 0.075, 0.035)  # front plate half sizes; centre z = PLATE[2] + 0.005
HANDLE_DX = -0.05  # handle bar centre x relative to the front plate centre
HANDLE_Z = 0.035
BAR = (0.006, 0.045, 0.006)  # handle bar half sizes
TRAVEL = 0.20
OPEN_Q, CLOSE_Q = 0.08, 0.01
CAB_X_LO, CAB_X_HI = 0.56, 0.64  # front plate x (closed)
CAB_Y_LO, CAB_Y_HI = -0.08, 0.08
HOOK_Z = HANDLE_Z  # ee height while hooking (pads span ee +- 0.011)
HOVER_Z = HANDLE_Z + 0.07
SPEED = 0.012  # m per control step along the slide
TIP = 0.008  # closed fingertip half-extent along x
BEHIND_BAR = BAR[0] + TIP + 0.010  # ee x - bar x for the hook point (gap centre)
FRONT_OF_BAR = -(BAR[0] + TIP + 0.020)


def drawer_xml(i: int) -> str:
    pz = PLATE[2] + 0.005
    post_len = -HANDLE_DX - PLATE[0]
    return f"""
<body name="drawer{i}" pos="0 0 0">
  <joint name="drawer{i}_x" type="slide" axis="1 0 0" damping="1000" armature="1"/>
  <joint name="drawer{i}_y" type="slide" axis="0 1 0" damping="1000" armature="1"/>
  <joint name="drawer{i}_slide" type="slide" axis="-1 0 0" range="0 {TRAVEL}" damping="6" armature="0.01"/>
  <geom name="drawer{i}_front" type="box" size="{PLATE[0]} {PLATE[1]} {PLATE[2]}" pos="0 0 {pz}"
        mass="0.2" rgba="{C.NEUTRAL_RGBA}" contype="0" conaffinity="0"/>
  <geom name="drawer{i}_box" type="box" size="0.08 {PLATE[1] - 0.008} 0.028" pos="0.088 0 0.033"
        mass="0.1" rgba="0.55 0.45 0.35 1" contype="0" conaffinity="0"/>
  <geom name="drawer{i}_post_l" type="box" size="{post_len / 2} 0.004 0.004"
        pos="{HANDLE_DX + post_len / 2} {BAR[1] - 0.006} {HANDLE_Z}" rgba="0.3 0.3 0.32 1"
        contype="0" conaffinity="0" mass="0.001"/>
  <geom name="drawer{i}_post_r" type="box" size="{post_len / 2} 0.004 0.004"
        pos="{HANDLE_DX + post_len / 2} {-BAR[1] + 0.006} {HANDLE_Z}" rgba="0.3 0.3 0.32 1"
        contype="0" conaffinity="0" mass="0.001"/>
  <geom name="drawer{i}_handle" type="box" size="{BAR[0]} {BAR[1]} {BAR[2]}" pos="{HANDLE_DX} 0 {HANDLE_Z}"
        mass="0.02" friction="0.5 0.01 0.001" rgba="0.3 0.3 0.32 1" contype="0" conaffinity="1" condim="3"/>
</body>"""


# Expert phases (expert state = (phase, timer) int32).
APPROACH, DESCEND, MOVE = range(3)


def drawer_expert(ee, handle, direction, offset, es):
    """Hook the closed fingertip at `handle` [3] + (offset, 0, 0) and move it along
    x by `direction` (-1 pull open, +1 push closed) -> (action [4], es)."""
    phase, timer = es
    hook = jnp.stack([handle[0] + offset, handle[1], jnp.asarray(HOOK_Z, handle.dtype)])
    dx = ee[0] - handle[0]
    dy = ee[1] - handle[1]
    low = ee[2] < HOOK_Z + 0.012
    near_xy = C.xy_dist(ee, hook) < 0.006
    # Engaged: fingertip on the bar's line, on the working side of the bar.
    side = jnp.where(
        direction < 0,
        (dx > BAR[0] + 0.002) & (dx < BEHIND_BAR + 0.012),
        (dx < -BAR[0] - 0.002) & (dx > FRONT_OF_BAR - 0.02),
    )
    engaged = side & (jnp.abs(dy) < 0.02) & low

    nxt = jnp.select(
        [phase == APPROACH, phase == DESCEND],
        [
            jnp.where(near_xy, DESCEND, APPROACH),
            jnp.where(C.xy_dist(ee, hook) > 0.015, APPROACH, jnp.where(low, MOVE, DESCEND)),
        ],
        jnp.where(engaged, MOVE, APPROACH),
    )
    timer = jnp.where(nxt == phase, timer + 1, 0)
    phase = nxt

    hover = hook.at[2].set(HOVER_Z)
    # Move: along the slide, steering y and z back onto the hook line.
    moved = jnp.stack([ee[0] + direction * SPEED, ee[1] - 0.6 * dy, jnp.asarray(HOOK_Z, ee.dtype)])
    target = jnp.select([phase == APPROACH, phase == DESCEND], [hover, hook], moved)
    rising = (phase == APPROACH) & (ee[2] < HOVER_Z - 0.03) & ~near_xy
    # Rising next to the bar: back off from it along x first (never lift it / sweep it).
    target = jnp.where(rising, jnp.stack([ee[0] + 0.01 * jnp.sign(dx), ee[1], jnp.asarray(HOVER_Z, ee.dtype)]), target)
    action = jnp.concatenate([C.move_to(ee, target, 0.02), jnp.ones(1)]).astype(jnp.float32)
    return action, (phase, timer)


class _Drawer(C.ObjectFamily, TaskFamily):
    n_colour_args = 1
    episode_length = 80
    opening: bool = True
    coloured_geoms = tuple(f"drawer{i}_front" for i in range(N_DRAWERS))
    _joints = tuple(f"drawer{i}_{a}" for i in range(N_DRAWERS) for a in ("x", "y", "slide"))
    _mocaps = ("cabinet",)

    def scene_xml(self) -> str:
        cab = f"""
<body name="cabinet" mocap="true" pos="0.7 0 0.04">
  <geom name="cabinet_geom" type="box" size="0.09 {SLOT_DY + PLATE[1] + 0.012} 0.042"
        rgba="0.42 0.32 0.24 1" contype="0" conaffinity="0"/>
</body>"""
        return cab + "".join(drawer_xml(i) for i in range(N_DRAWERS))

    def _initial_q(self, key) -> jax.Array:
        if self.opening:
            return jax.random.uniform(key, (N_DRAWERS,), minval=0.0, maxval=0.015)
        return jax.random.uniform(key, (N_DRAWERS,), minval=0.10, maxval=0.14)

    def sample(self, key, args, split, mj_model) -> dict:
        """info: qpos_objects [6] (x, y, slide per drawer), colour_ids int32 [2],
        drawer_xy float32 [2, 2] (closed front plate centre per drawer), cabinet_xy [2]."""
        self._ensure(mj_model)
        kc, kx, ky, ks, kq = jax.random.split(key, 5)
        cab = jnp.stack(
            [
                jax.random.uniform(kx, (), minval=CAB_X_LO, maxval=CAB_X_HI),
                jax.random.uniform(ky, (), minval=CAB_Y_LO, maxval=CAB_Y_HI),
            ]
        )
        side = jnp.where(jax.random.bernoulli(ks), 1.0, -1.0)  # target drawer left / right
        xy = jnp.stack([cab + jnp.stack([0.0, side * SLOT_DY]), cab - jnp.stack([0.0, side * SLOT_DY])])
        q = self._initial_q(kq)
        qpos = jnp.concatenate([xy, q[:, None]], axis=1).reshape(-1)
        return {
            "qpos_objects": qpos.astype(jnp.float32),
            "colour_ids": C.sample_colours(kc, args, split, N_DRAWERS),
            "drawer_xy": xy.astype(jnp.float32),
            "cabinet_xy": cab.astype(jnp.float32),
        }

    def _place(self, data, info):
        for i in range(N_DRAWERS):
            data = C.pin(self, data, (f"drawer{i}_x", f"drawer{i}_y"), info["drawer_xy"][i])
        return data

    def reset_data(self, data, info):
        cab = jnp.concatenate([info["cabinet_xy"] + jnp.array([0.09 + PLATE[0], 0.0]), jnp.full(1, 0.042)])
        return self._place(self.set_mocap(data, "cabinet", cab), info)

    def pre_step(self, data, info, t):
        return self._place(data, info)

    def _slide(self, data) -> jax.Array:
        return jnp.stack([self.qpos(data, f"drawer{i}_slide") for i in range(N_DRAWERS)]).astype(jnp.float32)

    def _handle(self, data, i) -> jax.Array:
        x = self.qpos(data, f"drawer{i}_x") - self.qpos(data, f"drawer{i}_slide") + HANDLE_DX
        return jnp.stack([x, self.qpos(data, f"drawer{i}_y"), jnp.asarray(HANDLE_Z, data.qpos.dtype)]).astype(
            jnp.float32
        )

    def success(self, data, info) -> jax.Array:
        q = self._slide(data)[0]
        return q > OPEN_Q if self.opening else q < CLOSE_Q

    def privileged_state(self, data, info) -> dict:
        return {
            "handle_pos": self._handle(data, 0),
            "drawer_q": self._slide(data),
            "distractor_handle_pos": self._handle(data, 1),
        }

    def failure_points(self, state):
        """The named drawer's handle, and the other drawer's."""
        return state["handle_pos"], state["distractor_handle_pos"][..., None, :]

    def expert_init(self):
        return (jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    def expert(self, state, expert_state):
        if self.opening:
            return drawer_expert(state["ee_pos"], state["handle_pos"], -1.0, BEHIND_BAR, expert_state)
        return drawer_expert(state["ee_pos"], state["handle_pos"], 1.0, FRONT_OF_BAR, expert_state)


@register
class DrawerOpen(_Drawer):
    name = "drawer_open"
    opening = True
    instruction_templates = (
        "open the {c0} drawer",
        "pull the {c0} drawer open",
        "pull out the {c0} drawer",
        "slide the {c0} drawer open",
    )
    heldout_templates = (
        "draw the {c0} drawer out",
        "tug the {c0} drawer open",
    )


@register
class DrawerClose(_Drawer):
    name = "drawer_close"
    opening = False
    instruction_templates = (
        "close the {c0} drawer",
        "push the {c0} drawer shut",
        "push in the {c0} drawer",
        "slide the {c0} drawer closed",
    )
    heldout_templates = (
        "shut the {c0} drawer",
        "press the {c0} drawer closed",
    )
