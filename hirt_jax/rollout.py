"""Batched closed-loop rollouts: whole episodes of B envs with a hierarchical policy in one jit.

The rollout joins an env and a model only through two pure functions:

    vlm_fn(image uint8 [B,H,W,3], tokens int32 [B,L]) -> latent float32 [B,D]
    policy_fn(frames uint8 [B,T,H,W,3], frame_mask bool [B,T], latent [B,D]) -> action f32 [B,4]

(or a `ChunkedPolicy` of learned action chunks, or a stateful `Policy`; `EXPERT`, an
`ExpertPolicy`, stands for the env's own scripted expert and becomes `expert_policy(env)` in
`make_rollout`). `env` is anything with the Env API of
docs/ARCHITECTURE.md: `reset(key) -> State`, `step(State, action[4]) -> State` for ONE env
(the rollout vmaps them), `State.obs["front"|"wrist"]` uint8 [H,W,3], `State.success`,
`State.done`; optionally `failure_points(obs["state"])`, the objects of the failure analysis,
and `goal_points(obs["state"])`, the object and goals of the goal analysis.

Semantics (exact; tested in tests/test_rollout.py)
--------------------------------------------------
Time is counted in control ticks s = 0 .. N-1 (N = episode length, ctrl_dt each). o_s is the
observation before action s is applied; tick s applies one action and steps the env once.

* The policy makes *calls*; call n starts at tick S_n, reads the frame history
  o_{S_n-T+1..S_n} (wrist camera; before the episode start the first frame is repeated and
  `frame_mask` is False there, exactly as `hirt_jax.data` builds training windows) and the
  newest *delivered* latent, and takes c_n >= 1 ticks: S_{n+1} = S_n + c_n. Its action is
  applied from tick S_n + c_n - 1 (one tick of compute is what the ideal simulation setting
  already grants: act on o_s during tick s) until the next call's action replaces it.
* The VLM is *launched* at policy calls n with n mod k == 0 (k = refresh interval) on the
  front image o_{S_n} and the instruction; its latent is *delivered* d ticks later (latency
  d): calls starting at a tick >= S_n + d use it, earlier calls keep the previous latent.
  With one policy call per tick (the default) this is exactly: the VLM runs at t ≡ 0 (mod k),
  and a latent computed at t_k is used from t_k + d on. d >= k means several latents are in
  flight at once (a pipelined VLM); the rollout keeps them in a small ring buffer.
* At most m VLM calls in flight (`vlm_in_flight=m`; default None: no limit, the pipelined
  VLM above): a due launch (n mod k == 0) that finds m launches not yet delivered at S_n is
  skipped, and the next due call tries again. m = 1 is one VLM worker that must finish a
  call before it takes the next image (a single device running the VLM beside the policy):
  with policy calls of h ticks and d > k * h, a new latent comes every
  P = k * ceil(d / (k * h)) calls (k * h * ceil(...) ticks), and the latent in use is up to
  P * h + d - 1 ticks old. In-turn mode has d = 0, so nothing is ever skipped there.
* Episode start (a choice, documented here): the world waits for the first latent and the
  first action. Launch 0 (t = 0) is delivered at tick 0 whatever d is, and the action of
  call 0 is applied from tick 0 whatever c_0 is. Staleness applies from then on.
* Non-due compute never runs: the VLM and the policy sit in `lax.cond`s whose predicates
  are *unbatched scalars* from a static, host-computed `Schedule` (scanned as xs), so they
  stay real conditionals (the batch lives inside the functions, nothing vmaps the cond).
  The VLM's cost per tick therefore scales as 1/k (bench/vlm_interval_cost.py shows it).
* Ideal mode (`Schedule.ideal(N, k, d)`): one policy call per tick, VLM launches at
  t ≡ 0 (mod k), delivered d ticks later. This is the paper's simulation setting for d = 0.
* Latency-aware mode (`Schedule.latency_aware(...)`): measured or given per-module compute
  times (scaled by a simulated hardware factor) become ticks: the world keeps moving while
  the models compute.
  - "parallel": the VLM runs beside the policy (HiRT's asynchronous mode): d = ceil(T_vlm /
    ctrl_dt) ticks of staleness; each policy call takes h = max(1, ceil(T_policy / ctrl_dt))
    ticks, and the previous action is held meanwhile.
  - "in-turn": one device runs the VLM, then the policy, in the same call: a VLM call's
    latent is used at once (d = 0) but that call takes ceil((T_vlm + T_policy) / ctrl_dt)
    ticks, stalling the policy; other calls take ceil(T_policy / ctrl_dt).
  A VLM-every-step policy (k = 1) thus acts every few ticks on the moving-target tasks.
* Termination: per env, the episode stops counting at its first success or when the env says
  done (limit, NaN); later ticks still run (the batch moves in lock-step) but change nothing
  in the results. `steps` = ticks until success (1-based) or the number of ticks counted.

Batches are sharded over all local devices along the env axis (`jax.sharding.Mesh`).
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from jax.tree_util import Partial

from hirt_jax.data import state_keys

VlmFn = Callable[[jax.Array, jax.Array], jax.Array]
PolicyFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

LATENCY_MODES = ("none", "parallel", "in-turn")

# XLA:GPU compile options for evaluation rollouts, which are compiled once and then run for
# seconds: GEMMs on cuBLAS instead of Triton (no Triton kernel is compiled per candidate
# tiling) and autotuning without its buffer initialisation and correctness checks. On one
# H100, 8 base-preset rollout programs compiled at once took 112-135 s instead of 292-334 s
# (BENCHMARKS.md, "GPU compile options"); autotuning off altogether (level 0) compiled as fast but ran the
# episodes several times slower.
GPU_ROLLOUT_COMPILE_OPTIONS = {"xla_gpu_enable_triton_gemm": False, "xla_gpu_autotune_level": 1}


def rollout_compiler_options() -> dict:
    """`GPU_ROLLOUT_COMPILE_OPTIONS` on a GPU backend ({} elsewhere), less any option the
    user set in $XLA_FLAGS (theirs wins)."""
    if jax.default_backend() != "gpu":
        return {}
    user = {f.split("=", 1)[0].lstrip("-") for f in os.environ.get("XLA_FLAGS", "").split()}
    return {k: v for k, v in GPU_ROLLOUT_COMPILE_OPTIONS.items() if k not in user}


# ----------------------------------------------------------------------------------------
# Schedule (host side, static)
# ----------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Schedule:
    """Static per-tick schedule of one episode (numpy, length N each). Build it with
    `Schedule.ideal` or `Schedule.latency_aware`; all envs of a batch share it.

    vlm_launch  bool  [N]  launch the VLM on o_s this tick (before the policy call)
    vlm_slot    int32 [N]  ring slot the launched latent is written to
    policy_call bool  [N]  a policy call starts this tick (reads o_s frames)
    read_slot   int32 [N]  ring slot of the newest delivered latent (read by the call)
    release     bool  [N]  the newest call's action becomes the applied action this tick
    n_slots     int        ring size (latents in flight + the one in use)
    """

    vlm_launch: np.ndarray
    vlm_slot: np.ndarray
    policy_call: np.ndarray
    read_slot: np.ndarray
    release: np.ndarray
    n_slots: int
    interval: int
    vlm_delay: int
    mode: str = "none"
    call_ticks: tuple[int, ...] = ()  # ticks per policy call (diagnostics)
    vlm_in_flight: int | None = None  # the limit it was built with (diagnostics; None: none)

    def __post_init__(self):
        n = len(self.vlm_launch)
        for f in ("vlm_slot", "policy_call", "read_slot", "release"):
            if len(getattr(self, f)) != n:
                raise ValueError(f"Schedule.{f} has length {len(getattr(self, f))}, expected {n}")

    def __hash__(self):  # usable as a static jit argument
        return hash(
            (
                self.length,
                self.interval,
                self.vlm_delay,
                self.mode,
                self.n_slots,
                self.vlm_launch.tobytes(),
                self.policy_call.tobytes(),
                self.read_slot.tobytes(),
                self.release.tobytes(),
            )
        )

    def __eq__(self, other):
        return isinstance(other, Schedule) and hash(self) == hash(other)

    @property
    def length(self) -> int:
        return len(self.vlm_launch)

    @property
    def n_vlm_calls(self) -> int:
        return int(self.vlm_launch.sum())

    @property
    def n_policy_calls(self) -> int:
        return int(self.policy_call.sum())

    def xs(self) -> dict:
        """The per-tick arrays as jnp (the scan's xs)."""
        return {
            "t": jnp.arange(self.length, dtype=jnp.int32),
            "vlm_launch": jnp.asarray(self.vlm_launch, bool),
            "vlm_slot": jnp.asarray(self.vlm_slot, jnp.int32),
            "policy_call": jnp.asarray(self.policy_call, bool),
            "read_slot": jnp.asarray(self.read_slot, jnp.int32),
            "release": jnp.asarray(self.release, bool),
        }

    # -- constructors --------------------------------------------------------------------
    @staticmethod
    def from_calls(
        length: int, call_ticks, interval: int, vlm_delay: int, mode: str = "none", vlm_in_flight: int | None = None
    ) -> "Schedule":
        """Builds the tick arrays from per-call durations (see the module doc).

        call_ticks: callable n -> ticks of policy call n (>= 1); interval k >= 1; vlm_delay
        d >= 0 ticks (delivery of launch j >= 1 at its launch tick + d; launch 0 at tick 0);
        vlm_in_flight: at most this many launches undelivered at once (None: no limit).
        """
        _check_interval(interval)
        _check_in_flight(vlm_in_flight)
        if vlm_delay < 0:
            raise ValueError(f"latency must be >= 0 control steps, got {vlm_delay}")
        if length < 1:
            raise ValueError(f"episode length must be >= 1, got {length}")
        starts, durs = [], []
        s, n = 0, 0
        while s < length:
            c = int(call_ticks(n))
            if c < 1:
                raise ValueError(f"policy call {n} takes {c} ticks; must be >= 1")
            starts.append(s), durs.append(c)
            s, n = s + c, n + 1
        launch_ticks, deliver = [], []
        for i, st in enumerate(starts):
            if i % interval:
                continue
            if vlm_in_flight is None or sum(dt > st for dt in deliver) < vlm_in_flight:
                launch_ticks.append(st)
                deliver.append(0 if i == 0 else st + vlm_delay)
        policy_call = np.zeros(length, bool)
        release = np.zeros(length, bool)
        vlm_launch = np.zeros(length, bool)
        launch_idx = np.full(length, -1, np.int64)
        for i, lt in enumerate(launch_ticks):
            vlm_launch[lt] = True
            launch_idx[lt] = i
        read_idx = np.zeros(length, np.int64)  # newest launch delivered by tick s
        j = 0
        for t in range(length):
            while j + 1 < len(deliver) and deliver[j + 1] <= t:
                j += 1
            read_idx[t] = j
        for i, (st, c) in enumerate(zip(starts, durs)):
            policy_call[st] = True
            r = st if i == 0 else st + c - 1
            if r < length:
                release[r] = True
        # Ring size: launches live from their launch until the next one is delivered.
        latest = np.maximum.accumulate(np.where(launch_idx >= 0, launch_idx, 0))
        n_slots = int((latest - read_idx).max()) + 1
        vlm_slot = np.where(launch_idx >= 0, launch_idx % n_slots, 0).astype(np.int32)
        return Schedule(
            vlm_launch,
            vlm_slot,
            policy_call,
            (read_idx % n_slots).astype(np.int32),
            release,
            n_slots,
            interval,
            vlm_delay,
            mode,
            tuple(durs),
            vlm_in_flight,
        )

    @staticmethod
    def ideal(length: int, interval: int = 1, latency: int = 0, vlm_in_flight: int | None = None) -> "Schedule":
        """One policy call per tick; VLM at t ≡ 0 (mod k), its latent used from t + d (with
        `vlm_in_flight`, launches that find that many undelivered are skipped)."""
        return Schedule.from_calls(length, lambda n: 1, interval, latency, "none", vlm_in_flight)

    @staticmethod
    def latency_aware(
        length: int,
        interval: int,
        t_vlm_s: float,
        t_policy_s: float,
        ctrl_dt: float = 0.05,
        mode: str = "in-turn",
        time_scale: float = 1.0,
        vlm_in_flight: int | None = None,
    ) -> "Schedule":
        """Compute times (seconds, at batch 1; multiplied by `time_scale`, e.g. 4.0 for
        hardware 4x slower than the one measured) turned into ticks of ctrl_dt.
        `vlm_in_flight` limits the VLM calls running at once (None: no limit); it matters in
        "parallel" mode only, as "in-turn" runs one at a time by construction."""
        if mode not in ("parallel", "in-turn"):
            raise ValueError(f"latency mode must be 'parallel' or 'in-turn', got {mode!r}")
        if min(t_vlm_s, t_policy_s) < 0 or time_scale <= 0 or ctrl_dt <= 0:
            raise ValueError("compute times must be >= 0, time_scale and ctrl_dt > 0")
        tv, tp = t_vlm_s * time_scale, t_policy_s * time_scale
        ticks = lambda sec: max(1, math.ceil(sec / ctrl_dt - 1e-9))  # noqa: E731
        _check_interval(interval)
        if mode == "parallel":
            d = math.ceil(tv / ctrl_dt - 1e-9)
            h = ticks(tp)
            return Schedule.from_calls(length, lambda n: h, interval, d, mode, vlm_in_flight)
        return Schedule.from_calls(
            length, lambda n: ticks(tv + tp) if n % interval == 0 else ticks(tp), interval, 0, mode, vlm_in_flight
        )


def _check_in_flight(m) -> None:
    if m is not None and (not isinstance(m, (int, np.integer)) or isinstance(m, bool) or m < 1):
        raise ValueError(f"VLM calls in flight must be an integer >= 1 or None (no limit), got {m!r}")


def _check_interval(k) -> None:
    if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 1:
        raise ValueError(f"VLM refresh interval must be an integer >= 1, got {k!r}")


# ----------------------------------------------------------------------------------------
# Policies
# ----------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Policy:
    """A (possibly stateful) policy for the rollout.

    init(state: batched env State) -> carry pytree (leading axis B)
    act(carry, state, frames [B,T,H,W,3], frame_mask [B,T], latent [B,D]) -> (action [B,4], carry)
    """

    init: Callable[[Any], Any]
    act: Callable[..., tuple[jax.Array, Any]]


def from_policy_fn(policy_fn: PolicyFn) -> Policy:
    """Wraps a stateless learned policy (frames, frame_mask, latent) -> action [B,4]."""
    return Policy(
        init=lambda state: jnp.zeros((), jnp.int32),
        act=lambda carry, state, frames, mask, latent: (policy_fn(frames, mask, latent).astype(jnp.float32), carry),
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ChunkedPolicy:
    """A learned policy predicting the actions of its call's tick and the next C - 1 ticks,
    executed by temporal ensembling (ACT, Zhao et al. 2023): each call's action is the mean of
    every live chunk's prediction for it (this call's and the previous C - 1 calls'), the one
    made a ticks ago weighted exp(-decay * a); the gripper closes where that mean of the
    chunks' 0/1 commands exceeds 1/2. decay = 0: a plain mean; large: this call's chunk alone.

    chunk_fn(frames, frame_mask, latent) -> actions f32 [B, C, 4] (env units), a Partial whose
    leaves are the weights, so the rollout takes them as arguments (`as_jit_arg`). Called
    directly it is a stateless policy_fn: the first action of a fresh chunk [B, 4]. The
    ensemble moves one slot per policy call: ticks and calls coincide in the ideal schedules
    and wherever a policy call takes one tick."""

    chunk_fn: Partial
    horizon: int = dataclasses.field(metadata=dict(static=True))
    decay: float = dataclasses.field(default=0.0, metadata=dict(static=True))

    def __call__(self, frames, frame_mask, latent):
        return self.chunk_fn(frames, frame_mask, latent)[:, 0]

    def as_policy(self) -> Policy:
        """The ensemble as a `Policy`: carry = (weighted sums of the predictions for this and
        the next C - 1 calls f32 [B, C, 4], their weights f32 [B, C])."""
        c = self.horizon
        w = jnp.exp(-self.decay * jnp.arange(c, dtype=jnp.float32))  # by age at use: slot j is j calls ahead

        def init(state):
            b = state.success.shape[0]
            return jnp.zeros((b, c, 4), jnp.float32), jnp.zeros((b, c), jnp.float32)

        def act(carry, state, frames, mask, latent):
            acc, wsum = carry
            chunk = self.chunk_fn(frames, mask, latent).astype(jnp.float32)
            acc, wsum = acc + w[None, :, None] * chunk, wsum + w[None]
            a = acc[:, 0] / wsum[:, :1]
            action = jnp.concatenate([a[:, :3], (a[:, 3:] > 0.5).astype(jnp.float32)], -1)
            shift = lambda x: jnp.concatenate([x[:, 1:], jnp.zeros_like(x[:, :1])], 1)  # noqa: E731
            return action, (shift(acc), shift(wsum))

        return Policy(init, act)


@dataclasses.dataclass(frozen=True)
class ExpertPolicy:
    """The scripted expert of whichever env a rollout is built for: `make_rollout(env, ...,
    EXPERT, ...)` runs `expert_policy(env)`. Lets one agent (`evaluate.expert_agent`) name the
    expert of every task before any env exists."""

    def for_env(self, env) -> Policy:
        """`expert_policy(env)`."""
        return expert_policy(env)


EXPERT = ExpertPolicy()


def expert_policy(env) -> Policy:
    """The env's scripted expert as a Policy (uses privileged `obs["state"]`, ignores the
    latent and frames), so `--expert` runs through the same rollout code path.
    act returns action float32 [B, 4] (Δxyz in m per control tick, gripper 0/1)."""

    def init(state):
        b = state.success.shape[0]
        e0 = env.expert_init() if hasattr(env, "expert_init") else jnp.zeros((), jnp.int32)
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x)), e0)

    def act(carry, state, frames, mask, latent):
        a, carry = jax.vmap(env.expert)(state.obs["state"], carry)
        return a.astype(jnp.float32), carry

    return Policy(init, act)


def as_jit_arg(fn: Callable | None) -> Partial | None:
    """`fn` as a `jax.tree_util.Partial`, a pytree whose bound arguments (model params) are its
    leaves, so it can be passed *as an argument* of a jitted function. Arrays a jitted
    function merely closes over are baked into the program as constants: for the `base`
    preset's 1.8 GB of weights XLA then compiles for minutes and holds a second copy.
    Bind params with `Partial(apply_fn, params)`; a plain function becomes a leafless Partial."""
    if fn is None or isinstance(fn, (Partial, ChunkedPolicy)):
        return fn
    return Partial(fn)


def null_vlm(image, tokens):
    """A VLM stand-in for policies that need no latent (experts): zeros [B, 1]."""
    return jnp.zeros((image.shape[0], 1), jnp.float32)


# ----------------------------------------------------------------------------------------
# Rollout
# ----------------------------------------------------------------------------------------
class RolloutResult(NamedTuple):
    """success bool [B]; steps int32 [B] (ticks to success, 1-based, else ticks counted);
    n_vlm int32 [] and n_policy int32 [] (calls executed, counted inside the conds);
    actions f32 [N,B,4] applied actions (if record_actions); front / wrist uint8
    [N+1,V,H,W,3] frames of the first V envs (if record_frames=V > 0), o_0 .. o_N;
    near_target / near_distractor f32 [B]: the closest the end effector came to the target
    and to any distractor over the counted ticks (m; for envs whose `failure_points` name
    them, else None): the failure analysis of `evaluate`. goal_start / goal_end f32 [B, 2]:
    the object's (x, y) distance to its named goal and to the nearest other goal at reset and
    after the last counted tick (m; for envs whose `goal_points` name them, else None);
    goal_closest f32 [B]: the closest the object came to its named goal over the counted
    ticks, reset included (m; None where goal_start is)."""

    success: jax.Array
    steps: jax.Array
    n_vlm: jax.Array
    n_policy: jax.Array
    actions: jax.Array | None = None
    front: jax.Array | None = None
    wrist: jax.Array | None = None
    near_target: jax.Array | None = None
    near_distractor: jax.Array | None = None
    goal_start: jax.Array | None = None
    goal_end: jax.Array | None = None
    goal_closest: jax.Array | None = None


# RolloutResult fields with a leading batch axis B (what `rollout` strips its padding from).
BATCHED_FIELDS = ("success", "steps", "near_target", "near_distractor", "goal_start", "goal_end", "goal_closest")


def _goal_distances(st: dict | None, points: Callable | None):
    """Privileged state [B, ...] -> f32 [B, 2]: the object's (x, y) distance to its named goal
    and to the nearest other goal, or None when the env names no `goal_points`."""
    pts = None if st is None or points is None else points(st)
    if pts is None:
        return None
    obj, goal, others = pts
    to_goal = jnp.linalg.norm(obj[:, :2] - goal[:, :2], axis=-1)
    to_other = jnp.linalg.norm(obj[:, None, :2] - others[..., :2], axis=-1).min(-1)
    return jnp.stack([to_goal, to_other], -1).astype(jnp.float32)


def _distances(st: dict | None, points: Callable | None):
    """Privileged state [B, ...] -> (|ee - target| [B], min over distractors |ee - d| [B]),
    or None when the env has no privileged state, no `failure_points` (`points`), or they
    give none for its task (`envs_mjx.tasks.TaskFamily.failure_points`)."""
    pts = None if st is None or points is None or "ee_pos" not in st else points(st)
    if pts is None:
        return None
    ee, (target, distractors) = st["ee_pos"], pts
    return jnp.linalg.norm(ee - target, axis=-1), jnp.linalg.norm(ee[:, None] - distractors, axis=-1).min(-1)


def push_frame(frames, mask, new):
    """Appends one tick's policy input to a frame history (the rollout and the speed probe's
    agent step both use this one function).

    frames [B,T,...] (uint8 camera frames [B,T,H,W,C] or float32 state features [B,T,F]),
    mask bool [B,T], new [B,...] of the frames' dtype -> (frames, mask) of the same shapes and
    dtypes: shifted left by one, `new` last, its mask entry True."""
    frames = jnp.concatenate([frames[:, 1:], new[:, None]], axis=1)
    mask = jnp.concatenate([mask[:, 1:], jnp.ones_like(mask[:, :1])], axis=1)
    return frames, mask


def init_history(wrist0, context: int):
    """The frame history at episode start. wrist0 [B,...] (uint8 [B,H,W,C] images or float32
    [B,F] features) -> frames [B,T,...] of its dtype (o_0 repeated T = context times), mask
    bool [B,T] (True at the last entry only)."""
    frames = jnp.repeat(wrist0[:, None], context, axis=1)
    mask = jnp.zeros(frames.shape[:2], bool).at[:, -1].set(True)
    return frames, mask


def policy_image(obs, views: tuple[str, ...] = ("wrist",)):
    """The policy's per-tick input: the named cameras stacked on the channel axis
    ([wrist] -> uint8 [B,H,W,3]; [wrist, front] -> [B,H,W,6], the models' `use_front` layout),
    or ("state",): the task's privileged features `data.state_keys` of obs["state"], float32
    [B,F] in that order (as `data.policy_state` cuts them out of recorded demos)."""
    if tuple(views) == ("state",):
        st = obs["state"]
        lead = st["ee_pos"].shape[:-1]
        return jnp.concatenate([st[k].reshape(*lead, -1).astype(jnp.float32) for k in state_keys(st)], -1)
    if "state" in views:
        raise ValueError(f"policy inputs {views}: the state view cannot be mixed with cameras")
    return obs[views[0]] if len(views) == 1 else jnp.concatenate([obs[v] for v in views], -1)


def policy_input_spec(env, views: tuple[str, ...]) -> jax.ShapeDtypeStruct:
    """Shape and dtype of one env's per-tick policy input (no batch axis), from a traced reset."""
    obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    return jax.eval_shape(lambda o: policy_image(o, views), obs)


def rollout_from_state(
    env,
    vlm_fn: VlmFn,
    policy: Policy,
    state0,
    tokens,
    schedule: Schedule,
    context: int,
    record_actions: bool = False,
    record_frames: int = 0,
    views: tuple[str, ...] = ("wrist",),
    xs: dict | None = None,
    zero_action=None,
):
    """Runs one episode from a batched initial State (traceable; see `rollout`).

    state0: batched State (leading axis B); tokens int32 [B,L]; views: cameras of the policy's
    frame history, stacked on channels. xs: the per-tick arrays (default `schedule.xs()`;
    traced arrays of a schedule with the same length / n_slots may be passed instead, so
    one compiled program serves several intervals). zero_action: optional traced bool
    scalar; True applies the zero action every tick (the do-nothing baseline through the
    same program; the models still run). Returns RolloutResult.
    """
    B = state0.success.shape[0]
    frames, mask = init_history(policy_image(state0.obs, views), context)
    latent_shape = jax.eval_shape(vlm_fn, state0.obs["front"], tokens)
    ring = jnp.zeros((schedule.n_slots,) + tuple(latent_shape.shape), latent_shape.dtype)
    pcarry = policy.init(state0)
    a_shape = jax.eval_shape(lambda c: policy.act(c, state0, frames, mask, ring[0])[0], pcarry)
    zero_a = jnp.zeros(a_shape.shape, jnp.float32)
    points = getattr(env, "failure_points", None)
    near0 = _distances(state0.obs.get("state"), points)
    goal_pts = getattr(env, "goal_points", None)
    goal0 = _goal_distances(state0.obs.get("state"), goal_pts)
    carry = dict(
        state=state0,
        frames=frames,
        mask=mask,
        ring=ring,
        pcarry=pcarry,
        pending=zero_a,
        applied=zero_a,
        success=jnp.zeros(B, bool),
        finished=jnp.zeros(B, bool),
        steps=jnp.zeros(B, jnp.int32),
        n_vlm=jnp.zeros((), jnp.int32),
        n_policy=jnp.zeros((), jnp.int32),
        near=near0,
        goal=goal0,
        goal_closest=None if goal0 is None else goal0[:, 0],
    )
    step_env = jax.vmap(env.step)

    def tick(c, x):
        st = c["state"]
        # 1. VLM (only when due: a real conditional on an unbatched scalar).
        ring, n_vlm = jax.lax.cond(
            x["vlm_launch"],
            lambda r, n: (r.at[x["vlm_slot"]].set(vlm_fn(st.obs["front"], tokens).astype(r.dtype)), n + 1),
            lambda r, n: (r, n),
            c["ring"],
            c["n_vlm"],
        )
        # 2. Policy call (only when due).
        latent = ring[x["read_slot"]]
        pending, pcarry, n_pol = jax.lax.cond(
            x["policy_call"],
            lambda p, pc, n: (*policy.act(pc, st, c["frames"], c["mask"], latent), n + 1),
            lambda p, pc, n: (p, pc, n),
            c["pending"],
            c["pcarry"],
            c["n_policy"],
        )
        applied = jnp.where(x["release"], pending, c["applied"])
        if zero_action is not None:
            applied = jnp.where(zero_action, jnp.zeros_like(applied), applied)
        # 3. World.
        nst = step_env(st, applied)
        counting = ~c["finished"]
        succ_now = counting & nst.success.astype(bool)
        steps = c["steps"] + counting.astype(jnp.int32)
        finished = c["finished"] | succ_now | nst.done.astype(bool)
        frames, fmask = push_frame(c["frames"], c["mask"], policy_image(nst.obs, views))
        near = c["near"]
        if near is not None:
            now = _distances(nst.obs.get("state"), points)
            near = tuple(jnp.where(counting, jnp.minimum(a, b), a) for a, b in zip(near, now))
        goal, goal_closest = c["goal"], c["goal_closest"]
        if goal is not None:
            goal = jnp.where(counting[:, None], _goal_distances(nst.obs.get("state"), goal_pts), goal)
            goal_closest = jnp.minimum(goal_closest, goal[:, 0])  # goal holds after the last counted tick
        out = {}
        if record_actions:
            out["actions"] = applied
        if record_frames:
            out["front"] = nst.obs["front"][:record_frames]
            out["wrist"] = nst.obs["wrist"][:record_frames]
        return dict(
            state=nst,
            frames=frames,
            mask=fmask,
            ring=ring,
            pcarry=pcarry,
            pending=pending,
            applied=applied,
            success=c["success"] | succ_now,
            finished=finished,
            steps=steps,
            n_vlm=n_vlm,
            n_policy=n_pol,
            near=near,
            goal=goal,
            goal_closest=goal_closest,
        ), out

    c, ys = jax.lax.scan(tick, carry, schedule.xs() if xs is None else xs)
    front = wrist = None
    if record_frames:
        front = jnp.concatenate([state0.obs["front"][None, :record_frames], ys["front"]], 0)
        wrist = jnp.concatenate([state0.obs["wrist"][None, :record_frames], ys["wrist"]], 0)
    near = c["near"] or (None, None)
    return RolloutResult(
        c["success"],
        c["steps"],
        c["n_vlm"],
        c["n_policy"],
        ys.get("actions"),
        front,
        wrist,
        *near,
        goal0,
        c["goal"],
        c["goal_closest"],
    )


@dataclasses.dataclass(frozen=True, eq=False)
class Rollout:
    """A batched closed-loop episode program, built by `make_rollout`.

    run = make_rollout(...); run(keys, tokens, schedule=None, zero_action=False) ->
    RolloutResult resets B envs and runs one whole episode (`schedule.length` control ticks)
    in one jitted `lax.scan`:
      keys         uint32 [B, 2] (or a typed key array [B]): one PRNG key per env
      tokens       int32 [B, L]: instruction tokens
      schedule     a `Schedule` `compatible` with `self.schedule` (default: that one); its
                   per-tick arrays are traced arguments, so every such schedule (e.g. the ideal
                   schedules of every interval k with d = 0) runs on one compiled program
      zero_action  bool (traced): apply the zero action every tick, the do-nothing baseline on
                   the same program (the models still run)

    Fields: `schedule`, the Schedule it was built for; `jitted`, the `jax.jit` of the episode
    function (arguments keys, tokens, schedule xs, zero_action, fns); `fns`, the (VLM, policy)
    jit arguments (`as_jit_arg` Partials; policy None for a `Policy`, which is closed over);
    `n_devices`, the local devices the batch axis is sharded over (B must be a multiple of it;
    1: not sharded). `precompile` fills an internal table of ahead-of-time executables keyed by
    the (keys, tokens) shapes and dtypes; calls with those shapes run the executable.
    """

    schedule: Schedule
    jitted: Any
    fns: tuple
    n_devices: int = 1
    _executables: dict = dataclasses.field(default_factory=dict, repr=False)

    def args(self, keys, tokens, schedule: Schedule | None = None, zero_action=False) -> tuple:
        """The `jitted` arguments of a call (ValueError for a schedule that does not fit)."""
        sch = self.schedule if schedule is None else schedule
        if not compatible(sch, self.schedule):
            raise ValueError(
                f"schedule (length {sch.length}, n_slots {sch.n_slots}) does not "
                f"fit this rollout (length {self.schedule.length}, n_slots "
                f"{self.schedule.n_slots}); build another with make_rollout"
            )
        return keys, tokens, sch.xs(), jnp.asarray(zero_action, bool), self.fns

    def __call__(self, keys, tokens, schedule: Schedule | None = None, zero_action=False) -> RolloutResult:
        a = self.args(keys, tokens, schedule, zero_action)
        exe = self._executables.get(_arg_shapes(a))
        return exe(*a) if exe is not None else self.jitted(*a)

    def lower(self, keys, tokens, schedule: Schedule | None = None, zero_action=False) -> jax.stages.Lowered:
        """`jitted.lower` for these arguments (HLO inspection, compile timing)."""
        return self.jitted.lower(*self.args(keys, tokens, schedule, zero_action))

    def precompile(self, keys, tokens, compiler_options: dict | None = None) -> None:
        """Compiles ahead of time for the shapes of keys (uint32 [B, 2]) and tokens (int32
        [B, L]); later calls with those shapes run the executable. Thread-safe, so several
        rollouts can compile at once. compiler_options: XLA options for this compile (e.g.
        `rollout_compiler_options()`)."""
        a = self.args(keys, tokens)
        self._executables[_arg_shapes(a)] = self.jitted.lower(*a).compile(compiler_options=compiler_options or None)

    def with_fns(self, vlm_fn: VlmFn, policy: PolicyFn | Policy | ExpertPolicy) -> Rollout:
        """This rollout with other weights: the same jitted program and compiled executables,
        `fns` from vlm_fn / policy (e.g. another checkpoint of the same model config). Their
        pytrees must match the built ones (the bound function, its static config, every
        leaf's shape and dtype), else ValueError: build another with make_rollout. A closed-over
        `Policy` (the experts) stays what it was built with."""
        closed = isinstance(policy, (Policy, ExpertPolicy))
        fns = (as_jit_arg(vlm_fn), None if closed else as_jit_arg(policy))
        spec = lambda t: (jax.tree.structure(t), [(x.shape, x.dtype) for x in jax.tree.leaves(t)])  # noqa: E731
        if spec(fns) != spec(self.fns):
            raise ValueError(
                "these weights do not fit the compiled rollout (another model or config); build one with make_rollout"
            )
        if self.n_devices > 1 and jax.tree.leaves(fns):
            fns = jax.device_put(fns, jax.tree.leaves(self.fns)[0].sharding)
        return dataclasses.replace(self, fns=fns, _executables=self._executables)


def _arg_shapes(args: tuple) -> tuple:
    """Key of a call's AOT executable: shapes and dtypes of its keys and tokens."""
    return tuple((x.shape, str(x.dtype)) for x in args[:2])


def make_rollout(
    env,
    vlm_fn: VlmFn,
    policy: Policy | PolicyFn | ExpertPolicy,
    schedule: Schedule,
    context: int,
    record_actions: bool = False,
    record_frames: int = 0,
    shard: bool = True,
    views: tuple[str, ...] = ("wrist",),
) -> Rollout:
    """Builds the `Rollout` of `env` with these models for schedules like `schedule` (jitted
    once, compiled on the first call or by `Rollout.precompile`).

    vlm_fn(image uint8 [B,H,W,3], tokens int32 [B,L]) -> latent [B,D]; policy: a stateless
    policy_fn(frames [B,T,...], frame_mask bool [B,T], latent [B,D]) -> action float32 [B,4]
    (Δxyz in m per control tick, gripper), a `ChunkedPolicy` (learned action chunks, ensembled),
    a stateful `Policy`, or `EXPERT` (the env's scripted expert); context: T >= 1 frames of
    history; record_actions / record_frames: see `RolloutResult`; views: the cameras (or
    ("state",)) of the policy's per-tick input.
    The conds stay real conditionals (their predicates are unbatched scanned scalars).

    With shard=True and several local devices, B is split over a 1-D Mesh ("batch") of all
    local devices (B must then be a multiple of the device count; `rollout` pads for you).
    """
    if context < 1:
        raise ValueError(f"context (frames) must be >= 1, got {context}")
    if isinstance(policy, ExpertPolicy):
        policy = policy.for_env(env)
    # Learned models travel as traced arguments (Partials whose leaves are their params),
    # never as constants closed over by the jitted program (see `as_jit_arg`). A `Policy`
    # (the scripted experts: no weights) is closed over.
    fns = (as_jit_arg(vlm_fn), None if isinstance(policy, Policy) else as_jit_arg(policy))

    def run(keys, tokens, xs, zero_action, fns):
        vlm_p, pol_p = fns
        if pol_p is None:
            pol = policy
        else:
            pol = pol_p.as_policy() if isinstance(pol_p, ChunkedPolicy) else from_policy_fn(pol_p)
        state0 = jax.vmap(env.reset)(keys)
        return rollout_from_state(
            env,
            vlm_p,
            pol,
            state0,
            tokens,
            schedule,
            context,
            record_actions,
            record_frames,
            tuple(views),
            xs=xs,
            zero_action=zero_action,
        )

    devices = jax.local_devices()
    if shard and len(devices) > 1:
        mesh = Mesh(np.array(devices), ("batch",))
        in_s, repl = NamedSharding(mesh, P("batch")), NamedSharding(mesh, P())
        jitted = jax.jit(run, in_shardings=(in_s, in_s, repl, repl, repl))
        fns = jax.device_put(fns, repl)  # weights replicated once, not re-sent every call
        return Rollout(schedule, jitted, fns, len(devices))
    return Rollout(schedule, jax.jit(run), fns)


def compatible(a: Schedule, b: Schedule) -> bool:
    """True when schedule `a` can run on a rollout built for `b` (same traced shapes)."""
    return a.length == b.length and a.n_slots == b.n_slots


def rollout(
    env,
    vlm_fn: VlmFn,
    policy: Policy | PolicyFn | ExpertPolicy,
    keys,
    tokens,
    schedule: Schedule,
    context: int,
    record_actions: bool = False,
    record_frames: int = 0,
    shard: bool = True,
    views: tuple[str, ...] = ("wrist",),
) -> RolloutResult:
    """Convenience: build, pad the batch to a multiple of the local device count, run, and
    strip the padding. keys: [B] typed key array or uint32 [B,2]; tokens int32 [B,L]; the
    other arguments as for `make_rollout`. Returns the RolloutResult of the B envs."""
    n_dev = len(jax.local_devices()) if shard else 1
    B = keys.shape[0]
    pad = (-B) % n_dev
    if pad:
        keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, 0)], 0)
        tokens = jnp.concatenate([tokens, jnp.repeat(tokens[-1:], pad, 0)], 0)
    fn = make_rollout(env, vlm_fn, policy, schedule, context, record_actions, record_frames, shard, views)
    res = fn(keys, jnp.asarray(tokens))
    if pad:
        res = res._replace(
            actions=None if res.actions is None else res.actions[:, :B],
            **{k: getattr(res, k)[:B] for k in BATCHED_FIELDS if getattr(res, k) is not None},
        )
    return res
