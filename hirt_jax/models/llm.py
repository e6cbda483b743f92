"""LLaMA/Vicuna-style pre-norm causal decoder, named like HF ``LlamaModel``:

language_model/embed_tokens
language_model/layers_{i}/{input_layernorm, self_attn/{q_proj,k_proj,v_proj,o_proj},
                           post_attention_layernorm, mlp/{gate_proj, up_proj, down_proj}}
language_model/norm
(RMSNorm, rotary position embeddings, SwiGLU, no biases; lm_head is not built: HiRT reads
the last hidden states, paper eqs. 1-3.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from hirt_jax.models.config import LMConfig, LoRAConfig
from hirt_jax.models.layers import MHA, Dtype, LoRADense, RMSNorm, causal_mask, key_mask


class LlamaMLP(nn.Module):
    cfg: LMConfig
    lora: LoRAConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        c, r = self.cfg, self.lora
        d = lambda f, n: LoRADense(f, False, r.rank, r.alpha, self.dtype, self.param_dtype, name=n)
        return d(c.width, "down_proj")(jax.nn.silu(d(c.mlp_dim, "gate_proj")(x)) * d(c.mlp_dim, "up_proj")(x))


class LlamaLayer(nn.Module):
    cfg: LMConfig
    lora: LoRAConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x, mask, positions):
        c, r = self.cfg, self.lora
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        h = RMSNorm(c.rms_eps, name="input_layernorm", **kw)(x)
        h = MHA(
            c.width,
            c.num_heads,
            names=("q_proj", "k_proj", "v_proj", "o_proj"),
            use_bias=False,
            lora_rank=r.rank,
            lora_alpha=r.alpha,
            name="self_attn",
            **kw,
        )(h, h, mask, rope_positions=positions, rope_theta=c.rope_theta)
        x = x + h
        return x + LlamaMLP(c, r, name="mlp", **kw)(RMSNorm(c.rms_eps, name="post_attention_layernorm", **kw)(x))


class LlamaModel(nn.Module):
    """(prefix_embeds [B, P, W], tokens int32 [B, L]) -> last hidden states [B, P+L, W], mask [B, P+L].

    Causal attention over [prefix, tokens]; text padding (token 0) is masked as keys.
    """

    cfg: LMConfig
    lora: LoRAConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, prefix_embeds, tokens):
        c = self.cfg
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        emb = nn.Embed(c.vocab_size, c.width, name="embed_tokens", **kw)(tokens)
        x = jnp.concatenate([prefix_embeds.astype(self.dtype), emb.astype(self.dtype)], axis=1)
        b, n, _ = x.shape
        valid = jnp.concatenate([jnp.ones((b, prefix_embeds.shape[1]), bool), tokens != 0], axis=1)
        mask = causal_mask(n) & key_mask(valid)
        positions = jnp.arange(n)
        for i in range(c.depth):
            x = LlamaLayer(c, self.lora, name=f"layers_{i}", **kw)(x, mask, positions)
        return RMSNorm(c.rms_eps, name="norm", **kw)(x), valid
