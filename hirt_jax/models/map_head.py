"""MAP: multi-head attention pooling (Lee et al. 2019; big_vision style), used by both the
VLM (pooling the LM's last hidden states into the latent) and the fast policy (action head).
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import flax.linen as nn

from hirt_jax.models.layers import MHA, Dtype, gelu, key_mask


class MAPHead(nn.Module):
    """x [B, N, D], mask bool [B, N] (True = valid), query [B, D] or None -> [B, D]
    (num_probes=1) or [B, P, D].

    out = a + MLP(LN(a)), a = MHA(probe + query, x, mask): `query` (e.g. a projection of a
    conditioning vector) is added to every probe. Masked tokens cannot change the output.
    """

    num_heads: int
    mlp_dim: int
    num_probes: int = 1
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x, mask: Optional[jax.Array] = None, query: Optional[jax.Array] = None):
        b, _, d = x.shape
        probe = self.param("probe", nn.initializers.xavier_uniform(), (1, self.num_probes, d), self.param_dtype)
        probe = jnp.broadcast_to(probe.astype(self.dtype), (b, self.num_probes, d))
        if query is not None:
            probe = probe + query.astype(self.dtype)[:, None]
        m = None if mask is None else key_mask(mask.astype(bool))
        a = MHA(d, self.num_heads, dtype=self.dtype, param_dtype=self.param_dtype, name="attn")(
            probe, x.astype(self.dtype), m
        )
        y = nn.LayerNorm(dtype=self.dtype, param_dtype=self.param_dtype, name="layernorm")(a)
        y = nn.Dense(self.mlp_dim, dtype=self.dtype, param_dtype=self.param_dtype, name="mlp_fc1")(y)
        y = nn.Dense(d, dtype=self.dtype, param_dtype=self.param_dtype, name="mlp_fc2")(gelu(y))
        out = a + y
        return out[:, 0] if self.num_probes == 1 else out
