"""Bring your own policy: evaluate any jittable dual-system (or single) policy in the batched
envs, under VLM refresh interval k and latency d, through the same rollout, episode seeds,
success test and failure analysis as the checkpoints of this project.

    from hirt_jax import harness
    agent = harness.make_agent(policy_fn, vlm_fn, context=2, views=("wrist", "front"))
    records = harness.evaluate_agent(agent, ["reach", "button"], intervals=(1, 6), latency=2,
                                     seed_range="selection", episodes=64)

The two functions (pure, jittable; the rollout vmaps nothing, it calls them on the batch):
  vlm_fn(image uint8 [B, H, W, 3], tokens int32 [B, L]) -> latent [B, D]
      the slow system: the front camera and the instruction's tokens; called every k-th
      control tick, its latent reaching the policy d ticks later (`hirt_jax.rollout`).
  policy_fn(frames [B, T, ...], mask bool [B, T], latent [B, D]) -> action float32 [B, 4]
      the fast system, every tick: the last T = `context` inputs of its `views` (uint8 camera
      images [B, T, H, W, 3V] stacked on channels in `views` order, or with views=("state",)
      the privileged features float32 [B, T, F] of `data.state_keys`; mask False marks
      padding at episode start) and the latest latent it has received. Action: Δ end effector
      (dx, dy, dz) in metres per control tick (clipped by the env to EnvConfig.max_delta) and
      a gripper command (> 0.5 closes).
Without a vlm_fn the latent is a zero placeholder and k, d change nothing (a single policy).
Weights can be closed over, or, so that the jitted rollout takes them as arguments instead of
constants, bound with `jax.tree_util.Partial(fn, params)`.
"""

from __future__ import annotations

from typing import Callable, Sequence

from hirt_jax import evaluate as E
from hirt_jax import rollout as R
from hirt_jax.text import tokenize as byte_tokenize

CAMERAS = ("wrist", "front")


def make_agent(
    policy_fn: Callable,
    vlm_fn: Callable | None = None,
    *,
    name: str = "custom",
    context: int = 1,
    views: Sequence[str] = ("wrist",),
    tokenize: Callable = byte_tokenize,
    max_text_len: int = 64,
    env_config: dict | None = None,
) -> E.Agent:
    """The functions as an `evaluate.Agent` (see the module doc for their contracts).

    tokenize(texts, max_text_len) -> int32 [N, max_text_len]: the instruction tokens vlm_fn
    reads (default: this project's byte-level tokenizer; it refuses a longer instruction).
    env_config: `envs_mjx.env.EnvConfig` fields of the envs (e.g. {"image_size": 32}).
    Bad arguments raise EvalError (one line) before anything is traced."""
    if not callable(policy_fn):
        raise E.EvalError(f"policy_fn must be a function (frames, mask, latent) -> action [B, 4], got {policy_fn!r}")
    if vlm_fn is not None and not callable(vlm_fn):
        raise E.EvalError(f"vlm_fn must be a function (image, tokens) -> latent [B, D] or None, got {vlm_fn!r}")
    if isinstance(context, bool) or not isinstance(context, int) or context < 1:
        raise E.EvalError(f"context must be an int >= 1 (frames the policy sees), got {context!r}")
    views = tuple(views)
    if views != ("state",) and (not views or any(v not in CAMERAS for v in views) or len(set(views)) < len(views)):
        raise E.EvalError(f"views must be distinct cameras of {CAMERAS} or ('state',), got {views!r}")
    if isinstance(max_text_len, bool) or not isinstance(max_text_len, int) or max_text_len < 1:
        raise E.EvalError(f"max_text_len must be an int >= 1, got {max_text_len!r}")
    return E.Agent(
        name=name,
        vlm_fn=R.null_vlm if vlm_fn is None else vlm_fn,
        policy=policy_fn,
        context=context,
        max_text_len=max_text_len,
        tokenize=tokenize,
        tasks=(),
        env_config=dict(env_config or {}),
        views=views,
        meta={"ckpt": None, "agent": name},
    )


def evaluate_agent(agent: E.Agent, tasks: Sequence[str], **kwargs) -> list[dict]:
    """Evaluates `agent` on `tasks` in this process: one record per task x setting (success
    with its Wilson interval, steps, failure counts, speed fields...), as `evaluate.evaluate`
    returns them. kwargs: `evaluate.evaluate`'s settings (intervals, latency, latency_mode,
    episodes, split, seed, seed_range, instructions, batch_size, timings_ms, videos, out_dir,
    with_baseline, log...); `evaluate.write_outputs(records, out_dir)` writes the tables."""
    if isinstance(tasks, str) or not tasks:
        raise E.EvalError(f"tasks must be a non-empty list of task names, got {tasks!r}")
    for k in ("ckpt_path", "agent", "expert", "baseline", "random_weights", "processes", "env_factory"):
        if k in kwargs:
            raise E.EvalError(f"evaluate_agent: {k}= does not apply to a given agent")
    return E.evaluate(None, tasks=list(tasks), agent=agent, processes=1, **kwargs)
