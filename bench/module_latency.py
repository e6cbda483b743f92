"""Speed protocol, per-module latency at batch 1 (hirt_jax.speed.measure_modules) for a preset.

    python bench/module_latency.py --preset base --n 100 [--ckpt RUN_DIR] [--json PATH]

VLM, policy and a whole agent step (VLM + policy, no physics or rendering), median of --n
calls after warm-up, random weights of the preset (latency does not depend on the values) or
a trained checkpoint; then effective control rates for intervals k in turn and in parallel.
Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
from _models import add_model_args, agent
from hirt_jax import speed


def main(argv=None):
    p = argparse.ArgumentParser()
    add_model_args(p)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--n", type=int, default=speed.MIN_CALLS)
    p.add_argument("--intervals", type=int, nargs="+", default=[1, 2, 4, 6, 8])
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    ag = agent(a)
    r = speed.measure_modules(
        ag.vlm_fn, ag.policy, (a.image_size, a.image_size), ag.context, ag.max_text_len, n=a.n, views=len(ag.views)
    )
    r.update(
        preset=a.preset,
        variant=a.variant,
        ckpt=a.ckpt,
        model_overrides=a.set,
        image_size=a.image_size,
        total_s=round(time.perf_counter() - t0, 1),
        hz=speed.hz_table(r["policy_ms"], r["vlm_ms"], a.intervals),
    )
    print(
        f"module latency at batch 1 ({a.preset}/{a.variant}, {a.image_size}px, median of {a.n}, "
        f"{r['device_kind']}): VLM {r['vlm_ms']:.2f} ms, policy {r['policy_ms']:.2f} ms, "
        f"agent step {r['step_ms']:.2f} ms"
    )
    print(speed.format_hz_table(r["hz"]))
    print(json.dumps(r), flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(r, f, indent=1)


if __name__ == "__main__":
    main()
