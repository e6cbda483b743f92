"""Env throughput: control steps/s for physics-only and physics+render, plus compile time.

    python bench/env_throughput.py --batch 16 --steps 20 [--task reach] [--size 64] [--json out.json]

Runs `steps` control steps (each 10 MJX substeps) of `batch` envs in one jitted lax.scan
with random actions; reports env-steps/s = batch * steps / wall time (after compile).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
import jax

from envs_mjx.env import EnvConfig, make_env


def measure(task: str, batch: int, steps: int, render: bool, size: int, reps: int) -> dict:
    env = make_env(task, "seen", EnvConfig(image_size=size, render=render))

    def episode(key):
        s = jax.vmap(env.reset)(jax.random.split(key, batch))
        acts = jax.random.uniform(key, (steps, batch, 4), minval=-0.02, maxval=0.02)

        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, s.obs["front"][:, 0, 0, 0].sum() if render else s.reward.sum()

        s, tr = jax.lax.scan(body, s, acts)
        return s.data.qpos.sum() + tr.sum()

    fn = jax.jit(episode)
    t0 = time.perf_counter()
    fn(jax.random.PRNGKey(0)).block_until_ready()
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for r in range(reps):
        t0 = time.perf_counter()
        fn(jax.random.PRNGKey(r + 1)).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return {
        "task": task,
        "batch": batch,
        "steps": steps,
        "render": render,
        "image_size": size,
        "compile_plus_first_run_s": round(compile_s, 2),
        "run_s": round(best, 4),
        "env_steps_per_s": round(batch * steps / best, 2),
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--task", default="reach")
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--mode", choices=("both", "physics", "render"), default="both")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    if a.batch < 1 or a.steps < 1:
        p.error("--batch and --steps must be >= 1")
    modes = {"both": (False, True), "physics": (False,), "render": (True,)}[a.mode]
    rows = [measure(a.task, a.batch, a.steps, r, a.size, a.reps) for r in modes]
    print(json.dumps(rows, indent=1))
    print(f"{'mode':16s} {'batch':>5s} {'steps/s':>10s} {'compile s':>10s}")
    for r in rows:
        print(
            f"{'physics+render' if r['render'] else 'physics':16s} {r['batch']:5d} "
            f"{r['env_steps_per_s']:10.1f} {r['compile_plus_first_run_s']:10.1f}"
        )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
