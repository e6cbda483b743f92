"""Per-module parameter counts and FLOPs per call.

  python -m hirt_jax.models.summary --preset tiny [--variant hirt] [--batch 1] [--image 64] [--no-flops]

Params are built abstractly (jax.eval_shape), so instructblip-7b needs no memory.
FLOPs come from XLA's cost analysis of the lowered jitted functions
(``jax.jit(f).lower(...).cost_analysis()["flops"]``; on backends behind the PJRT C API, the
GPUs among them, that of the compiled program), batch 1 by default.
"""

from __future__ import annotations

import argparse
import functools

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
import jax
import jax.numpy as jnp
from flax import traverse_util

from hirt_jax.models.config import PRESETS, VARIANTS, get_config
from hirt_jax.models.hirt import init_params, policy_action, trainable_mask, vlm_latent


def abstract_params(cfg):
    return jax.eval_shape(functools.partial(init_params, cfg), jax.random.PRNGKey(0))


def module_counts(cfg, params) -> list[tuple[str, int, int]]:
    """-> [(module path "vlm/vision_model", n_params, n_trainable)] for the first two levels."""
    flat = traverse_util.flatten_dict(params)
    mask = traverse_util.flatten_dict(trainable_mask(cfg, params))
    rows: dict[str, list[int]] = {}
    for k, v in flat.items():
        name = "/".join(k[:2]) if len(k) > 2 else "/".join(k)
        r = rows.setdefault(name, [0, 0])
        r[0] += v.size
        r[1] += v.size if mask[k] else 0
    return [(n, a, t) for n, (a, t) in rows.items()]


def program_flops(lowered, compiled=None) -> float | None:
    """FLOPs of one call from XLA's cost analysis: of the lowered HLO where the backend
    offers it (the CPU), else of the compiled program (`compiled`, or compiled here: the GPU
    plugins analyse only compiled programs). None when neither reports any. The compiled
    count on a GPU can be far below the model's (the base preset's train step: 205 against
    18,276 GFLOP); for model FLOPs count on the CPU (bench/train_throughput.py --flops-only)."""
    ca = lowered.cost_analysis()
    if not ca:
        ca = (compiled or lowered.compile()).cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else None
    return None if not ca else float(ca.get("flops", 0.0))


def flops_per_call(cfg, params, batch: int = 1, image: int = 64):
    """-> (vlm_latent FLOPs, policy_action FLOPs) at the given batch and policy image size."""
    s = cfg.vit.image_size
    img = jax.ShapeDtypeStruct((batch, s, s, 3), jnp.uint8)
    tok = jax.ShapeDtypeStruct((batch, cfg.max_text_len), jnp.int32)
    fr = jax.ShapeDtypeStruct((batch, cfg.context_len, image, image, 3 * cfg.num_views), jnp.uint8)
    fm = jax.ShapeDtypeStruct((batch, cfg.context_len), jnp.bool_)
    lat = jax.ShapeDtypeStruct((batch, cfg.latent_dim), jnp.float32)
    fv = program_flops(jax.jit(functools.partial(vlm_latent, cfg)).lower(params, img, tok))
    fp = program_flops(jax.jit(functools.partial(policy_action, cfg)).lower(params, fr, fm, lat))
    return fv, fp


def _fmt(n: float) -> str:
    for unit, d in (("T", 1e12), ("G", 1e9), ("M", 1e6), ("K", 1e3)):
        if abs(n) >= d:
            return f"{n / d:.2f}{unit}"
    return f"{n:.0f}"


def summarize(preset: str, variant: str = "hirt", batch: int = 1, image: int = 64, flops: bool = True) -> str:
    cfg = get_config(preset, variant)
    params = abstract_params(cfg)
    lines = [
        f"preset={preset} variant={variant} compute_dtype={cfg.compute_dtype}",
        f"{'module':<34}{'params':>14}{'trainable':>14}",
    ]
    tot = {"vlm": [0, 0], "policy": [0, 0]}
    for name, n, t in module_counts(cfg, params):
        lines.append(f"{name:<34}{n:>14,}{t:>14,}")
        tot[name.split("/")[0]][0] += n
        tot[name.split("/")[0]][1] += t
    for k, (n, t) in tot.items():
        lines.append(f"{'TOTAL ' + k:<34}{n:>14,}{t:>14,}   ({_fmt(n)})")
    if flops:
        fv, fp = flops_per_call(cfg, params, batch, image)
        lines.append(
            f"FLOPs per call (batch {batch}): vlm_latent {_fmt(fv or 0)}  "
            f"policy_action {_fmt(fp or 0)} (T={cfg.context_len}, {image}x{image})"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny", choices=PRESETS)
    ap.add_argument("--variant", default="hirt", choices=VARIANTS)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--image", type=int, default=64, help="policy (wrist) image size")
    ap.add_argument("--no-flops", action="store_true")
    a = ap.parse_args(argv)
    print(summarize(a.preset, a.variant, a.batch, a.image, not a.no_flops))


if __name__ == "__main__":
    main()
