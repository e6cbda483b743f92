"""VLM-latent: InstructBLIP-structured VLM + MAP pooling -> latent (paper Sec. 3.2.1).

Param tree (HF InstructBlipForConditionalGeneration naming, flax-style indices):
  vision_model/...  qformer/...  query_tokens [1, Q, W_qf]  language_projection/{kernel,bias}
  language_model/...   (HF: language_model.model.*)
  map/...  latent_proj/{kernel,bias}   (HiRT additions, always trainable)

Two instruction streams, as InstructBLIP: ``tokens`` (LM ids, LLaMA vocabulary) feed the
language model and ``qformer_tokens`` (BERT ids) the instruction-aware Q-Former; when
``qformer_tokens`` is None the same array feeds both (the byte-level default). Id 0 is padding
in both streams (masked as attention keys).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from hirt_jax.models.config import HiRTConfig
from hirt_jax.models.layers import MHA, gelu, key_mask, to_dtype
from hirt_jax.models.llm import LlamaModel
from hirt_jax.models.map_head import MAPHead
from hirt_jax.models.qformer import QFormer
from hirt_jax.models.vit import VisionTransformer


def resize_image_bicubic(image, size: int):
    """uint8 [B, H, W, 3] -> uint8 [B, size, size, 3], like InstructBLIP's image processor
    (PIL ``Image.resize(..., BICUBIC)``): Keys cubic (a = -0.5) with PIL-style antialiasing
    when shrinking, width pass then height pass, each rounded and clipped to uint8 as PIL's
    8-bit pipeline does. Agrees with PIL to within one grey level on almost every pixel for
    square and landscape inputs (not bit-exact; PIL's fixed-point weights and, for some
    shapes, its pass order differ). Identity when the image already has the size."""
    if image.shape[1] == size and image.shape[2] == size:
        return image
    x = image.astype(jnp.float32)
    for shape in ((x.shape[0], x.shape[1], size, 3), (x.shape[0], size, size, 3)):
        if x.shape != shape:
            x = jnp.clip(jnp.round(jax.image.resize(x, shape, "cubic", antialias=True)), 0, 255)
    return x.astype(jnp.uint8)


class VLMLatent(nn.Module):
    """(image uint8 [B, H, W, 3], tokens int32 [B, L], qformer_tokens int32 [B, Lq] | None)
    -> latent [B, latent_dim] (compute dtype).

    ``tokens`` are the LM ids; ``qformer_tokens`` the Q-Former ids (None: reuse ``tokens``).
    The image is resized bicubically to ``cfg.vit.image_size`` (InstructBLIP's processor).
    Two stages, callable apart: ``features`` (ViT -> Q-Former -> LM: the language model's
    hidden states, everything LoRA adapts) and ``pool`` (the HiRT-added MAP pooling and
    projection); ``__call__`` is ``pool(*features(...))``. With the base frozen and no LoRA
    the features are a fixed function of (image, instruction), so training may compute them
    once per recorded frame (`TrainConfig.vlm_cache`).
    """

    cfg: HiRTConfig

    def setup(self):
        c = self.cfg
        kw = dict(dtype=to_dtype(c.compute_dtype), param_dtype=to_dtype(c.param_dtype))
        self.vision_model = VisionTransformer(c.vit, c.lora, **kw)
        self.query_tokens = self.param(
            "query_tokens", nn.initializers.normal(0.02), (1, c.qformer.num_queries, c.qformer.width), kw["param_dtype"]
        )
        self.qformer = QFormer(c.qformer, c.lora, **kw)
        self.language_projection = nn.Dense(c.lm.width, **kw)
        self.language_model = LlamaModel(c.lm, c.lora, **kw)
        self.map = MAPHead(c.vlm_map.num_heads, c.vlm_map.mlp_dim, **kw)
        self.latent_proj = nn.Dense(c.latent_dim, **kw)

    def features(self, image, tokens, qformer_tokens=None):
        """-> (h [B, Q + L, W_lm] compute dtype: the LM's hidden states over the Q-Former's
        Q query outputs and the L instruction tokens; valid bool [B, Q + L], False at pads)."""
        c = self.cfg
        qformer_tokens = tokens if qformer_tokens is None else qformer_tokens
        if qformer_tokens.shape[0] != tokens.shape[0]:
            raise ValueError(f"qformer_tokens batch {qformer_tokens.shape[0]} != tokens batch {tokens.shape[0]}")
        image = resize_image_bicubic(image, c.vit.image_size)
        img = self.vision_model(image)  # [B, N, D_vit]
        q = jnp.broadcast_to(self.query_tokens, (image.shape[0],) + self.query_tokens.shape[1:])
        qo = self.qformer(img, qformer_tokens, q)  # [B, Q, W_qf]
        return self.language_model(self.language_projection(qo), tokens)  # [B, Q+L, W_lm], [B, Q+L]

    def pool(self, h, valid):
        """features' (h, valid) -> latent [B, latent_dim] (compute dtype)."""
        return self.latent_proj(self.map(h, valid))

    def __call__(self, image, tokens, qformer_tokens=None):
        return self.pool(*self.features(image, tokens, qformer_tokens))


class TextEncoder(nn.Module):
    """rt1: (image ignored, tokens int32 [B, L], qformer_tokens ignored) -> instruction embedding [B, latent_dim].

    Embedding + learned positions + pre-LN bidirectional transformer (pad-masked) + MAP.
    """

    cfg: HiRTConfig

    @nn.compact
    def __call__(self, image, tokens, qformer_tokens=None):
        del image, qformer_tokens  # one text stream: the LM ids
        c, t = self.cfg, self.cfg.text_encoder
        kw = dict(dtype=to_dtype(c.compute_dtype), param_dtype=to_dtype(c.param_dtype))
        L = tokens.shape[1]
        x = nn.Embed(c.lm.vocab_size, t.width, name="embed_tokens", **kw)(tokens)
        if L > c.max_text_len:
            raise ValueError(f"rt1 text encoder: {L} tokens > max_text_len {c.max_text_len}")
        pos = self.param(
            "position_embedding", nn.initializers.normal(0.02), (c.max_text_len, t.width), kw["param_dtype"]
        )
        x = (x + pos[:L][None].astype(x.dtype)).astype(kw["dtype"])
        valid = tokens != 0
        for i in range(t.depth):
            h = nn.LayerNorm(name=f"layers_{i}_ln1", **kw)(x)
            x = x + MHA(t.width, t.num_heads, name=f"layers_{i}_attn", **kw)(h, h, key_mask(valid))
            h = nn.LayerNorm(name=f"layers_{i}_ln2", **kw)(x)
            h = nn.Dense(t.width, name=f"layers_{i}_fc2", **kw)(
                gelu(nn.Dense(t.mlp_dim, name=f"layers_{i}_fc1", **kw)(h))
            )
            x = x + h
        x = nn.LayerNorm(name="norm", **kw)(x)
        pooled = MAPHead(t.num_heads, t.mlp_dim, name="map", **kw)(x, valid)
        return nn.Dense(c.latent_dim, name="latent_proj", **kw)(pooled)
