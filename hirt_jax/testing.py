"""A toy model with the Models API of docs/ARCHITECTURE.md, for the pipeline's tests and
benchmarks: pure jnp, a few thousand parameters, compiled in seconds. `model_api("toy")`
(hirt_jax.train_config) names it, and `train.py --model-api toy` trains it.

    latent = vlm_latent(cfg, params, image, tokens)            # uint8 [B,H,W,3], int32 [B,L] -> f32 [B, latent_dim]
    latent = vlm_pool(cfg, params, *vlm_features(cfg, params, image, tokens))   # its frozen and trained stages
    dxyz, grip = policy_action(cfg, params, frames, mask, latent)
                                                               # uint8 [B,T,H,W,3], bool [B,T] -> f32 [B,3], [B]
    dxyz, grip = policy_chunk(cfg, params, frames, mask, latent)   # -> f32 [B,C,3], [B,C], C = action_chunk

Images are mean-pooled to 4 x 4 (any H, W divisible by 4); the instruction is a masked mean
of byte embeddings. The embedding table is the frozen "base VLM" (`trainable_mask`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class ToyConfig:
    """Config of the toy model: every field and property the pipeline reads from a model
    config (HiRTConfig has the same names)."""

    preset: str = "toy"
    variant: str = "hirt"
    context_len: int = 3
    async_sampling: bool = True
    latent_dim: int = 16
    hidden: int = 64
    max_text_len: int = 32
    compute_dtype: str = "float32"
    action_chunk: int = 1  # actions predicted per call (HiRTConfig.action_chunk)
    chunk_decay: float = 0.0
    policy_inputs = ("wrist",)  # the wrist camera only
    aux_target = False  # no auxiliary target head
    vlm_every_step = False  # the VLM runs every k-th step (as HiRT's, but vanilla-vla's)

    def __post_init__(self):
        for name in ("context_len", "latent_dim", "hidden", "max_text_len", "action_chunk"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}={v!r}: want an integer >= 1")
        if not (isinstance(self.chunk_decay, (int, float)) and 0 <= self.chunk_decay < float("inf")):
            raise ValueError(f"chunk_decay={self.chunk_decay!r}: want a finite number >= 0")
        if self.compute_dtype not in ("float32", "bfloat16", "float16"):
            raise ValueError(f"compute_dtype={self.compute_dtype!r}; choose float32, bfloat16 or float16")


def get_config(preset="toy", variant="hirt", **overrides):
    cfg = ToyConfig(
        variant=variant,
        async_sampling=variant != "hirt-as",
        context_len=1 if variant in ("hirt-ic", "vanilla-vla") else 3,
    )
    names = [f.name for f in dataclasses.fields(ToyConfig)]
    bad = [k for k in overrides if k not in names]
    if bad:
        raise ValueError(f"unknown config field {bad[0]!r}; valid: {names}")
    return dataclasses.replace(cfg, **overrides)


def init_params(cfg: ToyConfig, key):
    k = jax.random.split(key, 6)
    n = lambda kk, s, sc=0.3: sc * jax.random.normal(kk, s, jnp.float32)  # noqa: E731
    feat = 4 * 4 * 3
    return {
        "vlm": {
            "base": {"tok": n(k[0], (259, 8))},
            "head": {"w": n(k[1], (feat + 8, cfg.latent_dim)), "b": jnp.zeros(cfg.latent_dim)},
        },
        "policy": {
            "w1": n(k[2], (2 * feat + cfg.latent_dim, cfg.hidden)),
            "b1": jnp.zeros(cfg.hidden),
            "w2": n(k[3], (cfg.hidden, 4 * cfg.action_chunk), 0.1),
            "b2": jnp.zeros(4 * cfg.action_chunk),
        },
    }


def _pool(img):  # uint8 [..., H, W, 3] -> f32 [..., 48]
    x = img.astype(jnp.float32) / 255.0
    H, W = x.shape[-3], x.shape[-2]
    x = x.reshape(*x.shape[:-3], 4, H // 4, 4, W // 4, 3).mean((-4, -2))
    return x.reshape(*x.shape[:-3], 48)


def vlm_features(cfg, params, image, tokens):
    """The frozen stage: (h f32 [B, 1, 56], the pooled image and instruction; valid bool [B, 1])."""
    emb = jnp.take(params["vlm"]["base"]["tok"], tokens, axis=0)
    m = (tokens != 0)[..., None].astype(emb.dtype)
    txt = (emb * m).sum(1) / jnp.maximum(m.sum(1), 1)
    h = jnp.concatenate([_pool(image).astype(emb.dtype), txt], -1)[:, None]
    return h, jnp.ones(h.shape[:2], bool)


def vlm_pool(cfg, params, h, valid):
    """The trained stage: -> latent f32 [B, latent_dim]."""
    p = params["vlm"]["head"]
    return jnp.tanh(h[:, 0] @ p["w"] + p["b"])


def vlm_features_frozen(cfg) -> bool:
    return True  # the embedding table is always frozen


def vlm_latent(cfg, params, image, tokens):
    return vlm_pool(cfg, params, *vlm_features(cfg, params, image, tokens))


def policy_action(cfg, params, frames, frame_mask, latent):
    dxyz, grip = policy_chunk(cfg, params, frames, frame_mask, latent)
    return dxyz[:, 0], grip[:, 0]


def policy_chunk(cfg, params, frames, frame_mask, latent):
    p = params["policy"]
    f = _pool(frames).astype(p["w1"].dtype)  # [B, T, 48]
    m = frame_mask[..., None].astype(f.dtype)
    mean = (f * m).sum(1) / jnp.maximum(m.sum(1), 1)
    h = jax.nn.gelu(jnp.concatenate([f[:, -1], mean, latent.astype(f.dtype)], -1) @ p["w1"] + p["b1"])
    out = (h @ p["w2"] + p["b2"]).reshape(-1, cfg.action_chunk, 4)
    return out[..., :3], out[..., 3]


def trainable_mask(cfg, params):
    t = jax.tree_util.tree_map(lambda _: True, params)
    t["vlm"]["base"] = jax.tree_util.tree_map(lambda _: False, params["vlm"]["base"])
    return t
