"""Helpers shared by the task families (colour draws, layouts, model look-ups, expert moves).

Colour pairings and the `unseen-combo` split: every family draws `colour_ids` whose first
two entries form its "pairing" — (object colour, target colour) for two-colour families
(pick_place: block, plate; push: block, goal) and (target colour, paired distractor colour)
for one-colour families. Pairs (a, b) with (b - a) mod 6 == 1 (red/green, green/blue, ...,
orange/red) never appear in `seen`; `unseen-combo` draws only them; `unseen-scene` draws like
`seen` (its novelty is the table/floor/light scheme, which the env core applies). Colours
fixed by the task string are honoured in every split.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx.tasks.base import COLOUR_NAMES, SPLITS, TaskArgs

N_COLOURS = len(COLOUR_NAMES)
NEUTRAL_RGBA = "0.5 0.5 0.5 1"


def held_out(a: int, b: int) -> bool:
    return (b - a) % N_COLOURS == 1


def _pair_table(split: str, fixed: tuple[int, int]) -> np.ndarray:
    """All allowed (a, b) pairs, int32 [P, 2], for the split and the fixed colour ids."""
    pairs = []
    for a, b in itertools.permutations(range(N_COLOURS), 2):
        if fixed[0] >= 0 and a != fixed[0] or fixed[1] >= 0 and b != fixed[1]:
            continue
        pairs.append((a, b))
    both_fixed = fixed[0] >= 0 and fixed[1] >= 0
    if not both_fixed and split in SPLITS:
        want = split == "unseen-combo"
        pairs = [p for p in pairs if held_out(*p) == want] or pairs
    return np.asarray(pairs, np.int32)


def sample_colours(key: jax.Array, args: TaskArgs, split: str, n: int) -> jax.Array:
    """Distinct colour ids, int32 [n] (n >= 2): the pairing first, then distractor colours."""
    fixed = (tuple(args.colours) + (-1, -1))[:2]
    table = jnp.asarray(_pair_table(split, fixed))
    k1, k2 = jax.random.split(key)
    pair = table[jax.random.randint(k1, (), 0, table.shape[0])]
    perm = jax.random.permutation(k2, N_COLOURS)
    taken = (perm == pair[0]) | (perm == pair[1])
    rest = perm[jnp.argsort(taken, stable=True)][: n - 2]
    return jnp.concatenate([pair, rest]).astype(jnp.int32)


def place_xy(key: jax.Array, n: int, lo, hi, min_dist: float, n_cand: int = 32) -> jax.Array:
    """n points, float32 [n, 2], uniform in the box [lo, hi], pairwise >= min_dist apart
    where a candidate allows it (fixed-size rejection sampling, so it jits)."""
    lo, hi = jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)
    cand = jax.random.uniform(key, (n, n_cand, 2), minval=lo, maxval=hi)
    pts = [cand[0, 0]]
    for i in range(1, n):
        prev = jnp.stack(pts)
        d = jnp.linalg.norm(cand[i][:, None, :] - prev[None], axis=-1).min(axis=1)
        ok = d >= min_dist
        pts.append(cand[i, jnp.where(ok.any(), jnp.argmax(ok), jnp.argmax(d))])
    return jnp.stack(pts)


def qpos_adr(m, joint: str) -> int:
    import mujoco

    jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)
    if jid < 0:
        raise ValueError(f"joint {joint!r} not in the compiled model (scene_xml not added?)")
    return int(m.jnt_qposadr[jid])


def dof_adr(m, joint: str) -> int:
    import mujoco

    return int(m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)])


def mocap_id(m, body: str) -> int:
    import mujoco

    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    if bid < 0 or m.body_mocapid[bid] < 0:
        raise ValueError(f"mocap body {body!r} not in the compiled model")
    return int(m.body_mocapid[bid])


def move_to(ee: jax.Array, target: jax.Array, max_step: float) -> jax.Array:
    """Δxyz towards target, float32 [3], clipped per axis to max_step."""
    return jnp.clip(target - ee, -max_step, max_step)


def xy_dist(a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.linalg.norm(a[..., :2] - b[..., :2], axis=-1)


class ObjectFamily:
    """Mixin for the families in this package: resolves model indices once (`bind`, also
    called lazily from `sample`) and reads the robot's end effector and finger opening.

    Subclasses list what they need in `_joints` (qpos/dof addresses) and `_mocaps`.
    """

    _joints: tuple[str, ...] = ()
    _mocaps: tuple[str, ...] = ()

    def bind(self, m) -> None:
        from envs_mjx import panda

        self._q = {j: qpos_adr(m, j) for j in self._joints}
        self._v = {j: dof_adr(m, j) for j in self._joints}
        self._mc = {b: mocap_id(m, b) for b in self._mocaps}
        self._rob = panda.robot_index(m)
        self._bound = id(m)

    def _ensure(self, m) -> None:
        if getattr(self, "_bound", None) != id(m):
            self.bind(m)

    def robot_state(self, data) -> dict:
        """ee_pos float32 [3] (between the finger pads), finger_width float32 [1] (0..0.08 m)."""
        r = self._rob
        return {
            "ee_pos": data.site_xpos[r.ee_site].astype(jnp.float32),
            "finger_width": jnp.sum(data.qpos[r.finger_qpos], keepdims=True).astype(jnp.float32),
        }

    def qpos(self, data, joint: str) -> jax.Array:
        return data.qpos[self._q[joint]]

    def set_mocap(self, data, body: str, pos: jax.Array):
        return data.replace(mocap_pos=data.mocap_pos.at[self._mc[body]].set(pos))

    def instruction(self, info_host: dict, rng, which: str = "train") -> str:
        ids = np.asarray(info_host["colour_ids"]).astype(int)
        words = {f"c{i}": COLOUR_NAMES[c] for i, c in enumerate(ids)}
        templates = self.templates(which)
        return templates[int(rng.integers(len(templates)))].format(**words)


def pin(fam, data, joints: tuple[str, ...], values: jax.Array):
    """Hold slide joints at `values` [len(joints)] with zero velocity (placement joints)."""
    qa = jnp.asarray([fam._q[j] for j in joints])
    va = jnp.asarray([fam._v[j] for j in joints])
    return data.replace(qpos=data.qpos.at[qa].set(values), qvel=data.qvel.at[va].set(0.0))


BLOCK_HALF = 0.02  # 4 cm cube; the Panda opens to 8 cm


def block_xml(name: str) -> str:
    """A graspable block on x/y/z slide joints (no rotation). The z joint's lower limit is
    the table top, so the block needs no table contact; it collides with the robot only."""
    return f"""
<body name="{name}" pos="0 0 {BLOCK_HALF}">
  <joint name="{name}_x" type="slide" axis="1 0 0" damping="0.5"/>
  <joint name="{name}_y" type="slide" axis="0 1 0" damping="0.5"/>
  <joint name="{name}_z" type="slide" axis="0 0 1" range="0 0.4" damping="0.5"/>
  <geom name="{name}_geom" type="box" size="{BLOCK_HALF} {BLOCK_HALF} {BLOCK_HALF}" mass="0.05"
        friction="1.5 0.01 0.001" rgba="{NEUTRAL_RGBA}" contype="0" conaffinity="1" condim="3"/>
</body>"""


def marker_xml(name: str, gtype: str, size: str, z: float, rgba: str = NEUTRAL_RGBA) -> str:
    """A visual-only mocap marker (plate, goal region, distractor, moving target)."""
    return f"""
<body name="{name}" mocap="true" pos="0.5 0.4 {z}">
  <geom name="{name}_geom" type="{gtype}" size="{size}" rgba="{rgba}" contype="0" conaffinity="0"/>
</body>"""


def block_pos(fam, data, name: str) -> jax.Array:
    """World centre of a block_xml block, float32 [3]."""
    q = jnp.stack([fam.qpos(data, f"{name}_{a}") for a in "xyz"])
    return (q + jnp.array([0.0, 0.0, BLOCK_HALF])).astype(jnp.float32)


def block_points(block: jax.Array, distractor_xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`TaskFamily.failure_points` of a one-block task: the block [..., 3] to be handled, and
    the distractor block [..., 1, 3] resting on the table at `distractor_xy` [..., 2]."""
    d = jnp.concatenate([distractor_xy, jnp.full((*distractor_xy.shape[:-1], 1), BLOCK_HALF, distractor_xy.dtype)], -1)
    return block, d[..., None, :]


def goal_triplet(obj: jax.Array, goal: jax.Array, distractor_xy: jax.Array):
    """`TaskFamily.goal_points` of a one-object, two-goal task: the object [..., 3], its goal
    [..., 3] and the other goal [..., 1, 3] on the table at `distractor_xy[..., 2:4]` (the
    layout's (distractor object, distractor goal) pair)."""
    other = distractor_xy[..., 2:4]
    other = jnp.concatenate([other, jnp.zeros((*other.shape[:-1], 1), other.dtype)], -1)
    return obj, goal, other[..., None, :]


# Pick-and-place phase machine (expert state = (phase, timer) int32). Phases:
APPROACH, DESCEND, CLOSE, CARRY, LOWER, RELEASE = range(6)
_NO_LEAD = np.zeros(3, np.float32)  # a host constant: importing a task starts no jax backend


def pick_place_expert(ee, width, block, goal, es, lead=_NO_LEAD, carry_h=0.10, place_z=None):
    """Scripted grasp of `block` [3] and transport to above `goal` [3] (then lower to
    place_z and release; place_z=None: just hold it at goal). Returns (action [4], es)."""
    phase, timer = es
    hover = block + lead + jnp.array([0.0, 0.0, 0.07])
    at_block = block + lead
    near_xy = xy_dist(ee, block + lead) < 0.008
    low = ee[2] - block[2] < 0.008
    held = (jnp.linalg.norm(ee - block) < 0.03) & (width[0] < 2 * BLOCK_HALF + 0.006)
    above_goal = goal + jnp.array([0.0, 0.0, carry_h])
    at_goal_xy = xy_dist(ee, goal) < 0.01
    pz = goal[2] + 0.01 if place_z is None else place_z
    lower_to = goal.at[2].set(pz)

    nxt = jnp.select(
        [phase == APPROACH, phase == DESCEND, phase == CLOSE, phase == CARRY, phase == LOWER],
        [
            jnp.where(near_xy, DESCEND, APPROACH),
            jnp.where(low, CLOSE, jnp.where(xy_dist(ee, block + lead) > 0.02, APPROACH, DESCEND)),
            jnp.where(timer >= 3, CARRY, CLOSE),
            jnp.where(~held, APPROACH, jnp.where(at_goal_xy & (place_z is not None), LOWER, CARRY)),
            jnp.where(ee[2] < pz + 0.006, RELEASE, LOWER),
        ],
        RELEASE,
    )
    timer = jnp.where(nxt == phase, timer + 1, 0)
    phase = nxt
    target = jnp.select(
        [phase == APPROACH, phase == DESCEND, phase == CLOSE, phase == CARRY, phase == LOWER],
        [hover, at_block, at_block, above_goal, lower_to],
        ee + jnp.array([0.0, 0.0, 0.02]),
    )
    # Carry: rise first, then travel, so the block clears the distractors.
    rising = (phase == CARRY) & (ee[2] < above_goal[2] - 0.03) & ~at_goal_xy
    target = jnp.where(rising, ee.at[2].set(above_goal[2]), target)
    grip = jnp.where((phase >= CLOSE) & (phase <= LOWER), 1.0, 0.0)
    action = jnp.concatenate([move_to(ee, target, 0.02), grip[None]]).astype(jnp.float32)
    return action, (phase, timer)
