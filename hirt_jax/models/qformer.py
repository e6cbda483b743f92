"""BERT-style (post-LN) Q-Former, named like HF ``InstructBlipQFormerModel``:

qformer/embeddings/{word_embeddings, position_embeddings, layernorm}
qformer/encoder/layer_{i}/attention/{attention/{query,key,value}, output/{dense, LayerNorm}}
qformer/encoder/layer_{i}/crossattention/...      (only when i % cross_attention_frequency == 0)
qformer/encoder/layer_{i}/{intermediate_query/dense, output_query/{dense, LayerNorm}}  (query tokens)
qformer/encoder/layer_{i}/{intermediate/dense, output/{dense, LayerNorm}}              (text tokens)
``query_tokens`` lives one level up, in the VLM (as in HF).
"""

from __future__ import annotations

import jax.numpy as jnp
import flax.linen as nn

from hirt_jax.models.config import LoRAConfig, QFormerConfig
from hirt_jax.models.layers import MHA, Dtype, LoRADense, gelu, key_mask


class BertAttention(nn.Module):
    """Post-LN BERT attention block: LN(x + dense(MHA(x, kv)))."""

    cfg: QFormerConfig
    lora: LoRAConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x, kv, mask=None):
        c, r = self.cfg, self.lora
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        a = MHA(
            c.width,
            c.num_heads,
            names=("query", "key", "value", "-"),
            out_proj=False,
            lora_rank=r.rank,
            lora_alpha=r.alpha,
            name="attention",
            **kw,
        )(x, kv, mask)
        return BertOutput(c, r, name="output", **kw)(a, x)


class BertOutput(nn.Module):
    """LN(residual + dense(h)) -> [B, N, width]."""

    cfg: QFormerConfig
    lora: LoRAConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, h, residual):
        y = LoRADense(
            self.cfg.width, True, self.lora.rank, self.lora.alpha, self.dtype, self.param_dtype, name="dense"
        )(h)
        return nn.LayerNorm(
            epsilon=self.cfg.layer_norm_eps, dtype=self.dtype, param_dtype=self.param_dtype, name="LayerNorm"
        )(y + residual)


class BertIntermediate(nn.Module):
    cfg: QFormerConfig
    lora: LoRAConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        return gelu(
            LoRADense(
                self.cfg.mlp_dim, True, self.lora.rank, self.lora.alpha, self.dtype, self.param_dtype, name="dense"
            )(x)
        )


class QFormerLayer(nn.Module):
    cfg: QFormerConfig
    lora: LoRAConfig
    has_cross_attention: bool
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x, self_mask, image_tokens, num_queries: int):
        """x [B, Q+L, W]; self_mask [B,1,1,Q+L]; image_tokens [B, N, D_vit] -> [B, Q+L, W]."""
        c, r = self.cfg, self.lora
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        x = BertAttention(c, r, name="attention", **kw)(x, x, self_mask)
        q, t = x[:, :num_queries], x[:, num_queries:]
        if self.has_cross_attention:
            q = BertAttention(c, r, name="crossattention", **kw)(q, image_tokens)
        q = BertOutput(c, r, name="output_query", **kw)(BertIntermediate(c, r, name="intermediate_query", **kw)(q), q)
        if t.shape[1] == 0:
            return q
        t = BertOutput(c, r, name="output", **kw)(BertIntermediate(c, r, name="intermediate", **kw)(t), t)
        return jnp.concatenate([q, t], axis=1)


class QFormerEncoder(nn.Module):
    cfg: QFormerConfig
    lora: LoRAConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x, self_mask, image_tokens, num_queries):
        for i in range(self.cfg.num_layers):
            x = QFormerLayer(
                self.cfg,
                self.lora,
                i % self.cfg.cross_attention_frequency == 0,
                self.dtype,
                self.param_dtype,
                name=f"layer_{i}",
            )(x, self_mask, image_tokens, num_queries)
        return x


class QFormerEmbeddings(nn.Module):
    cfg: QFormerConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, tokens, query_embeds):
        """tokens int32 [B, L], query_embeds [B, Q, W] -> LN([queries, word + pos]) [B, Q+L, W]."""
        c = self.cfg
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        L = tokens.shape[1]
        if L > c.max_position:
            raise ValueError(f"Q-Former: {L} text tokens > max_position {c.max_position}")
        w = nn.Embed(c.vocab_size, c.width, name="word_embeddings", **kw)(tokens)
        p = nn.Embed(c.max_position, c.width, name="position_embeddings", **kw)(jnp.arange(L))[None]
        x = jnp.concatenate([query_embeds.astype(self.dtype), (w + p).astype(self.dtype)], axis=1)
        return nn.LayerNorm(epsilon=c.layer_norm_eps, name="layernorm", **kw)(x)


class QFormer(nn.Module):
    """(image_tokens [B, N, D_vit], tokens int32 [B, L], query_embeds [B, Q, W]) -> [B, Q, W].

    Queries and instruction tokens attend jointly (text padding masked); queries alone
    cross-attend to the image every ``cross_attention_frequency`` layers.
    """

    cfg: QFormerConfig
    lora: LoRAConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, image_tokens, tokens, query_embeds):
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        b, nq = query_embeds.shape[0], query_embeds.shape[1]
        x = QFormerEmbeddings(self.cfg, name="embeddings", **kw)(tokens, query_embeds)
        mask = jnp.concatenate([jnp.ones((b, nq), bool), tokens != 0], axis=1)
        x = QFormerEncoder(self.cfg, self.lora, name="encoder", **kw)(
            x, key_mask(mask), image_tokens.astype(self.dtype), nq
        )
        return x[:, :nq]
