"""Batched MJX Panda env core: functional reset/step (see docs/ARCHITECTURE.md).

    env = make_env("reach/red", split="seen", cfg=EnvConfig())
    state = jax.vmap(env.reset)(keys)                      # batch with vmap
    state = jax.vmap(env.step)(state, actions)             # actions float32 [B, 4]

One control step (ctrl_dt = 0.05 s) = task `pre_step` -> EE target update + one DLS IK step
(controller.py) -> `n_substeps` MJX physics steps of ctrl_dt / n_substeps (10 × 5 ms) ->
kinematics -> success / reward / done -> render. Episodes end at success, at
`episode_length` control steps, or on a physics NaN; once `done` the state is frozen (later
steps return it unchanged), so `success`/`done` are sticky and whole episodes run in one
`lax.scan`.

`State.info` holds: "task" (the family's `sample` dict), "geom_rgba" float32 [ngeom, 4]
(per-episode colours for the renderer), "ee_target" float32 [3], "grip" float32,
"nan" bool (physics went non-finite; the step was rolled back and the episode ended),
"nan_action" bool (the last action had a NaN; it was replaced by zeros).
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from typing import Any, Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs_mjx import controller as ctl
from envs_mjx import panda
from envs_mjx.tasks import COLOUR_NAMES, FAMILIES, INSTRUCTION_SETS, SPLITS, TaskFamily, parse_task
from envs_mjx.tasks.base import COLOURS

# Scene colours (table, floor, backdrop) per split. `unseen-scene` draws from palettes that
# never appear in `seen`; none is close to an instruction colour.
SEEN_SCENE = np.array([[0.62, 0.48, 0.34, 1], [0.30, 0.32, 0.36, 1], [0.78, 0.80, 0.84, 1]], np.float32)
UNSEEN_SCENES = np.array(
    [
        [[0.36, 0.40, 0.46, 1], [0.55, 0.50, 0.42, 1], [0.92, 0.90, 0.80, 1]],  # slate table, sand floor
        [[0.85, 0.85, 0.82, 1], [0.20, 0.22, 0.18, 1], [0.55, 0.62, 0.68, 1]],  # white table, dark floor
        [[0.42, 0.30, 0.24, 1], [0.62, 0.64, 0.60, 1], [0.40, 0.36, 0.44, 1]],  # dark wood, grey-violet wall
        [[0.50, 0.56, 0.48, 1], [0.40, 0.28, 0.22, 1], [0.95, 0.95, 0.95, 1]],  # sage table, brown floor
    ],
    np.float32,
)

# Largest EnvConfig.scene_jitter: the unseen palettes differ from SEEN_SCENE by at least 0.17
# in some channel (L-inf), so a seen palette jittered by at most 0.08 per channel stays at least
# 0.09 from every unseen one, and the `unseen-scene` split stays unseen.
SCENE_JITTER_MAX = 0.08

# EE start box at reset (m), unless the family's sample() returns "ee_start" [3].
EE_START_LO = (0.36, -0.15, 0.20)
EE_START_HI = (0.56, 0.15, 0.32)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    image_size: int = 64  # H = W of every camera
    ctrl_dt: float = 0.05  # s per control step
    n_substeps: int = 10  # physics steps per control step (timestep = ctrl_dt / n_substeps)
    max_delta: float = 0.02  # m per axis per control step
    render: bool = True  # False: images are zeros (physics-only runs)
    cameras: tuple[str, ...] = ("front", "wrist")
    episode_length: int = 0  # 0: the task family's default
    shadows: bool = False
    solver_iterations: int = 4
    ls_iterations: int = 6
    instructions: str = "train"  # which templates `instruction` draws (tasks.base.INSTRUCTION_SETS)
    object_speed: float = 1.0  # factor on the moving tasks' object speeds (0: the objects stand still)
    front_view: str = "scene"  # the front camera's pose (panda.FRONT_VIEWS: "scene" or the closer "table")
    # Domain randomisation of recorded demos: each episode offsets every RGB channel of the
    # seen scene colours (table, floor, backdrop) by a uniform draw in [-scene_jitter,
    # scene_jitter]; object colours are never changed (they are the instruction's words), the
    # unseen-scene split keeps its own palettes, and evaluation always runs at 0.
    scene_jitter: float = 0.0

    def __post_init__(self):
        if self.instructions not in INSTRUCTION_SETS:
            raise ValueError(
                f"EnvConfig.instructions={self.instructions!r} must be one of {', '.join(INSTRUCTION_SETS)}"
            )
        if self.front_view not in panda.FRONT_VIEWS:
            raise ValueError(f"EnvConfig.front_view={self.front_view!r} must be one of {', '.join(panda.FRONT_VIEWS)}")
        if not (isinstance(self.image_size, int) and 8 <= self.image_size <= 1024):
            raise ValueError(f"EnvConfig.image_size={self.image_size!r} must be an int in [8, 1024]")
        if not (isinstance(self.n_substeps, int) and self.n_substeps >= 1):
            raise ValueError(f"EnvConfig.n_substeps={self.n_substeps!r} must be an int >= 1")
        if not 0.001 <= self.ctrl_dt / self.n_substeps <= 0.02:
            raise ValueError(
                f"EnvConfig: physics timestep ctrl_dt/n_substeps = {self.ctrl_dt / self.n_substeps:.4g} s "
                "must be in [0.001, 0.02] s (default 0.05 s / 10)"
            )
        if isinstance(self.object_speed, bool) or not (
            isinstance(self.object_speed, (int, float)) and 0 <= self.object_speed <= 10
        ):
            raise ValueError(f"EnvConfig.object_speed={self.object_speed!r} must be a number in [0, 10] (1: as drawn)")
        if isinstance(self.scene_jitter, bool) or not (
            isinstance(self.scene_jitter, (int, float)) and 0 <= self.scene_jitter <= SCENE_JITTER_MAX
        ):
            raise ValueError(
                f"EnvConfig.scene_jitter={self.scene_jitter!r} must be a number in [0, {SCENE_JITTER_MAX}] "
                "(larger offsets reach the unseen-scene palettes)"
            )
        if not 0 < self.max_delta <= 0.1:
            raise ValueError(f"EnvConfig.max_delta={self.max_delta} must be in (0, 0.1] m")
        if isinstance(self.cameras, str) or not self.cameras:
            raise ValueError(f"EnvConfig.cameras={self.cameras!r} must be a non-empty tuple of camera names")
        if isinstance(self.episode_length, bool) or not isinstance(self.episode_length, int) or self.episode_length < 0:
            raise ValueError("EnvConfig.episode_length must be an int >= 0 (0 = task default)")
        for name in ("solver_iterations", "ls_iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"EnvConfig.{name}={v!r} must be an int >= 1")

    def to_dict(self) -> dict:
        """The fields as a dict for recordings' meta and hashes; `object_speed`, `front_view`
        and `scene_jitter` at their defaults are left out, so recordings made before they
        existed keep their hash."""
        d = dataclasses.asdict(self)
        for name, default in (("object_speed", 1.0), ("front_view", "scene"), ("scene_jitter", 0.0)):
            if d[name] == default:
                del d[name]
        return d


@struct.dataclass
class State:
    data: mjx.Data
    obs: dict  # {camera: uint8 [H, W, 3], ..., "state": {name: float32 [...]}}
    reward: jax.Array  # float32 []
    success: jax.Array  # bool []
    done: jax.Array  # bool []
    step_count: jax.Array  # int32 []
    info: dict


def _zero_renderer(n_cams: int, size: int):
    def render(data, geom_rgba=None):
        return (jnp.zeros((n_cams, size, size, 3), jnp.uint8), jnp.zeros((n_cams, size, size), jnp.float32))

    return render


class Env:
    """One task family + split on the Panda scene. `reset`/`step` are pure (jit/vmap them)."""

    def __init__(self, task: str, split: str, cfg: EnvConfig):
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; known: {', '.join(SPLITS)}")
        if not isinstance(cfg, EnvConfig):
            raise TypeError(f"cfg must be an EnvConfig, got {type(cfg).__name__}")
        self.args = parse_task(task)
        self.task_name, self.split, self.cfg = task, split, cfg
        self.family: TaskFamily = FAMILIES[self.args.family]()
        self.episode_length = int(cfg.episode_length or self.family.episode_length)

        self.xml = panda.build_scene_xml(self.family.scene_xml(), front_view=cfg.front_view)
        m = mujoco.MjModel.from_xml_string(self.xml)
        m.opt.timestep = cfg.ctrl_dt / cfg.n_substeps
        m.opt.iterations = cfg.solver_iterations
        m.opt.ls_iterations = cfg.ls_iterations
        self.mj_model = m
        self.family.ctrl_dt = float(cfg.ctrl_dt)
        self.family.speed_scale = float(cfg.object_speed)
        self.family.bind(m)
        self.mx = mjx.put_model(m)
        self.idx = panda.robot_index(m)
        self.ctrl_cfg = ctl.ControllerConfig(max_delta=cfg.max_delta)
        self._n_obj_qpos = m.nq - panda.N_ROBOT_QPOS

        for cam in cfg.cameras:
            if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam) < 0:
                raise ValueError(f"EnvConfig.cameras: no camera {cam!r} in the scene (have: front, wrist)")
        self.render_fn: Callable = _zero_renderer(len(cfg.cameras), cfg.image_size)
        self.renderer = None
        if cfg.render:
            from envs_mjx import render as _render

            self.renderer = _render.make_renderer(
                m, camera_names=cfg.cameras, height=cfg.image_size, width=cfg.image_size, shadows=cfg.shadows
            )
            self.render_fn = self.renderer.render

        self._base_rgba = np.array(m.geom_rgba, np.float32)
        self._scene_gids = np.array([panda.geom_id(m, g) for g in panda.SCENE_GEOMS], np.int32)
        self._colour_gids = self._resolve_coloured_geoms()
        self._colour_table = np.array([[*COLOURS[c], 1.0] for c in COLOUR_NAMES], np.float32)
        # reset/step are traced once per process and shape (jax caches an inner jit's jaxpr):
        # jit(vmap(step)), a rollout scan and any other program built from them reuse the
        # trace instead of re-tracing MJX (seconds of Python each). XLA inlines them.
        self._reset_jit = jax.jit(self._reset)
        self._step_jit = jax.jit(self._step)
        self._sample_task_jit = jax.jit(self._sample_task)

    # -- setup helpers -----------------------------------------------------------------------

    def _resolve_coloured_geoms(self) -> list[np.ndarray]:
        names = tuple(self.family.coloured_geoms)
        if not names:
            root = ET.fromstring(f"<worldbody>{self.family.scene_xml()}</worldbody>")
            names = tuple(g.get("name") for g in root.iter("geom") if g.get("name"))
        out = []
        for entry in names:
            group = (entry,) if isinstance(entry, str) else tuple(entry)
            out.append(np.array([panda.geom_id(self.mj_model, g) for g in group], np.int32))
        return out

    def _geom_rgba(self, key: jax.Array, colour_ids: jax.Array) -> jax.Array:
        """float32 [ngeom, 4]: model colours, split scene colours, task colours."""
        rgba = jnp.asarray(self._base_rgba)
        if self.split == "unseen-scene":
            scene = jnp.asarray(UNSEEN_SCENES)[jax.random.randint(key, (), 0, len(UNSEEN_SCENES))]
        else:
            scene = jnp.asarray(SEEN_SCENE)
            if self.cfg.scene_jitter > 0:
                j = self.cfg.scene_jitter
                offset = jax.random.uniform(key, (scene.shape[0], 3), minval=-j, maxval=j)
                scene = scene.at[:, :3].set(jnp.clip(scene[:, :3] + offset, 0.0, 1.0))
        rgba = rgba.at[self._scene_gids].set(scene)
        n = colour_ids.shape[0]
        if n != len(self._colour_gids):
            raise ValueError(
                f"task {self.args.family!r}: sample() gives {n} colour_ids but "
                f"{len(self._colour_gids)} coloured geoms (set TaskFamily.coloured_geoms)"
            )
        table = jnp.asarray(self._colour_table)
        for i, gids in enumerate(self._colour_gids):
            rgba = rgba.at[gids].set(table[colour_ids[i]])
        return rgba

    # -- pure functions ----------------------------------------------------------------------

    def _fwd(self, d: mjx.Data) -> mjx.Data:
        """Positions-only update so observations, IK and rendering see the current qpos."""
        return mjx.camlight(self.mx, mjx.com_pos(self.mx, mjx.kinematics(self.mx, d)))

    def _observe(self, d: mjx.Data, info: dict) -> dict:
        rgb, _ = self.render_fn(d, info["geom_rgba"])
        obs = {cam: rgb[i] for i, cam in enumerate(self.cfg.cameras)}
        r = self.idx
        st = {
            "ee_pos": d.site_xpos[r.ee_site].astype(jnp.float32),
            "ee_target": info["ee_target"].astype(jnp.float32),
            "finger_width": jnp.sum(d.qpos[r.finger_qpos], keepdims=True).astype(jnp.float32),
            "qpos_arm": d.qpos[r.arm_qpos].astype(jnp.float32),
        }
        st.update(self.family.privileged_state(d, info["task"]))
        obs["state"] = st
        return obs

    def reset(self, key: jax.Array) -> State:
        """key: PRNG key (one env) -> State."""
        return self._reset_jit(key)

    def sample_task(self, key: jax.Array) -> dict:
        """key: PRNG key (one env) -> the task layout `reset(key)` puts in `info["task"]`, without
        physics or rendering: a small program, enough for `instruction` (evaluation plans
        its instructions with it instead of compiling a whole reset)."""
        return self._sample_task_jit(key)

    def _sample_task(self, key: jax.Array) -> dict:
        k_task = jax.random.split(key, 3)[0]  # the first of `_reset`'s three keys
        return self.family.sample(k_task, self.args, self.split, self.mj_model)

    def _reset(self, key: jax.Array) -> State:
        _, k_ee, k_scene = jax.random.split(key, 3)
        tinfo = self._sample_task(key)
        if "qpos_objects" not in tinfo or "colour_ids" not in tinfo:
            raise ValueError(f"task {self.args.family!r}: sample() must return 'qpos_objects' and 'colour_ids'")
        qobj = jnp.asarray(tinfo["qpos_objects"], jnp.float32).reshape(-1)
        if qobj.shape[0] != self._n_obj_qpos:
            raise ValueError(
                f"task {self.args.family!r}: qpos_objects has {qobj.shape[0]} values, the scene "
                f"has {self._n_obj_qpos} task qpos"
            )
        d = mjx.make_data(self.mx)
        qpos = jnp.concatenate([jnp.asarray(panda.HOME_QPOS), qobj]).astype(d.qpos.dtype)
        d = d.replace(qpos=qpos)
        d = self.family.reset_data(d, tinfo)
        ee_start = tinfo.get("ee_start")
        if ee_start is None:
            ee_start = jax.random.uniform(k_ee, (3,), minval=jnp.asarray(EE_START_LO), maxval=jnp.asarray(EE_START_HI))
        ee_start = ctl.update_target(jnp.asarray(ee_start, jnp.float32), jnp.zeros(3), self.ctrl_cfg)
        d = ctl.solve_ik(self.mx, d, ee_start, self.idx, self.ctrl_cfg)
        ctrl = jnp.zeros((self.mx.nu,), d.ctrl.dtype).at[:7].set(d.qpos[self.idx.arm_qpos]).at[7].set(panda.FINGER_OPEN)
        # solve_ik left kinematics + com_pos current for this qpos (ctrl does not change them):
        # only the cameras/lights are missing (no second kinematics pass in the program).
        d = mjx.camlight(self.mx, d.replace(ctrl=ctrl))
        info = {
            "task": tinfo,
            "geom_rgba": self._geom_rgba(k_scene, jnp.asarray(tinfo["colour_ids"])),
            "ee_target": d.site_xpos[self.idx.ee_site].astype(jnp.float32),
            "grip": jnp.zeros((), jnp.float32),
            "nan": jnp.zeros((), bool),
            "nan_action": jnp.zeros((), bool),
        }
        success = jnp.asarray(self.family.success(d, tinfo), bool)
        return State(
            data=d,
            obs=self._observe(d, info),
            reward=jnp.zeros((), jnp.float32),
            success=success,
            done=success,
            step_count=jnp.zeros((), jnp.int32),
            info=info,
        )

    def step(self, state: State, action: jax.Array) -> State:
        """state (one env), action float32 [4] = (dx, dy, dz, grip) -> State."""
        action = jnp.asarray(action)
        if action.shape != (4,):
            raise ValueError(
                f"action must have shape (4,) = (dx, dy, dz, grip) per env, got {action.shape} "
                "(batch envs with jax.vmap(env.step))"
            )
        if not jnp.issubdtype(action.dtype, jnp.floating):
            raise TypeError(f"action must be floating point, got {action.dtype}")
        return self._step_jit(state, action.astype(jnp.float32))

    def _step(self, state: State, action: jax.Array) -> State:
        nan_action = ~jnp.all(jnp.isfinite(action))
        action = jnp.where(nan_action, jnp.zeros_like(action), action)

        d0, info0 = state.data, state.info
        tinfo = info0["task"]
        d = self.family.pre_step(d0, tinfo, state.step_count)
        ee_target = ctl.update_target(info0["ee_target"], action[:3], self.ctrl_cfg)
        ctrl = ctl.compute_ctrl(self.mx, d, ee_target, action[3], self.idx, self.ctrl_cfg)
        d = d.replace(ctrl=ctrl.astype(d.ctrl.dtype))
        # (One jitted program fusing the 10 substeps' position stages with the final _fwd via
        # a lax.cond compiles ~25% faster but runs ~40% slower on XLA:CPU: kept plain.)
        d = jax.lax.fori_loop(0, self.cfg.n_substeps, lambda _, x: mjx.step(self.mx, x), d)
        d = self._fwd(d)
        nan = ~(jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel)))
        d = jax.tree_util.tree_map(lambda a, b: jnp.where(nan, a, b), d0, d)

        info = {**info0, "ee_target": ee_target, "grip": action[3], "nan": nan, "nan_action": nan_action}
        success = jnp.asarray(self.family.success(d, tinfo), bool) & ~nan
        reward = jnp.asarray(self.family.reward(d, tinfo, success), jnp.float32)
        step_count = state.step_count + 1
        done = success | nan | (step_count >= self.episode_length)
        new = State(
            data=d,
            obs=self._observe(d, info),
            reward=reward,
            success=success,
            done=done,
            step_count=step_count,
            info=info,
        )
        return jax.tree_util.tree_map(lambda old, nw: jnp.where(state.done, old, nw), state, new)

    # -- host-side / expert --------------------------------------------------------------------

    def instruction(self, info_host: dict, rng: Any = 0) -> str:
        """Plain-text instruction for one episode. info_host: State.info (or its "task" dict)
        as numpy for ONE env; rng: numpy Generator or int seed (picks the template of the
        instruction set EnvConfig.instructions)."""
        tinfo = info_host.get("task", info_host)
        if not isinstance(rng, np.random.Generator):
            rng = np.random.default_rng(int(np.asarray(rng).reshape(-1)[0]) if np.ndim(rng) else int(rng))
        return self.family.instruction(jax.tree_util.tree_map(np.asarray, tinfo), rng, self.cfg.instructions)

    @property
    def expert(self) -> Callable:
        """(obs["state"], expert_state) -> (action float32 [4], expert_state); vmappable."""
        return self.family.expert

    def expert_init(self) -> Any:
        return self.family.expert_init()

    def failure_points(self, state: dict):
        """(target [..., 3], distractors [..., n, 3]) of obs["state"] for the failure
        analysis (`TaskFamily.failure_points`), or None."""
        return self.family.failure_points(state)

    def goal_points(self, state: dict):
        """(object [..., 3], goal [..., 3], other goals [..., n, 3]) of obs["state"] for the
        goal analysis (`TaskFamily.goal_points`), or None."""
        return self.family.goal_points(state)

    def expert_episode(
        self,
        key: jax.Array,
        keep: Callable | None = None,
        n_steps: int | None = None,
        action_noise: float = 0.0,
    ):
        """One whole episode of the scripted expert from `reset(key)`, in one lax.scan (vmap
        over keys, or `expert_batch`). Returns (final State, what `keep` kept of each step,
        stacked [n_steps, ...]): `keep(s, a, s2)` gets the state before the step, the
        expert's action and the state after it (None: nothing is kept). n_steps: default
        `episode_length`; a done episode's state stays frozen to the end.

        action_noise > 0 (metres): DART-style noise injection (Laskey et al., 2017). The env
        executes the expert's Δxyz plus Gaussian noise of this std per axis (gripper
        untouched), but `a` stays the expert's clean action for the state it saw. The reactive
        expert then corrects the drift, so the episode covers states slightly off the
        expert's own path: the states a learned policy reaches after small errors."""
        n = int(n_steps or self.episode_length)
        tick = self._expert_tick(key, keep, action_noise)

        def body(carry, t):
            s2, es, kept = tick(*carry, t)
            return (s2, es), kept

        (s, _), kept = jax.lax.scan(body, (self.reset(key), self.expert_init()), jnp.arange(n))
        return s, kept

    def expert_batch(
        self,
        keys: jax.Array,
        keep: Callable | None = None,
        n_steps: int | None = None,
        action_noise: float = 0.0,
        until_done: bool = False,
    ):
        """`expert_episode` of each key of uint32 [B, 2]: (final State [B], kept [B, n_steps,
        ...]).

        until_done: one lax.while_loop over the whole batch that stops once every episode is
        done, instead of stepping frozen states to n_steps. The final State and every
        episode's steps up to its `done` are the same; the steps after the batch's last done
        are zeros. The loop's step count is one scalar, so each step's kept values are written
        in place (a vmap of per-episode while loops would carry a per-episode count and
        select the whole kept buffer at every step)."""
        if not until_done:
            return jax.vmap(lambda k: self.expert_episode(k, keep, n_steps, action_noise))(keys)
        n = int(n_steps or self.episode_length)
        ticks = jax.vmap(lambda k, s, es, t: self._expert_tick(k, keep, action_noise)(s, es, t), (0, 0, 0, None))
        s0 = jax.vmap(self.reset)(keys)
        es0 = jax.vmap(lambda _: self.expert_init())(keys)
        spec = jax.eval_shape(lambda s, es: ticks(keys, s, es, 0)[2], s0, es0)
        buf = jax.tree_util.tree_map(lambda v: jnp.zeros((v.shape[0], n, *v.shape[1:]), v.dtype), spec)

        def body(carry):
            t, s, es, buf = carry
            s2, es, kept = ticks(keys, s, es, t)
            buf = jax.tree_util.tree_map(lambda b, v: jax.lax.dynamic_update_index_in_dim(b, v, t, 1), buf, kept)
            return t + 1, s2, es, buf

        carry = (jnp.int32(0), s0, es0, buf)
        _, s, _, kept = jax.lax.while_loop(lambda c: (c[0] < n) & ~jnp.all(c[1].done), body, carry)
        return s, kept

    def _expert_tick(self, key: jax.Array, keep: Callable | None, action_noise: float) -> Callable:
        """(s, expert state, t) -> (s2, expert state, kept) of one expert step of the episode
        of `key` (its DART noise drawn from `key` and t)."""
        k_noise = jax.random.fold_in(key, 1)  # reset keeps `key`: noise 0 = the same episode

        def tick(s, es, t):
            a, es = self.expert(s.obs["state"], es)
            a = jnp.asarray(a, jnp.float32)
            executed = a
            if action_noise > 0:
                eps = jax.random.normal(jax.random.fold_in(k_noise, t), (3,), jnp.float32)
                executed = a.at[:3].add(action_noise * eps)
            s2 = self.step(s, executed)
            return s2, es, (None if keep is None else keep(s, a, s2))

        return tick


def make_env(task: str, split: str = "seen", cfg: EnvConfig | None = None) -> Env:
    """task: "family" or "family/colour[/colour]" (see `python -m envs_mjx.tasks list`)."""
    if not isinstance(task, str) or not task:
        raise ValueError(f"task must be a non-empty string like 'reach/red', got {task!r}")
    return Env(task, split, cfg or EnvConfig())
