"""push the <colour> block to the <colour> goal region.

Objects: the target block on x/y slide joints (it slides on the table without tipping or
rotating; joint damping stands in for table friction, so it stops when it is not pushed and
needs no table contact: it collides with the robot only), a distractor block of another
colour (visual-only mocap, like pick_place's) and two flat goal regions (visual-only mocap
discs), one of the named colour. Colour ids: (block, goal, distractor block, distractor
goal); the (block, goal) pairing is what `unseen-combo` holds out. Success: the block centre
lies within GOAL_R of the target goal centre.

Expert (closed gripper, phase machine re-planned from the current block position every
step, so it corrects drift): rise, go above the point behind the block on the goal->block
line, lower to block height, push along the block->goal line with a lateral correction
that keeps the fingertip on the line through the block centre; re-approach when the
fingertip falls off that line.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs_mjx.tasks import _common as C
from envs_mjx.tasks.base import TaskFamily, register

GOAL_R = 0.04  # success radius (m); the drawn disc is GOAL_DRAW_R
GOAL_DRAW_R = 0.045
XY_LO, XY_HI = (0.40, -0.18), (0.62, 0.18)
BEHIND = 0.05  # pre-push fingertip distance behind the block centre
PUSH_Z = C.BLOCK_HALF  # ee height while pushing (pads' lower edge 0.011 below)
HOVER_Z = 0.09
PUSH_SPEED = 0.012  # m per control step


def push_block_xml(name: str) -> str:
    """A 4 cm block on x/y slide joints resting on the table (no z/rotation dof)."""
    h = C.BLOCK_HALF
    return f"""
<body name="{name}" pos="0 0 {h}">
  <joint name="{name}_x" type="slide" axis="1 0 0" damping="3"/>
  <joint name="{name}_y" type="slide" axis="0 1 0" damping="3"/>
  <geom name="{name}_geom" type="box" size="{h} {h} {h}" mass="0.1"
        friction="0.3 0.01 0.001" rgba="{C.NEUTRAL_RGBA}" contype="0" conaffinity="1" condim="3"/>
</body>"""


# Expert phases (expert state = (phase, timer) int32).
APPROACH, DESCEND, PUSH = range(3)


def push_expert(ee, block, goal, es):
    """Scripted push of `block` [3] to `goal` [3] with a closed gripper -> (action [4], es)."""
    phase, timer = es
    d = goal[:2] - block[:2]
    u = d / jnp.maximum(jnp.linalg.norm(d), 1e-6)  # push direction
    pre = block[:2] - BEHIND * u  # fingertip start point
    e = ee[:2] - block[:2]
    along = e @ u
    perp = e - along * u
    perp_n = jnp.linalg.norm(perp)
    low = ee[2] < PUSH_Z + 0.012
    near_pre = jnp.linalg.norm(ee[:2] - pre) < 0.008
    on_line = (perp_n < 0.015) & (along < -0.02) & (along > -BEHIND - 0.02)

    nxt = jnp.select(
        [phase == APPROACH, phase == DESCEND],
        [
            jnp.where(near_pre, DESCEND, APPROACH),
            jnp.where(jnp.linalg.norm(ee[:2] - pre) > 0.02, APPROACH, jnp.where(low, PUSH, DESCEND)),
        ],
        jnp.where(on_line & low, PUSH, APPROACH),
    )
    timer = jnp.where(nxt == phase, timer + 1, 0)
    phase = nxt

    hover = jnp.concatenate([pre, jnp.full(1, HOVER_Z)])
    lowered = jnp.concatenate([pre, jnp.full(1, PUSH_Z)])
    push_xy = ee[:2] + PUSH_SPEED * u - 0.6 * perp
    pushed = jnp.concatenate([push_xy, jnp.full(1, PUSH_Z)])
    target = jnp.select([phase == APPROACH, phase == DESCEND], [hover, lowered], pushed)
    # Approach: rise first when low and not yet at the start point, so the fingers never
    # sweep the block sideways.
    rising = (phase == APPROACH) & (ee[2] < HOVER_Z - 0.03) & ~near_pre
    away = e / jnp.maximum(jnp.linalg.norm(e), 1e-6)
    target = jnp.where(rising, jnp.concatenate([ee[:2] + 0.01 * away, jnp.full(1, HOVER_Z)]), target)
    action = jnp.concatenate([C.move_to(ee, target, 0.02), jnp.ones(1)]).astype(jnp.float32)
    return action, (phase, timer)


@register
class Push(C.ObjectFamily, TaskFamily):
    name = "push"
    n_colour_args = 2
    episode_length = 100
    instruction_templates = (
        "push the {c0} block to the {c1} goal region",
        "slide the {c0} block onto the {c1} goal",
        "push the {c0} cube into the {c1} area",
        "move the {c0} block to the {c1} target by pushing it",
    )
    heldout_templates = (
        "nudge the {c0} block into the {c1} zone",
        "shove the {c0} cube over to the {c1} goal",
    )
    coloured_geoms = ("block0_geom", "goal0_geom", "block1_geom", "goal1_geom")
    _joints = ("block0_x", "block0_y")
    _mocaps = ("block1", "goal0", "goal1")

    def scene_xml(self) -> str:
        h = C.BLOCK_HALF
        return (
            push_block_xml("block0")
            + C.marker_xml("block1", "box", f"{h} {h} {h}", h)
            + C.marker_xml("goal0", "cylinder", f"{GOAL_DRAW_R} 0.001", 0.001)
            + C.marker_xml("goal1", "cylinder", f"{GOAL_DRAW_R} 0.001", 0.001)
        )

    def sample(self, key, args, split, mj_model) -> dict:
        """info: qpos_objects [2], colour_ids int32 [4], xy float32 [4, 2] (block0, goal0, block1, goal1)."""
        self._ensure(mj_model)
        kc, kp = jax.random.split(key)
        xy = C.place_xy(kp, 4, XY_LO, XY_HI, 0.11)
        return {"qpos_objects": xy[0].astype(jnp.float32), "colour_ids": C.sample_colours(kc, args, split, 4), "xy": xy}

    def reset_data(self, data, info):
        xy, h = info["xy"], C.BLOCK_HALF
        data = self.set_mocap(data, "block1", jnp.concatenate([xy[2], jnp.full(1, h)]))
        data = self.set_mocap(data, "goal0", jnp.concatenate([xy[1], jnp.full(1, 0.001)]))
        return self.set_mocap(data, "goal1", jnp.concatenate([xy[3], jnp.full(1, 0.001)]))

    def _block(self, data) -> jax.Array:
        return jnp.stack(
            [self.qpos(data, "block0_x"), self.qpos(data, "block0_y"), jnp.asarray(C.BLOCK_HALF, data.qpos.dtype)]
        ).astype(jnp.float32)

    def success(self, data, info) -> jax.Array:
        return C.xy_dist(self._block(data), info["xy"][1]) < GOAL_R

    def privileged_state(self, data, info) -> dict:
        xy = info["xy"]
        return {
            "block_pos": self._block(data),
            "goal_pos": jnp.concatenate([xy[1], jnp.zeros(1)]).astype(jnp.float32),
            "distractor_xy": jnp.concatenate([xy[2], xy[3]]).astype(jnp.float32),
        }

    def failure_points(self, state):
        """The block to push, and the distractor block (the goals are reached through it)."""
        return C.block_points(state["block_pos"], state["distractor_xy"][..., :2])

    def goal_points(self, state):
        """The block, its named goal and the other one."""
        return C.goal_triplet(state["block_pos"], state["goal_pos"], state["distractor_xy"])

    def expert_init(self):
        return (jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    def expert(self, state, expert_state):
        return push_expert(state["ee_pos"], state["block_pos"], state["goal_pos"], expert_state)
