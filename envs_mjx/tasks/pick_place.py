"""pick up the <colour> block and place it on the <colour> plate.

Objects: the target block (x/y/z slide joints, graspable), a distractor block of another
colour (visual-only mocap: it never collides, which keeps MJX's contact list short), the
target plate and a distractor plate (visual-only mocap discs). Colour ids:
(block, plate, distractor block, distractor plate); the (block, plate) pairing is what
`unseen-combo` holds out. Success: the block rests on the target plate (centre within
PLATE_R) and the gripper has let go.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs_mjx.tasks import _common as C
from envs_mjx.tasks.base import TaskFamily, register

PLATE_R = 0.045
XY_LO, XY_HI = (0.40, -0.20), (0.62, 0.20)


@register
class PickPlace(C.ObjectFamily, TaskFamily):
    name = "pick_place"
    n_colour_args = 2
    episode_length = 100
    instruction_templates = (
        "pick up the {c0} block and place it on the {c1} plate",
        "put the {c0} block on the {c1} plate",
        "move the {c0} block onto the {c1} plate",
        "place the {c0} cube on the {c1} plate",
    )
    heldout_templates = (
        "set the {c0} block down on the {c1} dish",
        "transfer the {c0} cube to the {c1} plate",
    )
    coloured_geoms = ("block0_geom", "plate0_geom", "block1_geom", "plate1_geom")
    _joints = ("block0_x", "block0_y", "block0_z")
    _mocaps = ("block1", "plate0", "plate1")

    def scene_xml(self) -> str:
        return (
            C.block_xml("block0")
            + C.marker_xml("block1", "box", f"{C.BLOCK_HALF} {C.BLOCK_HALF} {C.BLOCK_HALF}", C.BLOCK_HALF)
            + C.marker_xml("plate0", "cylinder", f"{PLATE_R} 0.002", 0.002)
            + C.marker_xml("plate1", "cylinder", f"{PLATE_R} 0.002", 0.002)
        )

    def sample(self, key, args, split, mj_model) -> dict:
        """info: qpos_objects [3], colour_ids int32 [4], xy float32 [4, 2] (block0, plate0, block1, plate1)."""
        self._ensure(mj_model)
        kc, kp = jax.random.split(key)
        xy = C.place_xy(kp, 4, XY_LO, XY_HI, 0.11)
        return {
            "qpos_objects": jnp.concatenate([xy[0], jnp.zeros(1)]).astype(jnp.float32),
            "colour_ids": C.sample_colours(kc, args, split, 4),
            "xy": xy,
        }

    def reset_data(self, data, info):
        xy = info["xy"]
        data = self.set_mocap(data, "block1", jnp.concatenate([xy[2], jnp.full(1, C.BLOCK_HALF)]))
        data = self.set_mocap(data, "plate0", jnp.concatenate([xy[1], jnp.full(1, 0.002)]))
        return self.set_mocap(data, "plate1", jnp.concatenate([xy[3], jnp.full(1, 0.002)]))

    def success(self, data, info) -> jax.Array:
        b = C.block_pos(self, data, "block0")
        width = jnp.sum(data.qpos[self._rob.finger_qpos])
        return (C.xy_dist(b, info["xy"][1]) < PLATE_R) & (b[2] < C.BLOCK_HALF + 0.004) & (width > 0.05)

    def privileged_state(self, data, info) -> dict:
        xy = info["xy"]
        return {
            "block_pos": C.block_pos(self, data, "block0"),
            "plate_pos": jnp.concatenate([xy[1], jnp.zeros(1)]).astype(jnp.float32),
            "distractor_xy": jnp.concatenate([xy[2], xy[3]]).astype(jnp.float32),
        }

    def failure_points(self, state):
        """The block to pick, and the distractor block."""
        return C.block_points(state["block_pos"], state["distractor_xy"][..., :2])

    def goal_points(self, state):
        """The block, its named plate and the other one."""
        return C.goal_triplet(state["block_pos"], state["plate_pos"], state["distractor_xy"])

    def expert_init(self):
        return (jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    def expert(self, state, expert_state):
        return C.pick_place_expert(
            state["ee_pos"],
            state["finger_width"],
            state["block_pos"],
            state["plate_pos"],
            expert_state,
            place_z=C.BLOCK_HALF + 0.012,
        )
