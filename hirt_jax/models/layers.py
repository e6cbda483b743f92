"""Shared building blocks: LoRA dense layers, masked attention, RMSNorm, rotary embeddings.

All modules keep params in ``param_dtype`` (f32) and compute in ``dtype`` (e.g. bf16).
LoRA params live in separate leaves ``lora_a [in, r]`` / ``lora_b [r, out]`` next to the
base ``kernel [in, out]`` / ``bias [out]``, so base weights map 1:1 from a checkpoint and
the freeze mask is a name test. ``lora_b`` is zero-initialised: at init y = x W + b.
"""

from __future__ import annotations

from typing import Any, Optional

import jax
import jax.numpy as jnp
import flax.linen as nn

Dtype = Any
LORA_LEAVES = ("lora_a", "lora_b")
_NEG = -1e9


def to_dtype(name: str) -> Dtype:
    return {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}[name]


_lora_a_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")  # ~ kaiming_uniform(a=sqrt(5))


class LoRADense(nn.Module):
    """Dense ``x [..., in] -> [..., features]`` with an optional rank-r LoRA update.

    y = x @ kernel + bias + (alpha / r) * (x @ lora_a) @ lora_b.
    """

    features: int
    use_bias: bool = True
    lora_rank: int = 0
    lora_alpha: float = 1.0
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    kernel_init: Any = nn.initializers.lecun_normal()

    @nn.compact
    def __call__(self, x):
        d_in = x.shape[-1]
        kernel = self.param("kernel", self.kernel_init, (d_in, self.features), self.param_dtype)
        x = x.astype(self.dtype)
        y = jnp.dot(x, kernel.astype(self.dtype))
        if self.use_bias:
            bias = self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype)
            y = y + bias.astype(self.dtype)
        if self.lora_rank > 0:
            a = self.param("lora_a", _lora_a_init, (d_in, self.lora_rank), self.param_dtype)
            b = self.param("lora_b", nn.initializers.zeros, (self.lora_rank, self.features), self.param_dtype)
            scale = self.lora_alpha / self.lora_rank
            y = y + scale * jnp.dot(jnp.dot(x, a.astype(self.dtype)), b.astype(self.dtype))
        return y


class RMSNorm(nn.Module):
    """LLaMA RMSNorm over the last axis (stats in f32). Param ``scale [D]`` (HF ``weight``)."""

    eps: float = 1e-6
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],), self.param_dtype)
        xf = x.astype(jnp.float32)
        xf = xf * jax.lax.rsqrt(jnp.mean(jnp.square(xf), axis=-1, keepdims=True) + self.eps)
        return xf.astype(self.dtype) * scale.astype(self.dtype)


def attention(q, k, v, mask: Optional[jax.Array] = None):
    """Scaled dot-product attention.

    q [B, Q, H, Dh], k/v [B, K, H, Dh], mask bool broadcastable to [B, H, Q, K] (True = attend).
    Softmax in f32. Returns [B, Q, H, Dh] in q's dtype. Fully masked rows give a uniform
    average (no NaN).
    """
    dh = q.shape[-1]
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32) / jnp.sqrt(float(dh))
    if mask is not None:
        logits = jnp.where(mask, logits, _NEG)
    w = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("bhqk,bkhd->bqhd", w, v)


def key_mask(mask_bk: jax.Array) -> jax.Array:
    """Key padding mask bool [B, K] -> [B, 1, 1, K]."""
    return mask_bk[:, None, None, :]


def causal_mask(n: int) -> jax.Array:
    """bool [1, 1, N, N], lower triangular."""
    return jnp.tril(jnp.ones((n, n), bool))[None, None]


def rotary(x, positions, theta: float = 10000.0):
    """HF-LLaMA rotary embedding (rotate_half convention). x [B, N, H, Dh], positions [N]."""
    dh = x.shape[-1]
    inv = 1.0 / (theta ** (jnp.arange(0, dh, 2, dtype=jnp.float32) / dh))
    ang = positions.astype(jnp.float32)[:, None] * inv[None, :]  # [N, Dh/2]
    emb = jnp.concatenate([ang, ang], axis=-1)  # [N, Dh]
    cos, sin = jnp.cos(emb)[None, :, None, :], jnp.sin(emb)[None, :, None, :]
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    rot = jnp.concatenate([-x2, x1], axis=-1)
    return (x.astype(jnp.float32) * cos + rot * sin).astype(x.dtype)


class MHA(nn.Module):
    """Multi-head attention with separate (LoRA) q/k/v/out projections.

    x_q [B, Q, Dq], x_kv [B, K, Dkv] -> [B, Q, width]. Names q/k/v/o are set by the caller
    via ``names`` so that each model mirrors its checkpoint's naming.
    """

    width: int
    num_heads: int
    names: tuple[str, str, str, str] = ("query", "key", "value", "out")
    use_bias: bool = True
    out_proj: bool = True
    lora_rank: int = 0
    lora_alpha: float = 1.0
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x_q, x_kv, mask=None, rope_positions=None, rope_theta=10000.0):
        dense = lambda name: LoRADense(
            self.width, self.use_bias, self.lora_rank, self.lora_alpha, self.dtype, self.param_dtype, name=name
        )
        h, dh = self.num_heads, self.width // self.num_heads
        q = dense(self.names[0])(x_q).reshape(*x_q.shape[:2], h, dh)
        k = dense(self.names[1])(x_kv).reshape(*x_kv.shape[:2], h, dh)
        v = dense(self.names[2])(x_kv).reshape(*x_kv.shape[:2], h, dh)
        if rope_positions is not None:
            q = rotary(q, rope_positions, rope_theta)
            k = rotary(k, rope_positions, rope_theta)
        o = attention(q, k, v, mask).reshape(*x_q.shape[:2], self.width)
        if self.out_proj:
            o = dense(self.names[3])(o)
        return o


def gelu(x):
    return nn.gelu(x, approximate=False)
