"""Fast latent-conditioned policy (paper Sec. 3.2.2) and the vanilla-VLA action head.

FastPolicy: wrist frames [B, T, H, W, 3V] -> FiLM-EfficientNet per frame (and view) ->
tokens (the feature map's cells, or its spatial-softmax keypoints with `policy.keypoints`)
+ temporal/spatial(/view) position embeddings -> transformer layers (self-attn over
valid frames' tokens, + cross-attn to W_h z for hirt/hirt-ic/hirt-as) -> MAP head whose
probe (+ W_q z with `policy.latent_query`) attends to [prefix W_p z (hirt/ic/as only),
visual tokens] -> MLP -> (dxyz, grip_logit) for each of the next `policy.action_chunk` ticks.

Outputs are *unbounded linear* in normalised action units: training targets are
normalised by train_lib's dataset statistics (roughly zero-mean unit-variance), so a tanh
bound would either clip valid targets or be arbitrary; the env clips the de-normalised
action to max_delta anyway.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from hirt_jax.models.config import HiRTConfig
from hirt_jax.models.film_cnn import FiLMEfficientNet, PointwiseConv
from hirt_jax.models.layers import MHA, gelu, key_mask, to_dtype
from hirt_jax.models.map_head import MAPHead


class PolicyLayer(nn.Module):
    """Pre-LN transformer layer: x [B, N, D], mask [B, N], cond [B, M, D] or None -> [B, N, D]."""

    num_heads: int
    mlp_dim: int
    dtype: object = jnp.float32
    param_dtype: object = jnp.float32

    @nn.compact
    def __call__(self, x, mask, cond=None):
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        d = x.shape[-1]
        h = nn.LayerNorm(name="ln_self", **kw)(x)
        x = x + MHA(d, self.num_heads, name="self_attn", **kw)(h, h, key_mask(mask))
        if cond is not None:
            h = nn.LayerNorm(name="ln_cross", **kw)(x)
            x = x + MHA(d, self.num_heads, name="cross_attn", **kw)(h, cond)
        h = nn.LayerNorm(name="ln_mlp", **kw)(x)
        h = nn.Dense(d, name="fc2", **kw)(gelu(nn.Dense(self.mlp_dim, name="fc1", **kw)(h)))
        return x + h


def _action_mlp(x, hidden, chunk, bins, kw):
    """-> (dxyz [B, C, 3], or its bin logits [B, C, 3, K] with K = bins > 0; grip logit [B, C])."""
    per = 3 * max(bins, 1) + 1  # 4 without bins: the regression head's parameter tree
    x = nn.LayerNorm(name="head_ln", **kw)(x)
    x = gelu(nn.Dense(hidden, name="head_fc1", **kw)(x))
    out = nn.Dense(per * chunk, name="head_out", **kw)(x).astype(jnp.float32).reshape(-1, chunk, per)
    dxyz = out[..., :3] if not bins else out[..., :-1].reshape(-1, chunk, 3, bins)
    return dxyz, out[..., -1]


def bin_centres(p) -> jax.Array:
    """The binned head's Δxyz values f32 [K] (normalised units) of a PolicyConfig with K bins."""
    return jnp.linspace(-p.action_bin_range, p.action_bin_range, p.action_bins, dtype=jnp.float32)


def decode_bins(p, logits: jax.Array) -> jax.Array:
    """Bin logits f32 [..., 3, K] -> Δxyz f32 [..., 3]: the most likely bin's centre per axis."""
    return bin_centres(p)[jnp.argmax(logits, axis=-1)]


def _heads(x, cfg, kw, with_aux):
    """The action chunk (dxyz [B, C, 3], or its bin logits [B, C, 3, K] with
    `policy.action_bins` K > 0; grip_logit [B, C]; C = `policy.action_chunk`, the next C
    ticks' actions) from the pooled feature x [B, D]; with `with_aux` also the auxiliary
    target prediction f32 [B, 3]. The aux head exists whenever the config asks for it, so init
    creates it; policy_action never evaluates it (XLA drops the unused output)."""
    out = _action_mlp(x, cfg.policy.head_hidden, cfg.policy.action_chunk, cfg.policy.action_bins, kw)
    if cfg.policy.aux_target:
        aux = nn.Dense(3, name="aux_target", **kw)(nn.LayerNorm(name="aux_ln", **kw)(x))
        if with_aux:
            return (*out, aux.astype(jnp.float32))
    elif with_aux:
        raise ValueError("policy has no auxiliary target head (set policy.aux_target=true)")
    return out


class SpatialSoftmax(nn.Module):
    """fmap [N, h, w, C] -> keypoints f32 [N, K, 2]: for each of K learned 1x1-conv channels,
    the (x, y) expectation in [-1, 1] of its softmax over the h*w cells (learned temperature)."""

    num_keypoints: int
    dtype: object = jnp.float32
    param_dtype: object = jnp.float32

    @nn.compact
    def __call__(self, fmap):
        n, h, w, _ = fmap.shape
        k = self.num_keypoints
        logits = PointwiseConv(k, name="conv", dtype=self.dtype, param_dtype=self.param_dtype)(fmap)
        log_temp = self.param("log_temperature", nn.initializers.zeros, (k,), jnp.float32)
        logits = logits.astype(jnp.float32).reshape(n, h * w, k) / jnp.exp(log_temp)
        attn = jax.nn.softmax(logits, axis=1)  # [N, h*w, K]
        ys, xs = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h), jnp.linspace(-1.0, 1.0, w), indexing="ij")
        grid = jnp.stack([xs.reshape(-1), ys.reshape(-1)], axis=-1)  # [h*w, 2]
        return jnp.einsum("nsk,sc->nkc", attn, grid)


class FastPolicy(nn.Module):
    """(frames uint8 [B, T, H, W, 3V], frame_mask bool [B, T], latent [B, Dz]) -> ([B, C, 3]
    (bin logits [B, C, 3, K] with `policy.action_bins`), [B, C]) f32, C = `policy.action_chunk`
    (+ the aux target prediction [B, 3] with `with_aux`)."""

    cfg: HiRTConfig

    @nn.compact
    def __call__(self, frames, frame_mask, latent, with_aux: bool = False):
        c, p = self.cfg, self.cfg.policy
        kw = dict(dtype=to_dtype(c.compute_dtype), param_dtype=to_dtype(c.param_dtype))
        b, t, hh, ww, ch = frames.shape
        v = c.num_views
        if ch != 3 * v:
            raise ValueError(f"policy: frames have {ch} channels, expected {3 * v} (use_front={p.use_front})")
        if t > p.context_len:
            raise ValueError(f"policy: {t} frames > context_len {p.context_len}")
        z = latent.astype(kw["dtype"])
        imgs = frames.reshape(b, t, hh, ww, v, 3).transpose(0, 1, 4, 2, 3, 5).reshape(b * t * v, hh, ww, 3)
        zr = jnp.repeat(z, t * v, axis=0)
        fmap = FiLMEfficientNet(p, name="cnn", **kw)(imgs, zr)  # [B*T*V, h, w, C]
        if p.keypoints:
            fmap = SpatialSoftmax(p.keypoints, name="keypoints", **kw)(fmap)[:, None].astype(kw["dtype"])
        s = fmap.shape[1] * fmap.shape[2]  # tokens per view: h*w cells, or K keypoints
        if s * v > p.max_spatial_tokens:
            raise ValueError(
                f"policy: {s * v} tokens per frame ({v} view(s) of {fmap.shape[1]}x{fmap.shape[2]} cells or "
                f"keypoints) > max_spatial_tokens {p.max_spatial_tokens}; set policy.max_spatial_tokens={s * v} "
                "or a coarser feature map"
            )
        d = p.token_dim
        x = nn.Dense(d, name="token_proj", **kw)(fmap.reshape(b, t, v * s, fmap.shape[-1]))  # [B, T, V*S, D]
        temb = self.param("temporal_embedding", nn.initializers.normal(0.02), (p.context_len, d), kw["param_dtype"])
        semb = self.param(
            "spatial_embedding", nn.initializers.normal(0.02), (p.max_spatial_tokens, d), kw["param_dtype"]
        )
        x = x + temb[:t][None, :, None].astype(x.dtype) + semb[: v * s][None, None].astype(x.dtype)
        x = x.reshape(b, t * v * s, d)
        mask = jnp.repeat(frame_mask.astype(bool), v * s, axis=1)  # [B, T*V*S]
        cond = nn.Dense(d, name="cond_proj", **kw)(z)[:, None] if c.use_cross_attn else None
        for i in range(p.num_layers):
            x = PolicyLayer(p.num_heads, p.mlp_dim, name=f"layers_{i}", **kw)(x, mask, cond)
        if p.num_layers:
            x = nn.LayerNorm(name="encoder_norm", **kw)(x)
        if c.use_prefix:
            prefix = nn.Dense(d, name="prefix_proj", **kw)(z)[:, None]
            x = jnp.concatenate([prefix, x], axis=1)
            mask = jnp.concatenate([jnp.ones((b, 1), bool), mask], axis=1)
        query = nn.Dense(d, name="query_proj", **kw)(z) if p.latent_query and c.use_prefix else None
        pooled = MAPHead(p.map_heads, p.map_mlp_dim, name="map", **kw)(x, mask, query)  # [B, D]
        return _heads(pooled, c, kw, with_aux)


class LatentActionHead(nn.Module):
    """vanilla-vla: (frames, frame_mask ignored; latent [B, Dz]) -> FastPolicy's outputs."""

    cfg: HiRTConfig

    @nn.compact
    def __call__(self, frames, frame_mask, latent, with_aux: bool = False):
        del frames, frame_mask
        c = self.cfg
        kw = dict(dtype=to_dtype(c.compute_dtype), param_dtype=to_dtype(c.param_dtype))
        return _heads(latent.astype(kw["dtype"]), c, kw, with_aux)
