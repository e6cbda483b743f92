"""Optax optimiser: AdamW with warm-up + cosine, global-norm clipping, separate learning
rates for the VLM part (LoRA / heads) and the fast policy, frozen base weights.

Chain (per update):
  1. zero the gradients of frozen leaves (models' `trainable_mask` False), so they neither
     count in the clipping norm nor get updated;
  2. clip_by_global_norm(clip_norm) over the trainable gradients;
  3. optax.multi_transform: "vlm" -> AdamW(schedule(lr_vlm)), "policy" -> AdamW(schedule(lr_policy)),
     "frozen" -> set_to_zero (no Adam moments are stored for frozen weights);
  4. optionally wrapped in optax.MultiSteps(k) for gradient accumulation: the inner optimiser
     (and its schedule) steps once every k micro-steps.
Parameters stay float32 (master weights); bf16 compute casts a copy inside the loss.
"""

from __future__ import annotations

from typing import Any

import jax
import optax


def schedule(peak_lr: float, warmup_steps: int, total_steps: int, end_frac: float = 0.1) -> optax.Schedule:
    """Linear warm-up from 0 to `peak_lr` over `warmup_steps`, cosine decay to
    `end_frac * peak_lr` at `total_steps` (optimiser steps)."""
    total = max(int(total_steps), 1)
    warm = int(min(max(warmup_steps, 0), max(total - 1, 0)))
    return optax.warmup_cosine_decay_schedule(0.0, peak_lr, warm, total, end_value=peak_lr * end_frac)


def param_labels(params: Any, trainable: Any) -> Any:
    """'frozen' where trainable is False, else 'vlm' under params['vlm'], 'policy' elsewhere."""

    def label(path, keep):
        if not keep:
            return "frozen"
        top = getattr(path[0], "key", None) if path else None
        return "vlm" if top == "vlm" else "policy"

    return jax.tree_util.tree_map_with_path(label, trainable)


def make_optimizer(
    params: Any,
    trainable: Any,
    *,
    lr_policy: float,
    lr_vlm: float,
    warmup_steps: int,
    total_steps: int,
    weight_decay: float = 1e-4,
    clip_norm: float = 1.0,
    end_lr_frac: float = 0.1,
    b1: float = 0.9,
    b2: float = 0.999,
    grad_accum: int = 1,
) -> optax.GradientTransformation:
    """total_steps / warmup_steps are in micro-steps (train steps); with grad_accum = k the
    schedules run over total_steps // k optimiser updates."""
    k = max(int(grad_accum), 1)
    opt_steps = max(total_steps // k, 1)
    warm = warmup_steps // k
    labels = param_labels(params, trainable)
    frozen = jax.tree_util.tree_map(lambda l: l == "frozen", labels)

    def adamw(lr):
        return optax.adamw(schedule(lr, warm, opt_steps, end_lr_frac), b1=b1, b2=b2, weight_decay=weight_decay)

    tx = optax.chain(
        optax.masked(optax.set_to_zero(), frozen),
        optax.clip_by_global_norm(clip_norm) if clip_norm and clip_norm > 0 else optax.identity(),
        optax.multi_transform(
            {"vlm": adamw(lr_vlm), "policy": adamw(lr_policy), "frozen": optax.set_to_zero()}, labels
        ),
    )
    if k > 1:
        tx = optax.MultiSteps(tx, every_k_schedule=k)
    return tx
