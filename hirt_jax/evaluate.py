"""Closed-loop evaluation of trained checkpoints (and of the scripted experts).

    records = evaluate("runs/x", tasks=None, intervals=(1, 2, 4), episodes=50, split="seen")

One record per task x interval x latency x split: successes, episodes, rate, 95% Wilson CI,
mean steps to success, the measured per-module latencies (ms, batch 1) and effective control
rates (Hz), VLM / policy calls per episode and the rollout's env-steps/s. `eval.py` is the CLI.

`evaluate` runs these steps, each a function of its own (tests call them alone):

    EvalSettings.checked(...)        checked settings (frozen)
    prepare(settings, source, ...)   -> EvalJob: agent, tasks, envs, intervals evaluated
    run_job(job)                     speed probe, then in this process or in workers:
      plan_evaluation(job, timings)  -> EvalPlan: seeds, keys, chunks, per task the
                                        instruction tokens, settings, schedules, programs
      compile_rollouts(plan)         -> one `rollout.Rollout` per program, AOT-compiled
      run_plan(plan, rollouts, ...)  -> records (`run_setting`, then `setting_record`)
    evaluate_in_processes(job, ...)  the same per group of tasks in worker processes
                                     (`hirt_jax.eval_worker`, `evaluate_spec`)

Seeds (`envs_mjx.seeds`): episode i of evaluation seed s uses `PRNGKey(base + 100_000 * s + i)`
(the instruction template too), base from the `seeds` range: "selection" to choose settings,
"reporting" for the numbers a table reports; neither range ever holds a demo seed. The same
episodes are used for every interval and every checkpoint (paired comparisons).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import importlib
import inspect
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Iterator, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.tree_util import Partial

from envs_mjx import runtime
from envs_mjx.tasks import INSTRUCTION_SETS, SPLITS
from hirt_jax import rollout as R
from hirt_jax import speed
from hirt_jax.text import TextTooLong, tokenize as _tokenize


class EvalError(ValueError):
    """Bad evaluation input (one-line message)."""


class _Background:
    """fn(*args, **kw) in a daemon thread (an abandoned evaluation never holds up the
    interpreter's exit); `result()` waits and returns it or raises its exception."""

    def __init__(self, fn, *args, **kw):
        self._out: dict = {}

        def target():
            try:
                self._out["value"] = fn(*args, **kw)
            except BaseException as e:  # noqa: BLE001 - re-raised in result()
                self._out["error"] = e

        self._thread = threading.Thread(target=target, daemon=True)
        self._thread.start()

    def result(self):
        self._thread.join()
        if "error" in self._out:
            raise self._out["error"]
        return self._out["value"]


# ----------------------------------------------------------------------------- statistics
def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (z = 1.96); (0, 1) for n = 0."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes={successes} not in [0, {n}]")
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # min / max: at 0 or n successes the bound is the rate itself, not a rounding error beside it
    return min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half))


# ----------------------------------------------------------------------------- inputs
def check_intervals(intervals) -> tuple[int, ...]:
    out = []
    for k in intervals:
        if isinstance(k, bool) or not float(k).is_integer() or int(k) < 1:
            raise EvalError(f"VLM interval must be an integer >= 1, got {k!r}")
        out.append(int(k))
    if not out:
        raise EvalError("give at least one VLM interval")
    return tuple(dict.fromkeys(out))


def _count(name: str, v, lo: int, allow_none: bool = False) -> None:
    if v is None and allow_none:
        return
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise EvalError(f"{name} must be an integer >= {lo}, got {v!r}")


def check_args(
    *,
    intervals=(1,),
    episodes: int = 50,
    split: str = "seen",
    latency: int = 0,
    latency_mode: str = "none",
    seed: int = 0,
    seed_range: str = "reporting",
    videos: int = 0,
    time_scale: float = 1.0,
    batch_size: int = 64,
    speed_calls: int = 100,
    timings_ms: dict | None = None,
    compile_workers: int | None = None,
    processes: int | None = None,
    out_dir: str | None = None,
    instructions: str | None = None,
    object_speed: float | None = None,
    vlm_in_flight: int | None = None,
) -> tuple[int, ...]:
    """Refuse bad evaluation inputs before any work (EvalError, one line naming the input);
    returns the intervals as `check_intervals` does. `evaluate` and the CLIs call it first."""
    from envs_mjx._paths import dir_problem

    intervals = check_intervals(intervals)
    if instructions is not None and instructions not in INSTRUCTION_SETS:
        raise EvalError(f"unknown instruction set {instructions!r}; choose one of {', '.join(INSTRUCTION_SETS)}")
    if object_speed is not None and (
        isinstance(object_speed, bool) or not isinstance(object_speed, (int, float)) or not 0 <= object_speed <= 10
    ):
        raise EvalError(f"object_speed must be a number in [0, 10] (0: objects still), got {object_speed!r}")
    if split not in SPLITS:
        raise EvalError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    if latency_mode not in R.LATENCY_MODES:
        raise EvalError(f"unknown latency mode {latency_mode!r}; choose one of {R.LATENCY_MODES}")
    if isinstance(latency, bool) or not isinstance(latency, int) or latency < 0:
        raise EvalError(f"latency must be an integer >= 0 control steps, got {latency!r}")
    _count("VLM calls in flight (--vlm-in-flight; leave it out for no limit)", vlm_in_flight, 1, allow_none=True)
    if (
        isinstance(time_scale, bool)
        or not isinstance(time_scale, (int, float))
        or not math.isfinite(time_scale)
        or time_scale <= 0
    ):
        raise EvalError(f"time scale must be a finite number > 0, got {time_scale!r}")
    episode_seeds(episodes, seed, seed_range)
    _count("batch size", batch_size, 1)
    _count("videos", videos, 0)
    _count("speed calls", speed_calls, 1)
    _count("compile workers", compile_workers, 1, allow_none=True)
    _count("processes", processes, 1, allow_none=True)
    for k, v in (timings_ms or {}).items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise EvalError(f"{k} must be a finite number of milliseconds >= 0, got {v!r}")
    if out_dir is not None and (problem := dir_problem(os.fspath(out_dir))):
        raise EvalError(f"output directory {os.fspath(out_dir)}: {problem}")
    return intervals


def episode_seeds(episodes: int, seed: int = 0, seed_range: str = "reporting") -> np.ndarray:
    """int64 [episodes]: the episode seeds of evaluation seed `seed` in `seed_range`
    ("reporting" or "selection", see `envs_mjx.seeds`)."""
    from envs_mjx import seeds as S

    try:
        return S.eval_seeds(episodes, seed, seed_range)
    except S.SeedError as e:
        raise EvalError(str(e)) from None


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """The checked settings of one evaluation, shared by all its tasks; each field is the
    `evaluate` argument of that name (units there). Build it with `EvalSettings.checked`.
    In an `EvalJob`, `intervals` are the VLM refresh intervals actually evaluated
    (`effective_intervals`)."""

    intervals: tuple[int, ...] = (1,)
    episodes: int = 50
    split: str = "seen"
    latency: int = 0
    latency_mode: str = "none"
    seed: int = 0
    seed_range: str = "reporting"
    videos: int = 0
    out_dir: str | None = None
    time_scale: float = 1.0
    timings_ms: dict | None = None
    batch_size: int = 64
    speed_calls: int = 100
    with_baseline: bool = False
    compile_workers: int | None = None
    instructions: str | None = None
    object_speed: float | None = None
    vlm_in_flight: int | None = None

    @classmethod
    def checked(cls, *, processes: int | None = None, with_baseline: bool = False, **kw) -> "EvalSettings":
        """The settings of `kw` (`check_args` keyword arguments) after `check_args` (EvalError
        for a bad one); `processes` is checked too but is no setting (see `prepare`)."""
        intervals = check_args(processes=processes, **kw)
        return cls(**{**kw, "intervals": intervals, "with_baseline": with_baseline})

    def to_json(self) -> dict:
        """The settings as JSON values (a worker process's spec; `EvalSettings.checked` reads
        them back)."""
        return dict(
            intervals=[int(k) for k in self.intervals],
            episodes=int(self.episodes),
            split=self.split,
            latency=int(self.latency),
            latency_mode=self.latency_mode,
            seed=int(self.seed),
            seed_range=self.seed_range,
            videos=int(self.videos),
            out_dir=None if self.out_dir is None else os.fspath(self.out_dir),
            time_scale=float(self.time_scale),
            timings_ms={k: float(v) for k, v in self.timings_ms.items()} if self.timings_ms else None,
            batch_size=int(self.batch_size),
            speed_calls=int(self.speed_calls),
            with_baseline=bool(self.with_baseline),
            compile_workers=None if self.compile_workers is None else int(self.compile_workers),
            instructions=self.instructions,
            object_speed=None if self.object_speed is None else float(self.object_speed),
            vlm_in_flight=None if self.vlm_in_flight is None else int(self.vlm_in_flight),
        )


# EvalSettings fields that override the checkpoint's EnvConfig fields of the same name.
ENV_SETTINGS = ("instructions", "object_speed")


def _default_env_factory(env_config: dict | None):
    from envs_mjx import env as E

    fields = {f.name for f in dataclasses.fields(E.EnvConfig)}
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in (env_config or {}).items() if k in fields}
    kw.pop("scene_jitter", None)  # the demos' scene randomisation: the split alone sets the evaluated scenes
    cfg = E.EnvConfig(**kw)

    def factory(task: str, split: str):
        from envs_mjx.tasks import parse_task

        try:
            parse_task(task)
        except ValueError as e:
            raise EvalError(str(e)) from None
        return E.make_env(task, split, cfg)

    factory.ctrl_dt = cfg.ctrl_dt
    return factory


# ----------------------------------------------------------------------------- agents
@dataclasses.dataclass
class Agent:
    """What the rollout needs from a checkpoint (or the expert): vlm_fn(image uint8
    [B,H,W,3], tokens int32 [B,L]) -> latent [B,D]; policy: policy_fn(frames [B,T,...],
    mask bool [B,T], latent [B,D]) -> action float32 [B,4] (Δxyz m per control tick, gripper
    0/1), a `rollout.ChunkedPolicy` (a model predicting action chunks), a `rollout.Policy`,
    or `rollout.EXPERT` for the env's scripted expert; context: T
    frames; tokenize(texts, max_text_len) -> int32 [N, max_text_len]; views: the policy's
    per-tick input (cameras, or ("state",))."""

    name: str
    vlm_fn: Callable
    policy: Callable | R.ChunkedPolicy | R.Policy | R.ExpertPolicy  # R.EXPERT: the env's scripted expert
    context: int
    max_text_len: int
    tokenize: Callable
    tasks: tuple[str, ...]
    env_config: dict
    vlm_every_step: bool = False
    views: tuple[str, ...] = ("wrist",)
    meta: dict = dataclasses.field(default_factory=dict)

    @property
    def is_expert(self) -> bool:
        """True for the scripted experts (no models: nothing to time, the latent is ignored)."""
        return isinstance(self.policy, R.ExpertPolicy)


def load_agent(ckpt_path: str, which: str = "best") -> Agent:
    """Checkpoint -> Agent whose vlm_fn / policy_fn are Partials bound to its params (policy
    de-normalises: Δxyz = out * std + mean, grip = 1 if logit > 0 else 0); a model predicting
    action chunks (config `action_chunk` > 1) acts through a `rollout.ChunkedPolicy` with the
    config's `chunk_decay`."""
    from hirt_jax import checkpoint, train_config

    if not os.path.exists(ckpt_path):
        raise EvalError(f"no checkpoint at {ckpt_path!r}")
    try:
        cfg, params, stats, meta = checkpoint.load_policy(ckpt_path, which=which)
        api = train_config.model_api(meta.get("model_api", "hirt_jax.models"))
    except (checkpoint.CheckpointError, train_config.TrainError) as e:
        raise EvalError(str(e)) from None
    mean = jnp.asarray(stats["mean"], jnp.float32)
    std = jnp.asarray(stats["std"], jnp.float32)
    vlm_fn, policy_fn = _bound_model_fns(api.vlm_latent, api.policy_action, cfg, params, mean, std)
    chunk = int(getattr(cfg, "action_chunk", 1))
    if chunk > 1:
        chunk_fn = Partial(_PolicyApply(api.policy_chunk, cfg), params, mean, std)
        policy_fn = R.ChunkedPolicy(chunk_fn, chunk, float(getattr(cfg, "chunk_decay", 0.0)))

    name = f"{meta.get('variant', 'hirt')}"
    return Agent(
        name=name,
        vlm_fn=vlm_fn,
        policy=policy_fn,
        context=int(cfg.context_len),
        max_text_len=int(cfg.max_text_len),
        tokenize=api.tokenize,
        tasks=tuple(meta.get("tasks") or ()),
        env_config=dict(meta.get("env_config") or {}),
        vlm_every_step=bool(cfg.vlm_every_step),
        views=_policy_views(cfg),
        meta={**meta, "ckpt": os.path.abspath(ckpt_path)},
    )


@dataclasses.dataclass(frozen=True)
class _VlmApply:
    """vlm_latent(cfg, params, image, tokens) as float32; equal (and hashing equal) for equal
    configs, so the bound Partials of two checkpoints of one model config are pytrees of one
    structure, which a compiled rollout accepts (`Rollout.with_fns`)."""

    vlm_latent: Callable
    cfg: Any

    def __call__(self, params, image, tokens):
        return self.vlm_latent(self.cfg, params, image, tokens).astype(jnp.float32)


@dataclasses.dataclass(frozen=True)
class _PolicyApply:
    """policy_action(cfg, params, frames, mask, latent) de-normalised to the env's action
    f32 [B, 4] (or policy_chunk's to the chunk's actions f32 [B, C, 4]); equal for equal
    configs, as `_VlmApply`."""

    policy_action: Callable
    cfg: Any

    def __call__(self, params, mean, std, frames, mask, latent):
        dxyz, logit = self.policy_action(self.cfg, params, frames, mask, latent)
        grip = (logit.astype(jnp.float32) > 0).astype(jnp.float32)
        return jnp.concatenate([dxyz.astype(jnp.float32) * std + mean, grip[..., None]], -1)


def _bound_model_fns(vlm_latent, policy_action, cfg, params, mean, std):
    """vlm_fn(image, tokens), policy_fn(frames, mask, latent) as `jax.tree_util.Partial`s
    with params / action statistics as their leaves, so jitted rollouts take the weights as
    arguments instead of baking them in as constants (`rollout.as_jit_arg`). Policy outputs
    are de-normalised: Δxyz = out * std + mean, grip = 1 if logit > 0 else 0."""
    vlm = Partial(_VlmApply(vlm_latent, cfg), params)
    pol = Partial(_PolicyApply(policy_action, cfg), params, mean, std)
    return vlm, pol


def _policy_views(cfg) -> tuple[str, ...]:
    return tuple(cfg.policy_inputs)


def random_agent(preset: str = "tiny", variant: str = "hirt", seed: int = 0, overrides: dict | None = None) -> Agent:
    """A preset with random weights as an Agent (for timing: latency and throughput do not
    depend on the weights). Weights from `models.random_params` (host-filled, no init
    program to compile). Actions are the raw normalised outputs. overrides: `get_config`
    keyword overrides (JSON values), e.g. {"compute_dtype": "bfloat16"}."""
    from hirt_jax import models as M
    from hirt_jax.text import tokenize

    overrides = dict(overrides or {})
    try:
        cfg = M.get_config(preset, variant=variant, **overrides)
    except (TypeError, ValueError) as e:
        raise EvalError(f"random agent: {e}") from None
    params = M.random_params(cfg, seed)
    vlm_fn, policy_fn = _bound_model_fns(
        M.vlm_latent, M.policy_action, cfg, params, jnp.zeros(3, jnp.float32), jnp.ones(3, jnp.float32)
    )

    extra = "".join(f", {k}={v}" for k, v in overrides.items())
    return Agent(
        name=f"{variant} ({preset}{extra}, random init)",
        vlm_fn=vlm_fn,
        policy=policy_fn,
        context=int(cfg.context_len),
        max_text_len=int(cfg.max_text_len),
        tokenize=tokenize,
        tasks=(),
        env_config={},
        vlm_every_step=bool(cfg.vlm_every_step),
        views=_policy_views(cfg),
        meta={"ckpt": None, "preset": preset, "variant": variant, "seed": seed, "overrides": overrides},
    )


def _ignored_text_tokenize(texts, max_len):
    """Tokens for agents that never read them (expert, do-nothing): cut to a short length."""
    return _tokenize(texts, max_len, truncate=True)


def expert_agent(tasks, env_config=None) -> Agent:
    """The scripted experts as an Agent (`rollout.EXPERT`: each env's own expert, through the
    same rollout path as a checkpoint; no models, so nothing to time)."""
    return Agent(
        name="expert",
        vlm_fn=R.null_vlm,
        policy=R.EXPERT,
        context=1,
        max_text_len=8,
        tokenize=_ignored_text_tokenize,
        tasks=tuple(tasks or ()),
        env_config=dict(env_config or {}),
        meta={"ckpt": "expert"},
    )


def zero_policy(frames, mask, latent):
    """Do-nothing baseline: Δxyz = 0, gripper open, whatever it sees."""
    return jnp.zeros((frames.shape[0], 4), jnp.float32)


def zero_agent(tasks, env_config=None) -> Agent:
    """The do-nothing baseline as an Agent: runs through the same rollout path as a
    checkpoint (same envs, seeds and success test), so its rate is the floor a policy must beat."""
    return Agent(
        name="do-nothing",
        vlm_fn=R.null_vlm,
        policy=zero_policy,
        context=1,
        max_text_len=8,
        tokenize=_ignored_text_tokenize,
        tasks=tuple(tasks or ()),
        env_config=dict(env_config or {}),
        meta={"ckpt": "do-nothing"},
    )


@dataclasses.dataclass(frozen=True)
class AgentSource:
    """What to evaluate, in the form a worker process rebuilds it from: a checkpoint (`ckpt`
    path, `which` of its checkpoints), the scripted experts (`expert`, or no checkpoint), the
    do-nothing baseline (`baseline` = "zero", on the checkpoint's tasks and env config) or a
    preset with random weights (`random_weights`: `random_agent` keyword arguments)."""

    ckpt: str | None = None
    which: str = "best"
    expert: bool = False
    baseline: str | None = None
    random_weights: dict | None = None

    def to_json(self) -> dict:
        """The source as JSON values (a worker process's spec)."""
        return {**dataclasses.asdict(self), "ckpt": None if self.ckpt is None else os.fspath(self.ckpt)}


def resolve_agent(
    source: AgentSource, agent: Agent | None = None, tasks: Sequence[str] | None = None, log: Callable = print
) -> tuple[Agent, tuple[str, ...]]:
    """The Agent to evaluate (`agent` itself, or built from `source`) and its tasks (the given
    ones, deduplicated in order, else the checkpoint's). EvalError for contradictory or
    missing inputs, an unknown baseline or an unreadable checkpoint."""
    if (agent is not None) + (source.random_weights is not None) + (
        source.ckpt is not None or source.expert or source.baseline is not None
    ) > 1:
        raise EvalError("give one of agent=, random_weights= or a checkpoint / expert / baseline")
    if (agent is not None or source.random_weights is not None) and not tasks:
        raise EvalError(f"{'agent' if agent is not None else 'random_weights'}= needs tasks")
    if source.random_weights is not None:
        try:
            agent = random_agent(**source.random_weights)
        except TypeError as e:
            raise EvalError(f"random_weights={source.random_weights!r}: {e}") from None
        log(f"[eval] {agent.name}: random weights ready")
    if source.baseline not in (None, "zero"):
        raise EvalError(f"unknown baseline {source.baseline!r}; choose zero")
    if source.baseline == "zero":
        tasks, env_cfg = _tasks_and_env_config(source.ckpt, source.which, tasks, "the do-nothing baseline")
        agent = zero_agent(tasks, env_cfg)
    elif agent is None and (source.expert or source.ckpt is None):
        tasks, env_cfg = _tasks_and_env_config(source.ckpt, source.which, tasks, "--expert")
        agent = expert_agent(tasks, env_cfg)
    elif agent is None:
        agent = load_agent(source.ckpt, source.which)
    tasks = tuple(dict.fromkeys(tasks or agent.tasks))
    if not tasks:
        raise EvalError("no tasks given and the checkpoint names none")
    return agent, tasks


def _tasks_and_env_config(ckpt_path, which, tasks, who: str):
    """(tasks, env config) for a policy-free agent: given tasks win, else the checkpoint's."""
    env_cfg = {}
    if ckpt_path is not None:
        a = load_agent(ckpt_path, which)
        tasks, env_cfg = tasks or a.tasks, a.env_config
    if not tasks:
        raise EvalError(f"{who} needs --tasks (or a checkpoint to take them from)")
    return tasks, env_cfg


# ----------------------------------------------------------------------------- job
@dataclasses.dataclass(frozen=True, eq=False)
class EvalJob:
    """An evaluation with every input resolved and checked (`prepare`): the agent, its tasks
    and their envs (built, so unknown tasks have failed already), the settings (`intervals`
    as evaluated), the envs' control period `ctrl_dt` (s per tick), the `source` a worker
    process rebuilds the agent from, the number of worker `processes` (1: this process) and
    the "module:qualname" of a user env factory the workers import (None: default envs)."""

    agent: Agent
    tasks: tuple[str, ...]
    envs: dict
    settings: EvalSettings
    ctrl_dt: float
    source: AgentSource
    processes: int = 1
    env_factory_path: str | None = None

    @property
    def is_baseline(self) -> bool:
        """True when the agent is the do-nothing baseline of `source` (its speed fields are zeros)."""
        return self.source.baseline is not None


def prepare(
    settings: EvalSettings,
    source: AgentSource = AgentSource(),
    tasks: Sequence[str] | None = None,
    *,
    agent: Agent | None = None,
    env_factory: Callable | None = None,
    processes: int | None = None,
    log: Callable = print,
) -> EvalJob:
    """The first step: resolves the agent and tasks (`resolve_agent`), the worker-process
    count (`_n_processes`: see `evaluate`), the intervals evaluated (`effective_intervals`)
    and builds every env with env_factory(task, split) -> env (default: `envs_mjx.env.make_env`
    with the agent's env config). Compiles nothing."""
    resolved, tasks = resolve_agent(source, agent, tasks, log)
    factory_path = None if env_factory is None else _import_path(env_factory)
    n_proc = _n_processes(processes, len(tasks), agent is None, env_factory, factory_path)
    if env_factory is None:
        env_cfg = dict(resolved.env_config)
        for name in ENV_SETTINGS:
            if getattr(settings, name) is not None:
                env_cfg[name] = getattr(settings, name)
        env_factory = _default_env_factory(env_cfg)
    else:
        for name in ENV_SETTINGS:
            if getattr(settings, name) is not None:
                raise EvalError(f"{name}= applies to the default envs; build it into your env_factory instead")
    intervals = effective_intervals(
        resolved, settings.intervals, settings.latency_mode, source.baseline is not None, log
    )
    return EvalJob(
        resolved,
        tasks,
        build_envs(env_factory, tasks, settings.split),
        dataclasses.replace(settings, intervals=intervals),
        getattr(env_factory, "ctrl_dt", 0.05),
        source,
        n_proc,
        factory_path,
    )


def effective_intervals(
    agent: Agent, intervals: tuple[int, ...], latency_mode: str, baseline: bool = False, log: Callable = print
) -> tuple[int, ...]:
    """The VLM refresh intervals worth evaluating: (1,) for the do-nothing baseline, for a
    policy whose VLM drives every action (logged), and for the expert in latency mode "none"
    (it ignores the latent; k matters only for latency-aware timing); else `intervals`."""
    if baseline:
        return (1,)
    if agent.vlm_every_step and intervals != (1,):
        log(f"[eval] {agent.name}: the VLM drives every action; evaluating interval 1 only")
        return (1,)
    if agent.is_expert and latency_mode == "none":
        return (1,)
    return intervals


def build_envs(env_factory: Callable, tasks: Sequence[str], split: str) -> dict:
    """{task: env_factory(task, split)}, every env built first so that unknown tasks fail
    before any long run (ValueError -> EvalError)."""
    envs = {}
    for task in tasks:
        try:
            envs[task] = env_factory(task, split)
        except EvalError:
            raise
        except ValueError as e:
            raise EvalError(str(e)) from None
    return envs


# ----------------------------------------------------------------------------- speed probe
def start_speed_probe(job: EvalJob, log: Callable = print) -> _Background | None:
    """Starts compiling the batch-1 speed probe of a learned agent (`speed.compile_modules`:
    VLM, policy, agent step) in a background thread, with the rollouts' compile options (so
    the latencies are those of the kernels the episodes run); None for the experts and the
    baseline, which cost nothing by definition. The thread does not see the caller's
    thread-local jax config contexts."""
    agent = job.agent
    if agent.is_expert or job.is_baseline:
        return None
    env = job.envs[job.tasks[0]]
    log(f"[eval] {agent.name}: compiling the speed probe (VLM, policy, agent step at batch 1)")
    return _Background(
        speed.compile_modules,
        agent.vlm_fn,
        agent.policy,
        _image_hw(env),
        agent.context,
        agent.max_text_len,
        views=len(agent.views),
        compiler_options=R.rollout_compiler_options(),
        frame_spec=R.policy_input_spec(env, agent.views),
    )


def speed_timings(
    job: EvalJob, probe: _Background | None = None, measured: dict | None = None, log: Callable = print
) -> dict:
    """The timings a job's records report: {'vlm_ms', 'policy_ms', 'step_ms'} (median ms per
    call at batch 1; zeros without a probe), `speed.hardware_info()`, then `measured` (timings
    another process took; nothing is logged then), the probe's timed calls
    (`settings.speed_calls` each) and the given `settings.timings_ms`, later ones winning."""
    agent, st = job.agent, job.settings
    sp = {"vlm_ms": 0.0, "policy_ms": 0.0, "step_ms": 0.0, **speed.hardware_info(), **(measured or {})}
    if probe is not None:
        log(f"[eval] {agent.name}: timing the modules at batch 1 ({st.speed_calls} calls each)")
        sp = speed.time_modules(probe.result(), n=st.speed_calls)
    if st.timings_ms:
        sp = {**sp, **{k: float(v) for k, v in st.timings_ms.items()}, "timings_given": True}
    if measured is None:
        log(
            f"[eval] {agent.name}: VLM {sp['vlm_ms']:.2f} ms, policy {sp['policy_ms']:.2f} ms, "
            f"step {sp['step_ms']:.2f} ms at batch 1 on {sp['device_kind']} ({sp['cpu']})"
        )
    return sp


def _image_hw(env) -> tuple[int, int]:
    """(H, W) of the env's wrist images, from its config or else from a traced reset."""
    size = getattr(getattr(env, "cfg", None), "image_size", None)
    if size:
        return int(size), int(size)
    st = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), 1))
    return tuple(st.obs["wrist"].shape[1:3])


def _speed_fields(sp: dict, k: int, zero: bool = False) -> dict:
    """A record's speed-protocol fields for interval k (zeros for the do-nothing baseline)."""
    v, p, s = (0.0, 0.0, 0.0) if zero else (sp["vlm_ms"], sp["policy_ms"], sp["step_ms"])
    return {
        "vlm_ms": v,
        "policy_ms": p,
        "step_ms": s,
        "hz_in_turn": speed.effective_hz(p, v, k, "in-turn"),
        "hz_parallel": speed.effective_hz(p, v, k, "parallel"),
        "device_kind": sp["device_kind"],
        "cpu": sp["cpu"],
    }


# ----------------------------------------------------------------------------- plan
ProgramKey = tuple[int, int, int]  # (record_frames, schedule length, ring size): one program


@dataclasses.dataclass(frozen=True)
class Setting:
    """One evaluated setting of a task: VLM refresh interval k, whether it is the do-nothing
    baseline run through the agent's program (`zero`), its per-tick Schedule, and the
    `variant` / `latency_mode` names its record carries."""

    interval: int
    zero: bool
    schedule: R.Schedule
    variant: str
    latency_mode: str

    def program(self, record_frames: int = 0) -> ProgramKey:
        """The key of the rollout program this setting runs on (recording that many envs' frames)."""
        return record_frames, self.schedule.length, self.schedule.n_slots


@dataclasses.dataclass(frozen=True, eq=False)
class TaskPlan:
    """One task of an EvalPlan: its env, the instruction tokens of every episode (int32
    [episodes, L]), its settings (the agent's intervals in order, then the baseline) and the
    distinct rollout programs they run on, in build order."""

    task: str
    env: Any
    tokens: np.ndarray
    settings: tuple[Setting, ...]
    programs: tuple[ProgramKey, ...]


@dataclasses.dataclass(frozen=True, eq=False)
class EvalPlan:
    """What an evaluation runs (`plan_evaluation`): the agent and settings, the episode seeds
    (int64 [E]) and PRNG keys (uint32 [E, 2]), the chunk size `batch` (episodes per rollout
    call, a multiple of the local device count), `video_episodes` (GIFs of that many first
    episodes per setting, from the first chunk's program; 0: none) under `video_dir`, each
    task's plan, and whether the agent is the do-nothing baseline."""

    agent: Agent
    settings: EvalSettings
    seeds: np.ndarray
    keys: jax.Array
    batch: int
    video_episodes: int
    video_dir: str | None
    tasks: tuple[TaskPlan, ...]
    baseline: bool = False

    def chunks(self) -> list[tuple[np.ndarray, int]]:
        """(episode indices int [batch], real episodes) per chunk: the last chunk is padded
        with repeats of the last episode."""
        e = self.settings.episodes
        return [
            (np.minimum(np.arange(c0, c0 + self.batch), e - 1), min(self.batch, e - c0))
            for c0 in range(0, e, self.batch)
        ]


def video_dir(settings: EvalSettings) -> str | None:
    """out_dir/videos when GIFs are asked for and there is an out_dir, else None."""
    return os.path.join(settings.out_dir, "videos") if settings.videos and settings.out_dir else None


def chunk_layout(episodes: int, batch_size: int, n_devices: int, videos: int, with_videos: bool) -> tuple[int, int]:
    """(episodes per chunk: min(batch_size, episodes) rounded up to a multiple of n_devices,
    GIF episodes from the first chunk: min(videos, chunk) when with_videos, else 0)."""
    batch = -(-min(batch_size, episodes) // n_devices) * n_devices
    return batch, (min(videos, batch) if with_videos else 0)


def setting_schedule(
    settings: EvalSettings, episode_length: int, interval: int, zero: bool, timings: dict | None, ctrl_dt: float
) -> R.Schedule:
    """The Schedule of one setting: ideal (latency `settings.latency` control ticks; none for
    the baseline) in latency mode "none" and for the baseline, else latency-aware from the
    batch-1 timings (ms: timings['vlm_ms'], ['policy_ms']) x time_scale, ctrl_dt s per tick."""
    if zero or settings.latency_mode == "none":
        return R.Schedule.ideal(
            episode_length, interval, 0 if zero else settings.latency, None if zero else settings.vlm_in_flight
        )
    return R.Schedule.latency_aware(
        episode_length,
        interval,
        timings["vlm_ms"] / 1e3,
        timings["policy_ms"] / 1e3,
        ctrl_dt=ctrl_dt,
        mode=settings.latency_mode,
        time_scale=settings.time_scale,
        vlm_in_flight=settings.vlm_in_flight,
    )


def task_settings(
    settings: EvalSettings,
    agent_name: str,
    episode_length: int,
    with_baseline: bool,
    timings: dict | None = None,
    ctrl_dt: float = 0.05,
) -> tuple[Setting, ...]:
    """One Setting per interval of `settings`, then (with_baseline) the do-nothing baseline at
    interval 1 on the ideal schedule; episode_length in control ticks."""
    pairs = [(k, False) for k in settings.intervals] + ([(1, True)] if with_baseline else [])
    return tuple(
        Setting(
            k,
            zero,
            setting_schedule(settings, episode_length, k, zero, timings, ctrl_dt),
            "do-nothing" if zero else agent_name,
            "none" if zero else settings.latency_mode,
        )
        for k, zero in pairs
    )


def program_keys(settings: Sequence[Setting], video_episodes: int, episodes: int, batch: int) -> tuple[ProgramKey, ...]:
    """The distinct rollout programs of a task's settings, in order: one per (frames recorded,
    schedule length, ring size), shared by the intervals and the baseline. GIFs come from the
    first chunk's program; the plain one serves the other chunks (needed when there are)."""
    frame_counts = [video_episodes] if video_episodes else []
    if not video_episodes or episodes > batch:
        frame_counts.append(0)
    return tuple(dict.fromkeys(s.program(n) for s in settings for n in frame_counts))


def episode_instructions(env, keys, seeds) -> list[str]:
    """One instruction per episode (keys uint32 [E, 2], seeds int [E]), from the task layouts
    alone when the env can draw them without a reset (`sample_task`: a small program instead
    of a whole reset's compile)."""
    if hasattr(env, "sample_task"):
        info = jax.jit(jax.vmap(env.sample_task))(keys)
    else:
        info = jax.jit(jax.vmap(env.reset))(keys).info
    info = jax.tree_util.tree_map(np.asarray, info)
    out = []
    for i, s in enumerate(seeds):
        out.append(env.instruction(jax.tree_util.tree_map(lambda x: x[i], info), int(s)))
    return out


def instruction_tokens(agent: Agent, texts: Sequence[str]) -> np.ndarray:
    """int32 [len(texts), agent.max_text_len]: the agent's tokens of each instruction
    (EvalError naming the agent for a text longer than it reads)."""
    try:
        return np.asarray(agent.tokenize(texts, agent.max_text_len), np.int32)
    except TextTooLong as e:
        raise EvalError(f"{agent.name}: {e}") from None


def plan_evaluation(
    job: EvalJob, timings: dict | None = None, log: Callable = print, instructions: Callable = episode_instructions
) -> EvalPlan:
    """The plan step: episode seeds and keys, chunking, and per task the instruction tokens
    (instructions(env, keys, seeds) -> [E] strings), the settings with their schedules and
    the rollout programs they need. timings: batch-1 ms ('vlm_ms', 'policy_ms') for the
    latency-aware schedules (unused in latency mode "none"). Tasks are planned in
    `compile_workers` threads: each compiles its env's layout draw outside the GIL (seconds
    per task on a GPU host); nothing else is compiled."""
    st, agent = job.settings, job.agent
    seeds = episode_seeds(st.episodes, st.seed, st.seed_range)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds % (2**32), jnp.uint32))
    vids = video_dir(st)
    batch, n_video = chunk_layout(st.episodes, st.batch_size, len(jax.local_devices()), st.videos, vids is not None)
    with_baseline = st.with_baseline and not job.is_baseline and not agent.is_expert

    def plan_task(task: str) -> TaskPlan:
        env = job.envs[task]
        sets = task_settings(st, agent.name, int(env.episode_length), with_baseline, timings, job.ctrl_dt)
        return TaskPlan(
            task,
            env,
            instruction_tokens(agent, instructions(env, keys, seeds)),
            sets,
            program_keys(sets, n_video, st.episodes, batch),
        )

    t0 = time.perf_counter()
    with ThreadPoolExecutor(runtime.compile_workers(len(job.tasks), st.compile_workers)) as ex:
        tasks = tuple(ex.map(plan_task, job.tasks))
    log(f"[eval] planned {len(job.tasks)} task(s) in {time.perf_counter() - t0:.1f}s")
    return EvalPlan(agent, st, seeds, keys, batch, n_video, vids, tasks, job.is_baseline)


# ----------------------------------------------------------------------------- compile
def compile_rollouts(
    plan: EvalPlan, workers: int | None = None, log: Callable = print
) -> tuple[dict[tuple[str, ProgramKey], R.Rollout], float]:
    """The compile step: builds the `Rollout` of every (task, program) of the plan and
    compiles them all ahead of time for the first chunk's shapes (keys uint32 [batch, 2],
    tokens int32 [batch, L]) before any episode runs, `workers` at a time (default: one per
    program, at most min(CPU count, 8)); on a GPU with `rollout_compiler_options()`.
    XLA compiles outside the GIL, so those overlap; tracing and lowering (~16 s a program on
    2 CPU cores, see bench/compile_phases.py) hold it and run one after another. The worker
    threads call `log` one at a time and do not see the caller's thread-local jax config
    contexts. Returns ({(task, program): Rollout}, wall seconds of the compiles)."""
    a = plan.agent
    first, _ = plan.chunks()[0]
    rollouts, jobs = {}, []
    for tp in plan.tasks:
        tokens = jnp.asarray(tp.tokens[first])
        for key in tp.programs:
            sch = next(s.schedule for s in tp.settings if s.program(key[0]) == key)
            rollouts[(tp.task, key)] = R.make_rollout(
                tp.env, a.vlm_fn, a.policy, sch, a.context, record_frames=key[0], views=a.views
            )
            jobs.append((rollouts[(tp.task, key)], tokens))
    return rollouts, _compile_all(jobs, plan.keys[first], workers, log)


def _compile_all(jobs: list[tuple[R.Rollout, jax.Array]], keys, workers: int | None, log: Callable) -> float:
    """`Rollout.precompile(keys, tokens)` of every (rollout, tokens) job, `workers` threads at
    a time (lowering traces in Python, XLA compiles outside the GIL); returns the wall seconds."""
    n = runtime.compile_workers(len(jobs), workers)
    options = R.rollout_compiler_options()
    log(
        f"[eval] compiling {len(jobs)} rollout program(s), {n} at a time"
        + (f" ({', '.join(f'{k}={v}' for k, v in options.items())})" if options else "")
    )
    t0 = time.perf_counter()
    done = [0]
    lock = threading.Lock()  # one count and one log call at a time

    def compile_one(job):
        job[0].precompile(keys, job[1], options)
        with lock:
            done[0] += 1
            if len(jobs) > 1:
                log(f"[eval]   {done[0]}/{len(jobs)} compiled at {time.perf_counter() - t0:.1f}s")

    if n == 1:
        for job in jobs:
            compile_one(job)
    else:
        with ThreadPoolExecutor(n) as ex:
            list(ex.map(compile_one, jobs))
    dt = time.perf_counter() - t0
    log(f"[eval] compiled {len(jobs)} rollout program(s) in {dt:.1f}s ({n} at a time)")
    return dt


# ----------------------------------------------------------------------------- run
@dataclasses.dataclass(frozen=True, eq=False)
class SettingOutcome:
    """The episodes of one setting, run (`run_setting`): success bool [E], steps int32 [E]
    (control ticks to success, else ticks counted), the closest approaches to the target and
    to any distractor (float32 [E] m; None for tasks without them), VLM / policy calls per
    episode, the wall seconds of all chunks (GIF writing included) and of the first chunk, and
    the object's distances to its goal and to the other goal at reset and at the end (float32
    [E, 2] m each, `rollout.RolloutResult.goal_start`) and the closest it came to its goal
    (float32 [E] m); None for tasks without goals."""

    success: np.ndarray
    steps: np.ndarray
    near_target: np.ndarray | None
    near_distractor: np.ndarray | None
    vlm_calls: int
    policy_calls: int
    wall_s: float
    first_chunk_s: float
    goal_start: np.ndarray | None = None
    goal_end: np.ndarray | None = None
    goal_closest: np.ndarray | None = None


def run_setting(
    plan: EvalPlan, tp: TaskPlan, setting: Setting, rollouts: dict[tuple[str, ProgramKey], R.Rollout]
) -> SettingOutcome:
    """The run step of one setting: its episodes chunk by chunk on the compiled programs
    (`compile_rollouts`), the first chunk's GIFs written under plan.video_dir."""
    nv = plan.video_episodes
    run_v = rollouts[(tp.task, setting.program(nv))] if nv else None
    run = rollouts.get((tp.task, setting.program(0)))
    per_episode = {k: [] for k in R.BATCHED_FIELDS}  # each chunk's [n_real] arrays, None-free
    n_vlm = n_pol = 0
    t0 = time.perf_counter()
    first_s = 0.0
    for c, (idx, n_real) in enumerate(plan.chunks()):
        fn = run_v if (c == 0 and run_v is not None) else run
        tc = time.perf_counter()
        res = jax.device_get(
            fn(plan.keys[idx], jnp.asarray(tp.tokens[idx]), setting.schedule, zero_action=setting.zero)
        )
        if c == 0:
            first_s = time.perf_counter() - tc  # first chunk (compiled beforehand)
        for k, chunks in per_episode.items():
            if getattr(res, k) is not None:
                chunks.append(np.asarray(getattr(res, k))[:n_real])
        n_vlm, n_pol = int(res.n_vlm), int(res.n_policy)
        if fn is run_v:
            _write_setting_gifs(plan, tp, setting, res, min(nv, n_real))
    return SettingOutcome(
        **{k: np.concatenate(v) if v else None for k, v in per_episode.items()},
        vlm_calls=n_vlm,
        policy_calls=n_pol,
        wall_s=time.perf_counter() - t0,
        first_chunk_s=first_s,
    )


def _write_setting_gifs(plan: EvalPlan, tp: TaskPlan, setting: Setting, res, n: int) -> None:
    """GIFs of the first n episodes of a chunk's RolloutResult (host arrays)."""
    sch = setting.schedule
    for i in range(n):
        name = (
            f"{setting.variant}_{tp.task.replace('/', '-')}_{plan.settings.split}_"
            f"k{setting.interval}_d{sch.vlm_delay}_{setting.latency_mode}_ep{i}.gif"
        )
        _write_gif(
            os.path.join(plan.video_dir, name),
            np.asarray(res.front[:, i]),
            np.asarray(res.wrist[:, i]),
            int(res.steps[i]),
        )


def _write_gif(path: str, front: np.ndarray, wrist: np.ndarray | None, steps: int, fps: int = 10):
    """front (and wrist) uint8 [N+1, H, W, 3] -> a GIF of frames o_0 .. o_steps (side by side)."""
    import imageio.v2 as imageio

    frames = front[: steps + 1]
    if wrist is not None:
        frames = np.concatenate([frames, wrist[: steps + 1]], axis=2)
    if frames.shape[1] < 128:  # upscale tiny renders for viewing
        r = max(1, 128 // frames.shape[1])
        frames = frames.repeat(r, 1).repeat(r, 2)
    imageio.mimsave(path, list(frames), duration=1.0 / fps, loop=0)


def setting_record(
    plan: EvalPlan, tp: TaskPlan, setting: Setting, out: SettingOutcome, timings: dict, compile_s: float
) -> dict:
    """The records step of one setting: its JSON-ready record (see the module doc) from the
    outcome, the speed timings (`speed_timings`) and the compile seconds of all tasks."""
    st, agent, zero = plan.settings, plan.agent, setting.zero
    s, e, n_steps = int(out.success.sum()), st.episodes, int(tp.env.episode_length)
    lo, hi = wilson_interval(s, e)
    return {
        "variant": setting.variant,
        "ckpt": "do-nothing" if zero else agent.meta.get("ckpt"),
        "ckpt_step": None if zero else agent.meta.get("step"),
        "task": tp.task,
        "split": st.split,
        "instructions": getattr(getattr(tp.env, "cfg", None), "instructions", None),
        "object_speed": getattr(getattr(tp.env, "cfg", None), "object_speed", None),
        "interval": int(setting.interval),
        "latency": int(setting.schedule.vlm_delay),
        "latency_mode": setting.latency_mode,
        "vlm_in_flight": setting.schedule.vlm_in_flight,
        "time_scale": float(st.time_scale),
        "episodes": int(e),
        "successes": s,
        "rate": s / e,
        "ci_low": lo,
        "ci_high": hi,
        "mean_steps": float(out.steps[out.success].mean()) if s else None,
        "mean_steps_all": float(out.steps.mean()),
        "episode_length": n_steps,
        "vlm_calls_per_episode": out.vlm_calls,
        "policy_calls_per_episode": out.policy_calls,
        **_speed_fields(timings, setting.interval, zero or plan.baseline),
        "seed": int(st.seed),
        "seed_range": st.seed_range,
        "seed_first": int(plan.seeds[0]),
        "wall_s": out.wall_s,
        "first_chunk_s": out.first_chunk_s,
        "compile_s_all_tasks": compile_s,
        "env_steps_per_s": e * n_steps / out.wall_s,
        "failures": None
        if out.near_target is None
        else failure_counts(out.success, out.near_target, out.near_distractor),
        "goal_failures": None
        if out.goal_start is None
        else goal_failure_counts(out.success, out.goal_start, out.goal_end, out.goal_closest),
    }


def run_plan(
    plan: EvalPlan,
    rollouts: dict[tuple[str, ProgramKey], R.Rollout],
    timings: dict,
    compile_s: float = 0.0,
    log: Callable = print,
) -> list[dict]:
    """The run and records steps: every setting of every task in plan order (`run_setting`),
    one record each (`setting_record`), a log line each."""
    records = []
    for tp in plan.tasks:
        for setting in tp.settings:
            rec = setting_record(plan, tp, setting, run_setting(plan, tp, setting, rollouts), timings, compile_s)
            records.append(rec)
            log(
                f"[eval] {rec['variant']} {tp.task} {rec['split']} k={rec['interval']} "
                f"d={rec['latency']} {rec['latency_mode']}: {rec['successes']}/{rec['episodes']}"
                f" = {rec['rate']:.2f} [{rec['ci_low']:.2f}, {rec['ci_high']:.2f}] "
                f"({rec['wall_s']:.1f}s)"
            )
    return records


# ----------------------------------------------------------------------------- pipeline
def evaluate_in_process(job: EvalJob, timings: Callable[[], dict], log: Callable = print) -> list[dict]:
    """plan -> compile -> run -> records, all in this process. timings() -> the speed timings
    (`speed_timings`; called before planning in the latency-aware modes, whose schedules need
    them, else after the compiles, on a quieter machine)."""
    sp = timings() if job.settings.latency_mode != "none" else None
    if vids := video_dir(job.settings):
        os.makedirs(vids, exist_ok=True)
    plan = plan_evaluation(job, sp, log)
    rollouts, compile_s = compile_rollouts(plan, job.settings.compile_workers, log)
    return run_plan(plan, rollouts, timings(), compile_s, log)


def run_job(job: EvalJob, measured: dict | None = None, log: Callable = print) -> list[dict]:
    """Evaluates a prepared job: starts the speed probe (unless `measured`, timings taken by
    another process, are given), then runs in this process or, for job.processes > 1, in
    worker processes (`evaluate_in_processes`). Returns the records in task order."""
    probe = start_speed_probe(job, log) if measured is None else None
    timings = functools.cache(functools.partial(speed_timings, job, probe, measured, log))
    if job.processes > 1:
        return evaluate_in_processes(job, timings, log)
    return evaluate_in_process(job, timings, log)


def evaluate(
    ckpt_path: str | None,
    tasks: Sequence[str] | None = None,
    intervals=(1,),
    episodes: int = 50,
    split: str = "seen",
    latency: int = 0,
    latency_mode: str = "none",
    seed: int = 0,
    seed_range: str = "reporting",
    videos: int = 0,
    out_dir: str | None = None,
    expert: bool = False,
    time_scale: float = 1.0,
    timings_ms: dict | None = None,
    batch_size: int = 64,
    speed_calls: int = 100,
    env_factory: Callable | None = None,
    which: str = "best",
    log: Callable = print,
    baseline: str | None = None,
    with_baseline: bool = False,
    compile_workers: int | None = None,
    agent: "Agent | None" = None,
    random_weights: dict | None = None,
    processes: int | None = None,
    instructions: str | None = None,
    object_speed: float | None = None,
    vlm_in_flight: int | None = None,
) -> list[dict]:
    """Evaluates one checkpoint (or, with expert=True / ckpt_path=None, the scripted experts;
    with baseline="zero", the do-nothing policy on the checkpoint's tasks / env config).
    Returns one record (a JSON-ready dict, see the module doc) per task x setting, in task
    order. Bad inputs raise EvalError before any work. The steps, each usable alone:
    `EvalSettings.checked` -> `prepare` (EvalJob) -> `run_job`: speed probe, then
    `plan_evaluation` (EvalPlan) -> `compile_rollouts` -> `run_plan` (records), in this
    process (`evaluate_in_process`) or in worker processes (`evaluate_in_processes`).

    ckpt_path: run dir, its checkpoints dir or one step dir (None: the experts, or with
        `agent` / `random_weights` nothing). which: "best" or "latest" checkpoint of a run.
    tasks: task names (default: the checkpoint's training tasks).
    intervals: VLM refresh intervals k >= 1 (policy calls per VLM call).
    episodes: episodes per task and setting (the same episodes for every setting).
    split: "seen", "unseen-scene" or "unseen-combo".
    latency: d >= 0 control ticks of VLM staleness (latency_mode "none").
    latency_mode: "none" (ideal schedule), "parallel" or "in-turn": d and the policy's hold
        come from the batch-1 latencies (measured, or `timings_ms`) x time_scale, turned into
        control ticks (see hirt_jax.rollout).
    seed, seed_range: evaluation seed s in [0, 10) of the "reporting" (default) or "selection"
        range of `envs_mjx.seeds`: choose settings on "selection", report on "reporting".
    videos: GIFs of the first N episodes per setting under out_dir/videos (needs out_dir).
    out_dir: directory for the GIFs (None: nothing written; `write_outputs` writes the tables).
    expert: evaluate the scripted experts (their tasks and env config from ckpt_path if given).
    time_scale: simulated hardware factor > 0 on the latencies (4.0: 4x slower than measured).
    timings_ms: {'vlm_ms', 'policy_ms'} (ms at batch 1) to use instead of the measured ones.
    batch_size: episodes per rollout call (rounded up to a multiple of the local devices).
    speed_calls: timed calls per module of the speed probe (median reported).
    env_factory: env_factory(task, split) -> env (tests); default: envs_mjx.env.make_env with
        the checkpoint's env config.
    log: called with each progress line ("[eval] ..."), from worker threads too.
    baseline: "zero" evaluates the do-nothing baseline instead (interval 1, variant
        "do-nothing"), on the checkpoint's tasks and env config.
    with_baseline: also run the do-nothing baseline on the same episodes through the *same
        compiled rollout* as the checkpoint (zero_action flag; saves one compile per task).
    compile_workers: rollout programs compiled (and tasks planned) at once (default: one per
        program, at most min(CPU count, 8)); see `compile_rollouts`.
    agent: evaluate this Agent instead of a checkpoint, in this process; `tasks` must be given.
    random_weights: evaluate `random_agent(**random_weights)` (e.g. {"preset": "base"}; for
        timing), which worker processes can rebuild; `tasks` must be given.
    processes: evaluate the tasks in this many worker processes (`evaluate_in_processes`).
        Default: min(tasks, CPU count // 2, 8) when the agent and envs can be rebuilt in a
        child process (a checkpoint, the expert, the baseline or random_weights; default envs
        or a module-level env_factory) and the GPU is not preallocated, else 1.
    instructions: the instruction set the envs draw from (`envs_mjx.tasks.base.INSTRUCTION_SETS`:
        "train", "heldout" paraphrases, "colour" words); None: the checkpoint's (its demos').
    object_speed: factor on the moving tasks' object speeds (`EnvConfig.object_speed`; 0: the
        same episodes with the objects still); None: the checkpoint's env config (1).
    vlm_in_flight: at most this many VLM calls running at once (1: one VLM worker, which
        skips the due refreshes that find it busy); None: no limit (a pipelined VLM when the
        latency exceeds the interval). See hirt_jax.rollout.
    """
    settings = EvalSettings.checked(
        intervals=intervals,
        episodes=episodes,
        split=split,
        latency=latency,
        latency_mode=latency_mode,
        seed=seed,
        seed_range=seed_range,
        videos=videos,
        out_dir=out_dir,
        time_scale=time_scale,
        timings_ms=timings_ms,
        batch_size=batch_size,
        speed_calls=speed_calls,
        with_baseline=with_baseline,
        compile_workers=compile_workers,
        processes=processes,
        instructions=instructions,
        object_speed=object_speed,
        vlm_in_flight=vlm_in_flight,
    )
    source = AgentSource(ckpt_path, which, expert, baseline, random_weights)
    job = prepare(settings, source, tasks, agent=agent, env_factory=env_factory, processes=processes, log=log)
    return run_job(job, log=log)


def evaluate_checkpoints(
    ckpt_paths: Sequence[str],
    tasks: Sequence[str] | None = None,
    intervals=(1,),
    episodes: int = 50,
    seed: int = 0,
    seed_range: str = "selection",
    batch_size: int = 64,
    speed_calls: int = 10,
    env_factory: Callable | None = None,
    compile_workers: int | None = None,
    log: Callable = print,
) -> Iterator[tuple[str, list[dict]]]:
    """Evaluates several checkpoints of one model config (e.g. the kept steps of one run) on
    the same episodes, compiling the rollout programs once: each checkpoint's weights go into
    the compiled programs (`Rollout.with_fns`). Yields (path, records) per checkpoint, in
    order, as each finishes; records as `evaluate`'s (seen split, latency mode "none"). The
    first checkpoint's tasks and env config are every one's; a checkpoint of another model
    config, other tasks or env config raises EvalError when its turn comes (the records of the
    ones before it are yielded already); a missing path, before any work. Runs in this process."""
    paths = [os.fspath(p) for p in ckpt_paths]
    if not paths:
        raise EvalError("no checkpoints to evaluate")
    if missing := [p for p in paths if not os.path.exists(p)]:
        raise EvalError(f"no checkpoint at {missing[0]!r}")
    settings = EvalSettings.checked(
        intervals=intervals,
        episodes=episodes,
        seed=seed,
        seed_range=seed_range,
        batch_size=batch_size,
        speed_calls=speed_calls,
        compile_workers=compile_workers,
        processes=1,
    )
    job = prepare(settings, AgentSource(paths[0]), tasks, env_factory=env_factory, processes=1, log=log)
    timings = functools.cache(functools.partial(speed_timings, job, start_speed_probe(job, log), None, log))
    plan = plan_evaluation(job, None, log)
    rollouts, compile_s = compile_rollouts(plan, compile_workers, log)
    first = job.agent
    for i, path in enumerate(paths):
        agent = first if i == 0 else load_agent(path)
        same = ("tasks", "env_config", "context", "max_text_len", "views", "vlm_every_step")
        if any(getattr(agent, k) != getattr(first, k) for k in same):
            raise EvalError(f"{path}: another run's checkpoint (tasks, env or model config differ from {paths[0]})")
        try:
            swapped = {k: r.with_fns(agent.vlm_fn, agent.policy) for k, r in rollouts.items()}
        except ValueError:
            raise EvalError(f"{path}: another model config than {paths[0]}; evaluate it on its own") from None
        yield (
            path,
            run_plan(dataclasses.replace(plan, agent=agent), swapped, timings(), compile_s if i == 0 else 0.0, log),
        )


# ----------------------------------------------------------------------------- worker processes
def evaluate_in_processes(job: EvalJob, timings: Callable[[], dict], log: Callable = print) -> list[dict]:
    """The multi-process wrapper: job.processes worker processes (`hirt_jax.eval_worker`, one
    group of tasks each, every job.processes-th task), so that their tracing, which holds the
    GIL, runs in parallel too. The workers share the device and rebuild the agent from
    job.source; this process compiles the speed probe meanwhile and times it after they
    finish, on a quiet machine (latency-aware modes time it first: their schedules need it),
    and writes its timings (timings() -> `speed_timings`) into every record. Per-setting
    `wall_s` and `env_steps_per_s` then include the sharing of the device with the other
    workers, and `compile_s_all_tasks` is that worker's own. Returns the records in task order."""
    sp = timings() if job.settings.latency_mode != "none" else None  # schedules need it now
    n_proc, tasks = job.processes, job.tasks
    spec = worker_spec(job, {k: float(sp[k]) for k in ("vlm_ms", "policy_ms", "step_ms")} if sp else {})
    log(f"[eval] {len(tasks)} task(s) in {n_proc} worker processes")
    if _gpu_preallocated():
        log(
            "[eval] note: this process preallocated most of the GPU memory and the workers "
            "share the rest; set XLA_PYTHON_CLIENT_PREALLOCATE=false before jax starts, as "
            "eval.py does"
        )
    groups = [tasks[i::n_proc] for i in range(n_proc)]
    recs = _run_workers([(g, {**spec, "tasks": list(g)}) for g in groups], log)
    sp = timings()
    step = job.agent.meta.get("step")
    if any(r["ckpt_step"] not in (None, step) for r in recs if r["variant"] != "do-nothing"):
        raise EvalError(
            f"a worker loaded another checkpoint step than this process ({step}): "
            "was the run still training? evaluate a finished run or one step dir"
        )
    by_task = {t: [r for r in recs if r["task"] == t] for t in tasks}
    return [{**r, **_speed_fields(sp, r["interval"], r["variant"] == "do-nothing")} for t in tasks for r in by_task[t]]


def worker_spec(job: EvalJob, measured: dict) -> dict:
    """The JSON spec of a worker process (less its "tasks"): the agent source, the env
    factory's import path, the settings and the speed timings measured here (ms; {} when
    they are taken after the workers finish)."""
    return {
        "source": job.source.to_json(),
        "env_factory": job.env_factory_path,
        "settings": job.settings.to_json(),
        "measured": measured,
    }


def evaluate_spec(spec: dict, log: Callable = print) -> list[dict]:
    """Runs one worker's share of an evaluation (`hirt_jax.eval_worker`): `spec` is the JSON
    that `evaluate_in_processes` wrote for it (`worker_spec` and its "tasks"), run in this
    process with the given speed timings."""
    factory = _import_object(spec["env_factory"]) if spec.get("env_factory") else None
    settings = EvalSettings.checked(processes=1, **spec["settings"])
    job = prepare(settings, AgentSource(**spec["source"]), spec["tasks"], env_factory=factory, processes=1, log=log)
    return run_job(job, measured=spec["measured"], log=log)


def _import_path(fn) -> str | None:
    """ "module:qualname" of a module-level function (a child process can import it), else None."""
    mod, qual = getattr(fn, "__module__", None), getattr(fn, "__qualname__", "")
    if not inspect.isfunction(fn) or not mod or mod == "__main__" or "<" in qual:
        return None
    path = f"{mod}:{qual}"
    try:
        return path if _import_object(path) is fn else None
    except (ImportError, AttributeError):
        return None


def _import_object(path: str):
    mod, qual = path.split(":", 1)
    obj = importlib.import_module(mod)
    for part in qual.split("."):
        obj = getattr(obj, part)
    return obj


def _gpu_preallocated() -> bool:
    """True when this process runs on a GPU that JAX preallocates (most of its memory is then
    this process's, and worker processes would share what is left)."""
    return jax.default_backend() == "gpu" and os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE", "true").lower() not in (
        "false",
        "0",
    )


def _n_processes(processes: int | None, n_tasks: int, rebuildable: bool, user_factory, factory_path: str | None) -> int:
    """Worker processes for an evaluation: see `evaluate`. rebuildable: a worker can build
    the same agent (from the checkpoint / expert / baseline / random_weights arguments).
    factory_path: `_import_path(user_factory)`."""
    if processes is None:
        if not rebuildable or user_factory is not None or _gpu_preallocated():
            return 1
        return max(1, min(n_tasks, runtime.cpu_count() // 2, runtime.MAX_COMPILE_WORKERS))
    if isinstance(processes, bool) or not isinstance(processes, int) or processes < 1:
        raise EvalError(f"processes must be an integer >= 1, got {processes!r}")
    if processes > 1 and n_tasks > 1:
        if not rebuildable:
            raise EvalError(
                "processes > 1 needs an agent a worker can rebuild (a checkpoint, "
                "the expert, the baseline or random_weights=), not agent=; "
                "use processes=1"
            )
        if user_factory is not None and factory_path is None:
            raise EvalError(
                "processes > 1 needs env_factory to be a module-level function (workers import it); use processes=1"
            )
    return min(processes, n_tasks)


def _run_workers(jobs: list[tuple[tuple[str, ...], dict]], log: Callable) -> list[dict]:
    """Starts one `python -m hirt_jax.eval_worker` per (tasks, spec) job, relays their "[eval]"
    lines to `log`, waits for all and returns their records in job order. When a worker fails,
    the others are stopped, its last lines of output are logged and EvalError names it."""
    tmp = tempfile.mkdtemp(prefix="hirt_eval_")
    cache = jax.config.jax_compilation_cache_dir
    env = {
        **os.environ,
        "XLA_PYTHON_CLIENT_PREALLOCATE": "false",  # share the device
        "PYTHONPATH": os.pathsep.join(p for p in sys.path if p),
        "HIRT_JAX_CACHE_DIR": str(cache) if cache else "off",
    }
    procs, readers, tails = [], [], []
    lock = threading.Lock()

    def relay(i, names, stream, tail):
        for line in stream:  # always drained, so a worker never blocks on its pipe
            line = line.rstrip()
            if line:
                tail.append(line)
            if line.startswith("[eval]"):
                try:
                    with lock:
                        log(f"[eval] [worker {i}: {','.join(names)}]{line[6:]}")
                except Exception:  # noqa: BLE001 - a broken log must not stall the worker
                    pass

    try:
        for i, (names, spec) in enumerate(jobs):
            spec_path = os.path.join(tmp, f"spec{i}.json")
            with open(spec_path, "w") as f:
                json.dump(spec, f)
            p = subprocess.Popen(
                [sys.executable, "-m", "hirt_jax.eval_worker", spec_path, os.path.join(tmp, f"out{i}.json")],
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                env=env,
            )
            tails.append(collections.deque(maxlen=30))
            readers.append(threading.Thread(target=relay, args=(i, names, p.stdout, tails[-1]), daemon=True))
            readers[-1].start()
            procs.append(p)
        failed = None
        while failed is None and any(p.poll() is None for p in procs):
            failed = next((i for i, p in enumerate(procs) if p.poll() not in (None, 0)), None)
            time.sleep(0.2)
        if failed is None:
            failed = next((i for i, p in enumerate(procs) if p.returncode != 0), None)
        if failed is not None:
            for p in procs:
                if p.poll() is None:
                    p.kill()
            for p in procs:
                p.wait()
        for t in readers:
            t.join(timeout=10)
        if failed is not None:
            names, p = jobs[failed][0], procs[failed]
            with lock:
                log(
                    f"[eval] worker {failed} ({', '.join(names)}) failed; its last output:\n" + "\n".join(tails[failed])
                )
            last = tails[failed][-1] if tails[failed] else "(no output)"
            raise EvalError(f"evaluation worker {failed} ({', '.join(names)}) exited with code {p.returncode}: {last}")
        records = []
        for i in range(len(jobs)):
            with open(os.path.join(tmp, f"out{i}.json")) as f:
                records += json.load(f)["records"]
        return records
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        shutil.rmtree(tmp, ignore_errors=True)


# ----------------------------------------------------------------------------- reporting
NEAR_M = 0.05  # "came near" an object: the end effector within 5 cm of it


def failure_counts(
    success: np.ndarray, near_target: np.ndarray, near_distractor: np.ndarray, near: float = NEAR_M
) -> dict:
    """Why the failed episodes failed, from the closest approaches (m, [E] each) that the
    rollout tracks: {"wrong_object": came near a distractor and never near the target,
    "near_not_finished": came near the target but did not succeed, "never_near": neither}."""
    fail = ~np.asarray(success, bool)
    at_t, at_d = near_target < near, near_distractor < near
    return {
        "wrong_object": int((fail & at_d & ~at_t).sum()),
        "near_not_finished": int((fail & at_t).sum()),
        "never_near": int((fail & ~at_t & ~at_d).sum()),
    }


MOVED_M = 0.02  # an object "moved towards" a goal: it ended at least 2 cm closer to it


def goal_failure_counts(
    success: np.ndarray,
    goal_start: np.ndarray,
    goal_end: np.ndarray,
    goal_closest: np.ndarray | None = None,
    moved: float = MOVED_M,
) -> dict:
    """Where the failed episodes of an object-to-goal task left the object, from its (x, y)
    distances to its named goal and to the nearest other goal at reset and at the end (m,
    [E, 2] each): {"wrong_goal": ended nearer another goal than the named one, having moved
    towards it, "short_of_goal": otherwise, moved towards the named goal but not into it,
    "not_moved": neither (the object stayed, moved away from both goals, or moved towards the
    other goal but ended nearer its own), "final_goal_m": the median final distance to the
    named goal over the failed episodes (None without any)}. With `goal_closest` (the closest
    the object came to its named goal, m [E]) also "closest_goal_m", its median over the failed
    episodes, and "came_towards": the failed episodes whose object was at some tick `moved`
    or more closer to the named goal than at reset (whatever became of it after)."""
    fail = ~np.asarray(success, bool)
    start, end = np.asarray(goal_start, np.float64), np.asarray(goal_end, np.float64)
    to_other = (end[:, 1] < end[:, 0]) & (start[:, 1] - end[:, 1] >= moved)
    to_goal = ~to_other & (start[:, 0] - end[:, 0] >= moved)
    out = {
        "wrong_goal": int((fail & to_other).sum()),
        "short_of_goal": int((fail & to_goal).sum()),
        "not_moved": int((fail & ~to_other & ~to_goal).sum()),
        "final_goal_m": float(np.median(end[fail, 0])) if fail.any() else None,
    }
    if goal_closest is not None:
        closest = np.asarray(goal_closest, np.float64)
        out["closest_goal_m"] = float(np.median(closest[fail])) if fail.any() else None
        out["came_towards"] = int((fail & (start[:, 0] - closest >= moved)).sum())
    return out


def average_records(records: list[dict]) -> list[dict]:
    """Per (variant, split, interval, latency, latency_mode, VLM calls in flight): mean rate
    over tasks, with a Wilson CI on the pooled episodes."""
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault(
            (
                r["variant"],
                r["ckpt"],
                r["split"],
                r["interval"],
                r["latency"],
                r["latency_mode"],
                r.get("vlm_in_flight"),
            ),
            [],
        ).append(r)
    out = []
    for (v, ck, sp, k, d, m, fl), rs in groups.items():
        s, n = sum(r["successes"] for r in rs), sum(r["episodes"] for r in rs)
        lo, hi = wilson_interval(s, n)
        fails = [r.get("failures") for r in rs]
        out.append(
            {
                **{
                    kk: rs[0][kk]
                    for kk in ("vlm_ms", "policy_ms", "step_ms", "hz_in_turn", "hz_parallel", "device_kind")
                },
                "failures": {kk: sum(f[kk] for f in fails) for kk in fails[0]} if all(fails) else None,
                "variant": v,
                "ckpt": ck,
                "task": "average",
                "split": sp,
                "interval": k,
                "latency": d,
                "latency_mode": m,
                "vlm_in_flight": fl,
                "episodes": n,
                "successes": s,
                "rate": float(np.mean([r["rate"] for r in rs])),
                "ci_low": lo,
                "ci_high": hi,
            }
        )
    return out


def format_table(records: list[dict]) -> str:
    rows = records + average_records(records)
    head = (
        f"{'variant':12s} {'task':22s} {'split':12s} {'k':>3s} {'d':>3s} {'mode':8s} "
        f"{'success':>9s} {'95% CI':>14s} {'steps':>6s} {'Hz(turn)':>9s} {'Hz(par)':>8s} "
        f"{'fail wrong/near/never':>21s}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        ms = r.get("mean_steps")
        f = r.get("failures")
        fails = "-" if not f else f"{f['wrong_object']}/{f['near_not_finished']}/{f['never_near']}"
        lines.append(
            f"{r['variant'][:12]:12s} {r['task'][:22]:22s} {r['split']:12s} "
            f"{r['interval']:3d} {r['latency']:3d} {r['latency_mode']:8s} "
            f"{r['successes']:4d}/{r['episodes']:<4d} [{r['ci_low']:.2f}, {r['ci_high']:.2f}] "
            f"{(f'{ms:.1f}' if ms is not None else '-'):>6s} "
            f"{_hz(r['hz_in_turn']):>9s} {_hz(r['hz_parallel']):>8s} {fails:>21s}"
        )
    goals = [r for r in records if r.get("goal_failures")]
    if goals:
        lines.append(
            "failed episodes' object (wrong goal / short of goal / not moved; median final distance to goal; "
            "median closest distance, and how many came 2 cm closer at some tick):"
        )
        cm = lambda v: "-" if v is None else f"{100 * v:.1f} cm"  # noqa: E731
        for r in goals:
            g = r["goal_failures"]
            closest = ""
            if "came_towards" in g:
                closest = f"; closest {cm(g['closest_goal_m'])}, {g['came_towards']} came closer"
            lines.append(
                f"  {r['variant'][:12]:12s} {r['task'][:22]:22s} {r['split']:12s} k={r['interval']} "
                f"d={r['latency']} {r['latency_mode']}: "
                f"{g['wrong_goal']}/{g['short_of_goal']}/{g['not_moved']}; {cm(g['final_goal_m'])}{closest}"
            )
    return "\n".join(lines)


def _hz(x):
    return "inf" if x == float("inf") else f"{x:.1f}"


CSV_FIELDS = (
    "variant",
    "ckpt",
    "task",
    "split",
    "interval",
    "latency",
    "latency_mode",
    "vlm_in_flight",
    "time_scale",
    "episodes",
    "successes",
    "rate",
    "ci_low",
    "ci_high",
    "mean_steps",
    "vlm_ms",
    "policy_ms",
    "step_ms",
    "hz_in_turn",
    "hz_parallel",
    "device_kind",
    "cpu",
    "env_steps_per_s",
    "seed_range",
    "seed_first",
    "fail_wrong_object",
    "fail_near_not_finished",
    "fail_never_near",
    "goal_wrong_goal",
    "goal_short_of_goal",
    "goal_not_moved",
    "goal_final_goal_m",
    "goal_closest_goal_m",
    "goal_came_towards",
)


def write_outputs(records: list[dict], out_dir: str, plot: bool = True) -> dict:
    """results.json, results.csv and success_vs_hz.png under out_dir; returns their paths."""
    import csv

    os.makedirs(out_dir, exist_ok=True)
    paths = {"json": os.path.join(out_dir, "results.json"), "csv": os.path.join(out_dir, "results.csv")}
    with open(paths["json"] + ".tmp", "w") as f:
        json.dump(
            {"records": records, "average": average_records(records), "hardware": speed.hardware_info()}, f, indent=1
        )
    os.replace(paths["json"] + ".tmp", paths["json"])
    with open(paths["csv"], "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in records + average_records(records):
            w.writerow(
                {
                    **r,
                    **{f"fail_{k}": v for k, v in (r.get("failures") or {}).items()},
                    **{f"goal_{k}": v for k, v in (r.get("goal_failures") or {}).items()},
                }
            )
    if plot:
        paths["png"] = os.path.join(out_dir, "success_vs_hz.png")
        plot_success_vs_hz(records, paths["png"])
    return paths


def plot_success_vs_hz(records: list[dict], path: str) -> None:
    """Average success against effective control rate (in-turn Hz) across intervals, one
    curve per (variant, checkpoint, latency setting), like the paper's Figure 3."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    avg = average_records(records)
    fig, ax = plt.subplots(figsize=(5.5, 4))
    curves: dict[tuple, list[dict]] = {}
    for r in avg:
        curves.setdefault((r["variant"], r["ckpt"], r["split"], r["latency_mode"]), []).append(r)
    finite = [r["hz_in_turn"] for r in avg if math.isfinite(r["hz_in_turn"])]
    cap = (max(finite) * 1.15) if finite else 1.0
    for (v, ck, sp, m), rs in curves.items():
        rs = sorted(rs, key=lambda r: r["interval"])
        if v == "expert":  # no models, no compute time: the upper bound as a line
            ax.axhline(100 * rs[0]["rate"], ls="--", color="k", lw=1, label=f"expert ({sp})")
            continue
        x = [min(r["hz_in_turn"], cap) for r in rs]
        y = [100 * r["rate"] for r in rs]
        err = [
            [max(0.0, 100 * (r["rate"] - r["ci_low"])) for r in rs],
            [max(0.0, 100 * (r["ci_high"] - r["rate"])) for r in rs],
        ]
        run = (
            os.path.basename(os.path.dirname(ck.rstrip("/")))
            if ck and "/checkpoints/" in ck
            else os.path.basename(str(ck).rstrip("/"))
        )
        label = f"{v} [{run}] ({sp}{'' if m == 'none' else ', ' + m})"
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=label)
        for xi, yi, r in zip(x, y, rs):
            ax.annotate(f"k={r['interval']}", (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xlabel("effective control rate, run in turn (Hz)")
    ax.set_ylabel("average success rate (%)")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
