"""Depthwise convolution: shifted multiply-adds against XLA's grouped convolution.

For every MBConv block of a preset's policy CNN, at the shape one train step feeds it
(batch x context frames x views images), the forward + backward time of both
implementations of `hirt_jax.models.film_cnn.DepthwiseConv` on the default backend, and
how far apart their loss and gradients are (relative to the largest value). `impl='auto'`
picks the shifted one on the CPU. Prints one JSON object and a table.

  python bench/depthwise_conv.py                          # the cpu recipe's CNN, batch 32
  python bench/depthwise_conv.py --preset tiny --image-size 64 --batch-size 64 --context 6
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from envs_mjx import runtime  # noqa: E402

runtime.setup()  # before jax: XLA flags, third-party noise filters
import jax  # noqa: E402
import flax.linen as nn  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from hirt_jax import train_config as TC  # noqa: E402
from hirt_jax.models.film_cnn import DepthwiseConv, FiLMEfficientNet  # noqa: E402
from hirt_jax.recipes import get_recipe  # noqa: E402

IMPLS = ("shifted", "grouped")


def block_shapes(policy, image_size: int, images: int) -> list[dict]:
    """The depthwise convolution of every MBConv block, as the policy CNN calls it: its input
    shape, kernel and stride (recorded by intercepting `DepthwiseConv` in an abstract init)."""
    calls = []

    def record(next_fun, args, kwargs, context):
        if isinstance(context.module, DepthwiseConv) and context.method_name == "__call__":
            m = context.module
            calls.append({"shape": tuple(args[0].shape), "kernel": m.kernel_size, "stride": m.stride})
        return next_fun(*args, **kwargs)

    images_in = jnp.zeros((images, image_size, image_size, 3), jnp.uint8)
    z = jnp.zeros((images, 8), jnp.float32)
    with nn.intercept_methods(record):
        jax.eval_shape(FiLMEfficientNet(policy).init, jax.random.PRNGKey(0), images_in, z)
    return calls


def time_block(shape, kernel: int, stride: int, steps: int) -> dict:
    x = jax.random.normal(jax.random.PRNGKey(0), shape)
    res, outs = {}, {}
    for impl in IMPLS:
        m = DepthwiseConv(kernel, stride, impl=impl)
        params = m.init(jax.random.PRNGKey(1), x)
        fwd_bwd = jax.jit(jax.value_and_grad(lambda p, x: jnp.sum(m.apply(p, x) ** 2), argnums=(0, 1)))
        outs[impl] = jax.block_until_ready(fwd_bwd(params, x))
        t0 = time.perf_counter()
        for _ in range(steps):
            r = fwd_bwd(params, x)
        jax.block_until_ready(r)
        res[f"{impl}_ms"] = round(1000 * (time.perf_counter() - t0) / steps, 3)
    a, b = (jax.tree_util.tree_leaves(outs[i]) for i in IMPLS)
    res["max_rel_diff"] = float(
        max(
            np.max(np.abs(np.asarray(u) - np.asarray(v))) / max(np.max(np.abs(np.asarray(v))), 1e-30)
            for u, v in zip(a, b)
        )
    )
    return res


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--recipe", default="cpu", help="take the CNN, image size and context from this recipe")
    p.add_argument("--preset", default=None, help="a preset's CNN instead of the recipe's")
    p.add_argument("--image-size", type=int, default=None)
    p.add_argument("--context", type=int, default=None, help="frames per window")
    p.add_argument("--views", type=int, default=2)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--steps", type=int, default=20, help="timed forward + backward passes per block")
    a = p.parse_args(argv)
    api = TC.model_api("hirt_jax.models")
    if a.preset:
        cfg, size = api.get_config(a.preset, "hirt"), a.image_size or 64
    else:
        r = get_recipe(a.recipe)
        cfg, size = r.configs(api)[0], a.image_size or r.image_size
    context = a.context or cfg.policy.context_len
    images = a.batch_size * context * a.views
    rows = []
    for b in block_shapes(cfg.policy, size, images):
        rows.append({**b, **time_block(b["shape"], b["kernel"], b["stride"], a.steps)})
    total = {impl: round(sum(r[f"{impl}_ms"] for r in rows), 2) for impl in IMPLS}
    out = {
        "backend": jax.default_backend(),
        "device": jax.devices()[0].device_kind,
        "image_size": size,
        "images_per_step": images,
        "blocks": rows,
        "total_ms": total,
        "speedup_shifted": round(total["grouped"] / max(total["shifted"], 1e-9), 2),
    }
    print(json.dumps(out))
    print(
        f"\n{'block':>5} {'input N,H,W,C':>20} {'k':>2} {'s':>2} {'shifted ms':>11} {'grouped ms':>11} {'rel diff':>9}"
    )
    for i, r in enumerate(rows):
        shape = ",".join(str(d) for d in r["shape"])
        print(
            f"{i:>5} {shape:>20} {r['kernel']:>2} {r['stride']:>2} {r['shifted_ms']:>11.2f} "
            f"{r['grouped_ms']:>11.2f} {r['max_rel_diff']:>9.1e}"
        )
    print(f"{'all':>5} {'':>20} {'':>2} {'':>2} {total['shifted']:>11.2f} {total['grouped']:>11.2f}")
    print(f"(forward + backward, {out['backend']} {out['device']}, {images} images of {size} px a step)")


if __name__ == "__main__":
    main()
