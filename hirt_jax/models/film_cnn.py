"""FiLM-conditioned EfficientNet-style CNN (BC-Z / RT-1 style), GroupNorm, no batch stats.

Every MBConv block (and with `stem_film` the stem) is followed by FiLM:
H <- (1 + gamma(z)) * H + beta(z), with gamma/beta zero-initialised Dense layers of the
conditioning vector z, so FiLM is the identity at init.

The depthwise convolutions run as k*k shifted multiply-adds on the CPU, where XLA's grouped
convolution is 10-40x slower than that at these sizes (bench/depthwise_conv.py), and as
grouped convolutions elsewhere; both have the same parameter and give the same values. The
1x1 convolutions are matrix products (`PointwiseConv`) and the GroupNorm sums each channel
before its group (`GroupNorm`): the same parameters and values as nn.Conv / nn.GroupNorm, and
the `cpu` recipe's train step a fifth faster on XLA:CPU (bench/train_throughput.py).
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


class GroupNorm(nn.Module):
    """x [N, ..., C] -> x normalised over (the inner axes, the channels of each of
    `num_groups` groups), then scaled and shifted per channel. Parameters (`scale` [C] ones,
    `bias` [C] zeros) and values are nn.GroupNorm's (its fast variance, float32 statistics).
    The statistics sum each channel over the inner axes first and the groups after: XLA:CPU
    runs that several times faster than nn.GroupNorm's one reduction over (H, W, group)."""

    num_groups: int
    epsilon: float = 1e-6
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        n, c, g = x.shape[0], x.shape[-1], self.num_groups
        if c % g:
            raise ValueError(f"GroupNorm: {g} groups do not divide {c} channels")
        scale = self.param("scale", nn.initializers.ones, (c,), self.param_dtype).astype(jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), self.param_dtype).astype(jnp.float32)
        xf = x.astype(jnp.float32)
        inner = tuple(range(1, x.ndim - 1))
        count = math.prod(x.shape[1:-1]) * (c // g)

        def group_mean(v):  # [N, ..., C] -> [N, C]: the mean of each channel's group
            m = jnp.sum(jnp.sum(v, inner).reshape(n, g, c // g), -1) / count
            return jnp.repeat(m, c // g, axis=-1)

        mean = group_mean(xf)
        var = jnp.maximum(group_mean(xf * xf) - mean * mean, 0.0)
        mul = jax.lax.rsqrt(var + self.epsilon) * scale
        shape = (n,) + (1,) * len(inner) + (c,)
        return (xf * mul.reshape(shape) + (bias - mean * mul).reshape(shape)).astype(self.dtype)


def _gn(c: int, groups: int, name: str, kw) -> GroupNorm:
    return GroupNorm(num_groups=math.gcd(groups, c), name=name, **kw)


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


class PointwiseConv(nn.Module):
    """x [..., Cin] -> [..., features]: a 1x1 convolution as one matrix product over the
    channel axis. Its parameters (`kernel` [1, 1, Cin, features], LeCun-normal; `bias`
    [features], zeros) and values are nn.Conv(features, (1, 1))'s; XLA:CPU computes the
    convolution's kernel gradient as a convolution over the whole image, several times slower
    than this product's (the `cpu` recipe's train step: bench/train_throughput.py)."""

    features: int
    use_bias: bool = True
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        shape = (1, 1, x.shape[-1], self.features)
        kernel = self.param("kernel", nn.initializers.lecun_normal(), shape, self.param_dtype)
        y = jnp.dot(x.astype(self.dtype), kernel[0, 0].astype(self.dtype))
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype).astype(self.dtype)
        return y


class MBConv(nn.Module):
    """x [B, H, W, Cin] -> [B, H/stride, W/stride, Cout]: expand 1x1, depthwise kxk, SE, project 1x1."""

    expand: int
    kernel: int
    stride: int
    out_channels: int
    se_ratio: float
    gn_groups: int
    depthwise: str = "auto"  # DepthwiseConv's impl
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        cin = x.shape[-1]
        ce = cin * self.expand
        h = x
        if self.expand != 1:
            h = PointwiseConv(ce, use_bias=False, name="expand_conv", **kw)(h)
            h = nn.swish(_gn(ce, self.gn_groups, "expand_gn", kw)(h))
        h = DepthwiseConv(self.kernel, self.stride, self.depthwise, name="dw_conv", **kw)(h)
        h = nn.swish(_gn(ce, self.gn_groups, "dw_gn", kw)(h))
        if self.se_ratio > 0:
            s = jnp.mean(h, axis=(1, 2), keepdims=True)
            s = nn.swish(PointwiseConv(max(1, int(cin * self.se_ratio)), name="se_reduce", **kw)(s))
            s = jax.nn.sigmoid(PointwiseConv(ce, name="se_expand", **kw)(s))
            h = h * s
        h = PointwiseConv(self.out_channels, use_bias=False, name="project_conv", **kw)(h)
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
                block = MBConv(
                    e, k, s if j == 0 else 1, co, c.se_ratio, c.gn_groups, c.depthwise, name=f"block_{i}", **kw
                )
                x = block(x)
                x = FiLM(name=f"film_{i}", **kw)(x, z)
                i += 1
        if c.head_channels:
            x = PointwiseConv(c.head_channels, use_bias=False, name="head_conv", **kw)(x)
            x = nn.swish(_gn(c.head_channels, c.gn_groups, "head_gn", kw)(x))
        return x
