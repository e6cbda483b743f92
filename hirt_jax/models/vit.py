"""EVA-CLIP-style pre-LN ViT, named like HF ``InstructBlipVisionModel``:

vision_model/embeddings/{patch_embedding, class_embedding, position_embedding}
vision_model/encoder/layers_{i}/{layer_norm1, self_attn/{qkv, q_bias, v_bias, projection},
                                 layer_norm2, mlp/{fc1, fc2}}
vision_model/post_layernorm
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from hirt_jax.models.config import LoRAConfig, ViTConfig
from hirt_jax.models.layers import Dtype, LoRADense, attention, gelu

# OpenAI-CLIP normalisation, as InstructBLIP's image processor.
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def preprocess_image(image, size: int):
    """uint8 [B, H, W, 3] -> f32 [B, size, size, 3], CLIP-normalised (bilinear resize if needed)."""
    x = image.astype(jnp.float32) / 255.0
    if x.shape[1] != size or x.shape[2] != size:
        x = jax.image.resize(x, (x.shape[0], size, size, 3), "bilinear")
    return (x - jnp.asarray(CLIP_MEAN)) / jnp.asarray(CLIP_STD)


class VisionEmbeddings(nn.Module):
    cfg: ViTConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        """x f32 [B, S, S, 3] -> [B, 1 + (S/p)^2, D]."""
        c = self.cfg
        p = c.patch_size
        x = nn.Conv(
            c.width,
            (p, p),
            (p, p),
            padding="VALID",
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            name="patch_embedding",
        )(x.astype(self.dtype))
        b = x.shape[0]
        x = x.reshape(b, -1, c.width)
        n = x.shape[1] + 1
        cls = self.param("class_embedding", nn.initializers.normal(0.02), (1, 1, c.width), self.param_dtype)
        pos = self.param("position_embedding", nn.initializers.normal(0.02), (1, n, c.width), self.param_dtype)
        x = jnp.concatenate([jnp.broadcast_to(cls.astype(self.dtype), (b, 1, c.width)), x], axis=1)
        return x + pos.astype(self.dtype)


class VisionAttention(nn.Module):
    cfg: ViTConfig
    lora: LoRAConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        """x [B, N, D] -> [B, N, D] (bidirectional)."""
        c, r = self.cfg, self.lora
        d, h = c.width, c.num_heads
        qkv = LoRADense(3 * d, False, r.rank, r.alpha, self.dtype, self.param_dtype, name="qkv")(x)
        q_bias = self.param("q_bias", nn.initializers.zeros, (d,), self.param_dtype)
        v_bias = self.param("v_bias", nn.initializers.zeros, (d,), self.param_dtype)
        qkv = qkv + jnp.concatenate([q_bias, jnp.zeros_like(q_bias), v_bias]).astype(self.dtype)
        b, n, _ = x.shape
        q, k, v = jnp.split(qkv.reshape(b, n, 3, h, d // h), 3, axis=2)
        o = attention(q[:, :, 0], k[:, :, 0], v[:, :, 0]).reshape(b, n, d)
        return LoRADense(d, True, r.rank, r.alpha, self.dtype, self.param_dtype, name="projection")(o)


class VisionMLP(nn.Module):
    cfg: ViTConfig
    lora: LoRAConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        c, r = self.cfg, self.lora
        x = LoRADense(c.mlp_dim, True, r.rank, r.alpha, self.dtype, self.param_dtype, name="fc1")(x)
        return LoRADense(c.width, True, r.rank, r.alpha, self.dtype, self.param_dtype, name="fc2")(gelu(x))


class VisionLayer(nn.Module):
    cfg: ViTConfig
    lora: LoRAConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        ln = lambda name: nn.LayerNorm(epsilon=self.cfg.layer_norm_eps, name=name, **kw)
        x = x + VisionAttention(self.cfg, self.lora, name="self_attn", **kw)(ln("layer_norm1")(x))
        x = x + VisionMLP(self.cfg, self.lora, name="mlp", **kw)(ln("layer_norm2")(x))
        return x


class VisionEncoder(nn.Module):
    cfg: ViTConfig
    lora: LoRAConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        for i in range(self.cfg.depth):
            x = VisionLayer(self.cfg, self.lora, self.dtype, self.param_dtype, name=f"layers_{i}")(x)
        return x


class VisionTransformer(nn.Module):
    """image uint8 [B, H, W, 3] -> tokens [B, 1 + N_patches, D_vit] (after post_layernorm)."""

    cfg: ViTConfig
    lora: LoRAConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, image):
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        x = preprocess_image(image, self.cfg.image_size)
        x = VisionEmbeddings(self.cfg, name="embeddings", **kw)(x)
        x = VisionEncoder(self.cfg, self.lora, name="encoder", **kw)(x)
        return nn.LayerNorm(epsilon=self.cfg.layer_norm_eps, name="post_layernorm", **kw)(x)
