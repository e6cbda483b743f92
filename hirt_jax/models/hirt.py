"""HiRT model and the pure functions the trainer and rollout call.

  params = init_params(cfg, key)                           # {"vlm": ..., "policy": ...}
  params = random_params(cfg, seed)                        # same tree, host-filled (timing only)
  latent = vlm_latent(cfg, params, image, tokens)          # uint8 [B,H,W,3], int32 [B,L] -> f32 [B, latent_dim]
  latent = vlm_latent(cfg, params, image, tokens, qformer_tokens)   # + Q-Former ids int32 [B,Lq]
  h, valid = vlm_features(cfg, params, image, tokens)      # its frozen-able first stage: [B,N,W_lm], bool [B,N]
  latent = vlm_pool(cfg, params, h, valid)                 # its trained second stage (= vlm_latent)
  dxyz, grip = policy_action(cfg, params, frames, frame_mask, latent)
                                                           # uint8 [B,T,H,W,3V], bool [B,T], [B,Dz] -> f32 [B,3], [B]
  dxyz, grip = policy_chunk(cfg, params, frames, frame_mask, latent)
                                                           # the next C = cfg.action_chunk actions: f32 [B,C,3], [B,C]
  dxyz, grip, target = policy_action_aux(cfg, params, frames, frame_mask, latent)
                                                           # + aux target head f32 [B,3] (training only)
  logits, grip, centres = policy_logits(cfg, params, frames, frame_mask, latent)
                                                           # binned head: f32 [B,C,3,K], [B,C], bin values [K]
  mask = trainable_mask(cfg, params)                       # same tree, bool (False = frozen)

``cfg`` is hashable/static: ``jax.jit(functools.partial(vlm_latent, cfg))``. Each function
touches only its own subtree, so ``params["vlm"]`` alone suffices for vlm_latent and
``params["policy"]`` alone for policy_action (pass ``{"policy": ...}``).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn
import numpy as np
from flax import traverse_util

from hirt_jax.models.config import HiRTConfig
from hirt_jax.models.layers import LORA_LEAVES
from hirt_jax.models.policy import FastPolicy, LatentActionHead, bin_centres, decode_bins
from hirt_jax.models.vlm import TextEncoder, VLMLatent

Params = Any


class HiRT(nn.Module):
    """Whole model; ``__call__(image, tokens, frames, frame_mask) -> (dxyz [B,C,3], grip_logit [B,C])``."""

    cfg: HiRTConfig

    def setup(self):
        c = self.cfg
        self.vlm = VLMLatent(c) if c.uses_vlm else TextEncoder(c)
        self.policy = FastPolicy(c) if c.has_fast_policy else LatentActionHead(c)

    def encode(self, image, tokens, qformer_tokens=None):
        """uint8 [B,H,W,3], int32 [B,L] (LM ids), int32 [B,Lq] | None (Q-Former ids)
        -> f32 [B, latent_dim]."""
        return self.vlm(image, tokens, qformer_tokens).astype(jnp.float32)

    def features(self, image, tokens, qformer_tokens=None):
        """VLM variants: `VLMLatent.features` -> (h [B, N, W_lm], valid bool [B, N])."""
        return self.vlm.features(image, tokens, qformer_tokens)

    def pool(self, h, valid):
        """VLM variants: `VLMLatent.pool` -> f32 [B, latent_dim]."""
        return self.vlm.pool(h, valid).astype(jnp.float32)

    def act(self, frames, frame_mask, latent, with_aux=False):
        return self.policy(frames, frame_mask, latent, with_aux)

    def __call__(self, image, tokens, frames, frame_mask):
        return self.act(frames, frame_mask, self.encode(image, tokens))


def _dummy_inputs(cfg: HiRTConfig):
    # The policy's params do not depend on its image size; the smallest image its CNN maps to
    # one token keeps init valid for every image size the spatial table holds.
    s, p = cfg.vit.image_size, cfg.policy.stem_stride * math.prod(st[2] for st in cfg.policy.stages)
    return (
        jnp.zeros((1, s, s, 3), jnp.uint8),
        jnp.ones((1, cfg.max_text_len), jnp.int32),
        jnp.zeros((1, cfg.context_len, p, p, 3 * cfg.num_views), jnp.uint8),
        jnp.ones((1, cfg.context_len), bool),
    )


def init_params(cfg: HiRTConfig, key: jax.Array) -> Params:
    """-> {"vlm": ..., "policy": ...} (param_dtype leaves). Works under jax.eval_shape.

    Initialisation runs once, so it is compiled with XLA's backend optimisations off: on a
    2-core CPU that cuts its compile time several-fold for the same random draws."""
    init = jax.jit(HiRT(cfg).init)
    args = (key, *_dummy_inputs(cfg))
    if isinstance(key, jax.core.Tracer):  # under eval_shape / an outer jit
        variables = init(*args)
    else:
        variables = init.lower(*args).compile(compiler_options=_FAST_COMPILE)(*args)
    return dict(variables["params"])


def random_params(cfg: HiRTConfig, seed: int = 0) -> Params:
    """init_params' tree (shapes, dtypes) filled on the host by numpy: no XLA program.

    For timing only (speed does not depend on the values): the base preset's init program
    compiles for ~2 min and runs for over a minute on 2 CPU cores. Values: leaves of rank >= 2
    N(0, 1/fan_in) with fan_in = prod(shape[:-1]), 1-D leaves named "scale" 1, other 1-D 0.
    The normal values come from one pool of 2^20 draws, each leaf a run of it from a random
    offset (repeating in leaves larger than the pool): filling the base preset's 456M values
    this way takes a fraction of a second instead of seconds of sampling.
    Not the model's initialisation; deterministic in ``seed``."""
    abstract = jax.eval_shape(functools.partial(init_params, cfg), jax.random.PRNGKey(0))
    rng = np.random.default_rng(seed)
    pool = rng.standard_normal(1 << 20, dtype=np.float32)
    pool2 = np.concatenate([pool, pool])  # pool2[o:o + pool.size]: the pool rotated by o, a view

    def fill(path, leaf):
        shape = tuple(leaf.shape)
        if len(shape) >= 2:
            o, n = int(rng.integers(pool.size)), math.prod(shape)
            run = pool2[o : o + min(n, pool.size)] / np.float32(math.sqrt(math.prod(shape[:-1])))
            x = np.resize(run, shape)
        else:
            x = np.full(shape, 1.0 if getattr(path[-1], "key", None) == "scale" else 0.0, np.float32)
        return jnp.asarray(x, leaf.dtype)

    return jax.tree_util.tree_map_with_path(fill, abstract)


_FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def vlm_latent(
    cfg: HiRTConfig, params: Params, image: jax.Array, tokens: jax.Array, qformer_tokens: jax.Array | None = None
) -> jax.Array:
    """image uint8 [B,H,W,3] (resized bicubically to cfg.vit.image_size), tokens int32 [B,L]
    (LM ids, 0 = pad), qformer_tokens int32 [B,Lq] (Q-Former ids, 0 = pad; None = reuse
    ``tokens``, the byte-level default) -> latent f32 [B, cfg.latent_dim].
    With real InstructBLIP weights pass both streams of ``hirt_jax.weights.load_tokenizer``:
    ``vlm_latent(cfg, p, img, ids["lm"], ids["qformer"])``.
    rt1: a text encoder over ``tokens``; the image and ``qformer_tokens`` are ignored."""
    return HiRT(cfg).apply({"params": {"vlm": params["vlm"]}}, image, tokens, qformer_tokens, method=HiRT.encode)


def vlm_features_frozen(cfg: HiRTConfig) -> bool:
    """True when `vlm_features` has no trained parameter (a VLM variant whose base is frozen
    and has no LoRA leaves): its output is then a fixed function of (image, tokens) for the
    whole run, and training may compute it once per frame (`TrainConfig.vlm_cache`)."""
    return bool(cfg.uses_vlm and cfg.lora.freeze_base and cfg.lora.rank == 0)


def vlm_features(
    cfg: HiRTConfig, params: Params, image: jax.Array, tokens: jax.Array, qformer_tokens: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """vlm_latent's first stage (VLM variants): the same inputs -> (h [B, Q + L, W_lm] in the
    compute dtype, the language model's hidden states over the Q query outputs and the L
    tokens; valid bool [B, Q + L], False at pad tokens). vlm_latent = vlm_pool(vlm_features)."""
    if not cfg.uses_vlm:
        raise ValueError(f"variant {cfg.variant!r} has no VLM features (its instruction encoder trains)")
    return HiRT(cfg).apply({"params": {"vlm": params["vlm"]}}, image, tokens, qformer_tokens, method=HiRT.features)


def vlm_pool(cfg: HiRTConfig, params: Params, h: jax.Array, valid: jax.Array) -> jax.Array:
    """vlm_latent's second stage: vlm_features' (h, valid) -> latent f32 [B, latent_dim]
    (the trained MAP pooling and projection; only params["vlm"]["map" | "latent_proj"] read)."""
    return HiRT(cfg).apply({"params": {"vlm": params["vlm"]}}, h, valid, method=HiRT.pool)


def policy_action(
    cfg: HiRTConfig, params: Params, frames: jax.Array, frame_mask: jax.Array, latent: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """frames uint8 [B,T,H,W,3V] (T <= cfg.context_len; V = 2 with use_front: [wrist, front]
    on channels), frame_mask bool [B,T] (False = padded frame), latent [B, latent_dim]
    -> (dxyz f32 [B,3], grip_logit f32 [B]) in normalised action units: the current tick's
    action (with `policy.action_chunk` > 1, the first of the chunk `policy_chunk` predicts).
    vanilla-vla: frames and frame_mask are ignored."""
    dxyz, grip = policy_chunk(cfg, params, frames, frame_mask, latent)
    return dxyz[:, 0], grip[:, 0]


def policy_chunk(
    cfg: HiRTConfig, params: Params, frames: jax.Array, frame_mask: jax.Array, latent: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """policy_action's inputs -> the actions of this tick and the next C - 1 ticks,
    C = cfg.action_chunk: (dxyz f32 [B,C,3], grip_logit f32 [B,C]), normalised units (with
    `policy.action_bins`, each axis's most likely bin centre)."""
    dxyz, grip = HiRT(cfg).apply({"params": {"policy": params["policy"]}}, frames, frame_mask, latent, method=HiRT.act)
    return (decode_bins(cfg.policy, dxyz) if cfg.policy.action_bins else dxyz), grip


def policy_logits(
    cfg: HiRTConfig, params: Params, frames: jax.Array, frame_mask: jax.Array, latent: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """policy_action's inputs -> the binned head's raw outputs (``policy.action_bins`` K > 0):
    (Δxyz bin logits f32 [B,C,3,K], grip_logit f32 [B,C], the bins' Δxyz values f32 [K] in
    normalised units). Training only; ValueError without bins."""
    if not cfg.policy.action_bins:
        raise ValueError("policy_logits: the policy regresses its action (set policy.action_bins=K)")
    logits, grip = HiRT(cfg).apply(
        {"params": {"policy": params["policy"]}}, frames, frame_mask, latent, method=HiRT.act
    )
    return logits, grip, bin_centres(cfg.policy)


def policy_action_aux(
    cfg: HiRTConfig, params: Params, frames: jax.Array, frame_mask: jax.Array, latent: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """policy_action plus the auxiliary target head (``policy.aux_target``): -> (dxyz f32 [B,3],
    grip_logit f32 [B], target f32 [B,3] in the trainer's normalised target units). Training
    only; ValueError when the config has no aux head."""
    dxyz, grip, aux = HiRT(cfg).apply(
        {"params": {"policy": params["policy"]}}, frames, frame_mask, latent, True, method=HiRT.act
    )
    return dxyz[:, 0], grip[:, 0], aux


def trainable_mask(cfg: HiRTConfig, params: Params) -> Params:
    """Same tree as params, bool leaves: True = trained.

    VLM variants with ``lora.freeze_base``: under "vlm" only ``lora_a``/``lora_b`` leaves and
    the HiRT-added ``map``/``latent_proj`` train; the whole policy trains. rt1's text encoder
    trains fully. Use with ``optax.multi_transform`` or ``optax.masked``.
    """
    flat = traverse_util.flatten_dict(params)

    def trainable(path):
        if path[0] != "vlm" or not cfg.uses_vlm or not cfg.lora.freeze_base:
            return True
        return path[-1] in LORA_LEAVES or path[1] in ("map", "latent_proj")

    return traverse_util.unflatten_dict({k: trainable(k) for k in flat})


def count_params(tree) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(tree)))
