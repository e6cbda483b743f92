"""FiLM-conditioned EfficientNet-style CNN (BC-Z / RT-1 style), GroupNorm, no batch stats.

Every MBConv block (and with `stem_film` the stem) is followed by FiLM:
H <- (1 + gamma(z)) * H + beta(z), with gamma/beta zero-initialised Dense layers of the
conditioning vector z, so FiLM is the identity at init.

The depthwise convolutions run as k*k shifted multiply-adds on the CPU, where XLA's grouped
convolution is 10-40x slower than that at these sizes (bench/depthwise_conv.py), and as
grouped convolutions elsewhere; both have the same parameter and give the same values.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import flax.linen as nn

from hirt_jax.models.config import PolicyConfig
from hirt_jax.models.layers import Dtype

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _gn(c: int, groups: int, name: str, kw) -> nn.GroupNorm:
    return nn.GroupNorm(num_groups=math.gcd(groups, c), name=name, **kw)


class FiLM(nn.Module):
    """(h [B, H, W, C], z [B, Dz]) -> (1 + gamma(z)) * h + beta(z)."""

    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, h, z):
        c = h.shape[-1]
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype, kernel_init=nn.initializers.zeros)
        g = nn.Dense(c, name="gamma", **kw)(z)[:, None, None, :]
        b = nn.Dense(c, name="beta", **kw)(z)[:, None, None, :]
        return (1.0 + g) * h + b


def depthwise_shifted(x, kernel, stride: int):
    """x [N, H, W, C], kernel [k, k, 1, C] -> [N, ceil(H/stride), ceil(W/stride), C]: the
    depthwise convolution with "SAME" padding as a sum of k*k strided slices times a tap."""
    kh, kw = kernel.shape[:2]
    n, h, w, c = x.shape
    oh, ow = -(-h // stride), -(-w // stride)
    ph, pw = max((oh - 1) * stride + kh - h, 0), max((ow - 1) * stride + kw - w, 0)
    xp = jnp.pad(x, ((0, 0), (ph // 2, ph - ph // 2), (pw // 2, pw - pw // 2), (0, 0)))
    out = jnp.zeros((n, oh, ow, c), x.dtype)
    for a in range(kh):
        for b in range(kw):
            end = (n, a + (oh - 1) * stride + 1, b + (ow - 1) * stride + 1, c)
            out = out + jax.lax.slice(xp, (0, a, b, 0), end, (1, stride, stride, 1)) * kernel[a, b, 0]
    return out


def depthwise_grouped(x, kernel, stride: int):
    """The same convolution as `depthwise_shifted`, as XLA's grouped convolution."""
    dn = ("NHWC", "HWIO", "NHWC")
    return jax.lax.conv_general_dilated(
        x, kernel, (stride, stride), "SAME", dimension_numbers=dn, feature_group_count=x.shape[-1]
    )


class DepthwiseConv(nn.Module):
    """x [N, H, W, C] -> [N, ceil(H/stride), ceil(W/stride), C], no bias. Its parameter
    (`kernel` [k, k, 1, C], LeCun-normal) is the one nn.Conv(C, feature_group_count=C) has.
    impl: 'auto' (shifted on the CPU, grouped elsewhere), 'shifted' or 'grouped'."""

    kernel_size: int
    stride: int
    impl: str = "auto"
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        k, c = self.kernel_size, x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, 1, c), self.param_dtype)
        x, kernel = x.astype(self.dtype), kernel.astype(self.dtype)
        impl = self.impl if self.impl != "auto" else ("shifted" if jax.default_backend() == "cpu" else "grouped")
        if impl not in ("shifted", "grouped"):
            raise ValueError(f"DepthwiseConv impl={self.impl!r}; choose auto, shifted or grouped")
        return (depthwise_shifted if impl == "shifted" else depthwise_grouped)(x, kernel, self.stride)


class MBConv(nn.Module):
    """x [B, H, W, Cin] -> [B, H/stride, W/stride, Cout]: expand 1x1, depthwise kxk, SE, project 1x1."""

    expand: int
    kernel: int
    stride: int
    out_channels: int
    se_ratio: float
    gn_groups: int
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        cin = x.shape[-1]
        ce = cin * self.expand
        h = x
        if self.expand != 1:
            h = nn.Conv(ce, (1, 1), use_bias=False, name="expand_conv", **kw)(h)
            h = nn.swish(_gn(ce, self.gn_groups, "expand_gn", kw)(h))
        h = DepthwiseConv(self.kernel, self.stride, name="dw_conv", **kw)(h)
        h = nn.swish(_gn(ce, self.gn_groups, "dw_gn", kw)(h))
        if self.se_ratio > 0:
            s = jnp.mean(h, axis=(1, 2), keepdims=True)
            s = nn.swish(nn.Conv(max(1, int(cin * self.se_ratio)), (1, 1), name="se_reduce", **kw)(s))
            s = jax.nn.sigmoid(nn.Conv(ce, (1, 1), name="se_expand", **kw)(s))
            h = h * s
        h = nn.Conv(self.out_channels, (1, 1), use_bias=False, name="project_conv", **kw)(h)
        h = _gn(self.out_channels, self.gn_groups, "project_gn", kw)(h)
        if self.stride == 1 and cin == self.out_channels:
            h = h + x
        return h


class FiLMEfficientNet(nn.Module):
    """(images uint8 [N, H, W, 3], z [N, Dz]) -> feature map [N, H/s, W/s, C_out]

    s = stem_stride * prod(stage strides); C_out = head_channels (or the last stage's width if 0).
    """

    cfg: PolicyConfig
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, images, z):
        c = self.cfg
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        x = images.astype(jnp.float32) / 255.0
        x = ((x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)).astype(self.dtype)
        s = (c.stem_stride, c.stem_stride)
        x = nn.Conv(c.stem_channels, (3, 3), s, padding="SAME", use_bias=False, name="stem_conv", **kw)(x)
        x = nn.swish(_gn(c.stem_channels, c.gn_groups, "stem_gn", kw)(x))
        z = z.astype(self.dtype)
        if c.stem_film:
            x = FiLM(name="film_stem", **kw)(x, z)
        i = 0
        for e, k, s, co, r in c.stages:
            for j in range(r):
                x = MBConv(e, k, s if j == 0 else 1, co, c.se_ratio, c.gn_groups, name=f"block_{i}", **kw)(x)
                x = FiLM(name=f"film_{i}", **kw)(x, z)
                i += 1
        if c.head_channels:
            x = nn.Conv(c.head_channels, (1, 1), use_bias=False, name="head_conv", **kw)(x)
            x = nn.swish(_gn(c.head_channels, c.gn_groups, "head_gn", kw)(x))
        return x
