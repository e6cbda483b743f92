"""The contract between the env core (`envs_mjx/env.py`) and a task family.

A task family is one small module in `envs_mjx/tasks/` that defines a `TaskFamily`
subclass and registers it with `@register`. The env core owns the Panda, the table, the
cameras, the controller and rendering; a family adds its objects to the scene and defines
the layout sampler, the per-step scripted dynamics (e.g. a block sliding at constant
speed), the success predicate, the privileged state and the scripted expert.

Colours are not baked into the MJCF: every object a family adds has a neutral rgba, and
`sample` returns per-episode colour assignments that the env turns into a per-env
`geom_rgba` array passed to the renderer. One compiled env therefore serves every colour
combination of a family, and mixed-colour batches run under one `jax.vmap`.

Task strings: "family" or "family/colour" or "family/colour/colour" (e.g.
"pick_place/red/green"); `TaskFamily.parse` turns the colour words into `TaskArgs`
(integer colour indices into `COLOURS`); missing colours are drawn per episode.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp

# The colour vocabulary the instructions use. Index = colour id.
COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.12, 0.10),
    "green": (0.15, 0.70, 0.20),
    "blue": (0.15, 0.30, 0.90),
    "yellow": (0.95, 0.85, 0.10),
    "purple": (0.60, 0.20, 0.75),
    "orange": (0.98, 0.55, 0.10),
}
COLOUR_NAMES = tuple(COLOURS)

SPLITS = ("seen", "unseen-scene", "unseen-combo")

# Which instructions an env draws (EnvConfig.instructions): "train", the family's
# `instruction_templates` (demos and the default evaluation); "heldout", its
# `heldout_templates`, paraphrases no demo ever uses (language generalisation); "colour", the
# bare colour words of the goal (e.g. "red", "red green"): the target's identity handed to
# the policy without the language around it.
INSTRUCTION_SETS = ("train", "heldout", "colour")


@dataclasses.dataclass(frozen=True)
class TaskArgs:
    """Static arguments parsed from a task string (colour ids; -1 = drawn per episode)."""

    family: str
    colours: tuple[int, ...] = ()

    @property
    def name(self) -> str:
        return "/".join([self.family, *(COLOUR_NAMES[c] for c in self.colours if c >= 0)])


def target_points(state: dict) -> tuple[jax.Array, jax.Array] | None:
    """(target [..., 3], distractors [..., n, 3]) from a privileged state's `target_pos` and
    `distractor_pos` (n position triples, flattened), or None where it lacks either."""
    if not {"target_pos", "distractor_pos"} <= set(state) or state["distractor_pos"].shape[-1] % 3:
        return None
    target = state["target_pos"]
    return target, state["distractor_pos"].reshape(*target.shape[:-1], -1, 3)


class TaskFamily:
    """Base class of a task family. Subclasses override the hooks below.

    All hooks except `scene_xml`, `instruction` and `parse` are pure JAX functions of one
    env (no batch axis) and must be vmappable and jittable.
    """

    name: ClassVar[str]
    n_colour_args: ClassVar[int] = 1  # how many colour words the task string takes
    episode_length: ClassVar[int] = 100  # control steps
    instruction_templates: ClassVar[tuple[str, ...]] = ()
    # Paraphrases of the same goals, kept out of every demo (INSTRUCTION_SETS "heldout").
    heldout_templates: ClassVar[tuple[str, ...]] = ()
    # Geom names coloured by `info["colour_ids"]`: entry i (a name, or a tuple of names for a
    # multi-geom object) gets COLOURS[colour_ids[i]]. Empty: the env uses the named geoms of
    # `scene_xml()` in document order, one per colour id.
    coloured_geoms: ClassVar[tuple] = ()
    # Seconds per control step; the env sets it from EnvConfig.ctrl_dt before `bind`, so
    # time-based task dynamics (moving objects) follow the configured control rate.
    ctrl_dt: float = 0.05
    # Factor on moving objects' drawn speeds; the env sets it from EnvConfig.object_speed.
    speed_scale: float = 1.0

    def scene_xml(self) -> str:
        """MJCF fragment (children of <worldbody>) with this family's objects."""
        raise NotImplementedError

    def sample(self, key: jax.Array, args: TaskArgs, split: str, mj_model: Any) -> dict:
        """Draw a layout: returns a dict of arrays (the task's `info` pytree), including
        `qpos_objects` (values for this family's joints) and `colour_ids` per object."""
        raise NotImplementedError

    def bind(self, mj_model: Any) -> None:
        """Called once by the env after compiling the scene, before any other hook: resolve
        joint/body/mocap names to indices here (host-side; default: nothing)."""

    def reset_data(self, data: Any, info: dict) -> Any:
        """Applied by the env at reset after `qpos_objects` are written and before the first
        forward/observation: place mocap bodies etc. from `info` (default: none)."""
        return data

    def reward(self, data: Any, info: dict, success: jax.Array) -> jax.Array:
        """Scalar float32 reward (default: 1 on success, else 0)."""
        return success.astype(jnp.float32)

    def pre_step(self, data: Any, info: dict, t: jax.Array) -> Any:
        """Scripted world dynamics applied before each control step (default: none)."""
        return data

    def success(self, data: Any, info: dict) -> jax.Array:
        raise NotImplementedError

    def privileged_state(self, data: Any, info: dict) -> dict:
        """Dict of float32 arrays for the expert (never seen by the learned policy)."""
        raise NotImplementedError

    def failure_points(self, state: dict) -> tuple[jax.Array, jax.Array] | None:
        """Where the end effector must go and where a wrong choice would take it, for the
        rollout's failure analysis: (target [..., 3], distractors [..., n, 3]) in metres from
        the privileged `state` (leading batch axes kept), or None where the family has none.
        Default: the state's `target_pos` and `distractor_pos` (`target_points`)."""
        return target_points(state)

    def goal_points(self, state: dict) -> tuple[jax.Array, jax.Array, jax.Array] | None:
        """For families that move an object to a goal, the rollout's goal analysis: (the
        object [..., 3], its named goal [..., 3], the other goals [..., n, 3]) in metres from
        the privileged `state` (leading batch axes kept); None (the default) elsewhere."""
        return None

    def expert_init(self) -> Any:
        return jnp.zeros((), jnp.int32)

    def expert(self, state: dict, expert_state: Any) -> tuple[jax.Array, Any]:
        """(privileged state, expert state) -> (action float32 [4], expert state)."""
        raise NotImplementedError

    def templates(self, which: str = "train") -> tuple[str, ...]:
        """The instruction templates of one of INSTRUCTION_SETS ({c0}, {c1}: colour words)."""
        if which == "train":
            return self.instruction_templates
        if which == "heldout":
            return self.heldout_templates
        if which == "colour":
            return (" ".join(f"{{c{i}}}" for i in range(self.n_colour_args)),)
        raise ValueError(f"unknown instruction set {which!r}; choose one of {', '.join(INSTRUCTION_SETS)}")

    def instruction(self, info_host: dict, rng, which: str = "train") -> str:
        """Host-side: plain-text instruction for one episode (rng: numpy Generator), drawn
        from the templates of instruction set `which`."""
        raise NotImplementedError


FAMILIES: dict[str, type[TaskFamily]] = {}


def register(cls: type[TaskFamily]) -> type[TaskFamily]:
    FAMILIES[cls.name] = cls
    return cls


def parse_task(task: str) -> TaskArgs:
    """'pick_place/red/green' -> TaskArgs; clear one-line errors on bad input."""
    parts = task.strip().split("/")
    family = parts[0]
    if family not in FAMILIES:
        raise ValueError(
            f"unknown task family {family!r}; known: {', '.join(sorted(FAMILIES))} "
            "(run `python -m envs_mjx.tasks list`)"
        )
    n = FAMILIES[family].n_colour_args
    words = parts[1:]
    if len(words) > n:
        raise ValueError(f"task {task!r}: family {family!r} takes at most {n} colour word(s)")
    ids = []
    for w in words:
        if w not in COLOURS:
            raise ValueError(f"task {task!r}: unknown colour {w!r}; known: {', '.join(COLOUR_NAMES)}")
        ids.append(COLOUR_NAMES.index(w))
    ids += [-1] * (n - len(ids))
    return TaskArgs(family, tuple(ids))
