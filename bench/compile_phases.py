"""Where a rollout program's compile time goes: Python tracing + lowering vs XLA compile.

Builds one task's rollout program as `hirt_jax.evaluate` does (random weights of a preset,
ideal schedule k = 1) and times `jitted.lower(...)` and `.compile()` apart. Tracing and
lowering hold the GIL, so programs compiled in threads pay them one after another; XLA
compiles run in parallel. Run with HIRT_JAX_CACHE_DIR unset or off: nothing is cached here.

    python bench/compile_phases.py --preset base --task reach --batch 4

Prints one JSON line and a table.
"""

from __future__ import annotations

import argparse
import json
import time

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
import jax
import jax.numpy as jnp

from hirt_jax import rollout as R
from hirt_jax import speed


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--preset", default="tiny")
    p.add_argument("--variant", default="hirt")
    p.add_argument("--task", default="reach")
    p.add_argument("--batch", type=int, default=4)
    a = p.parse_args(argv)

    from envs_mjx.env import EnvConfig, make_env
    from hirt_jax.evaluate import random_agent

    ag = random_agent(a.preset, a.variant)
    env = make_env(a.task, "seen", EnvConfig())
    sch = R.Schedule.ideal(int(env.episode_length), 1)
    run = R.make_rollout(env, ag.vlm_fn, ag.policy, sch, ag.context, views=ag.views)
    keys = jax.random.split(jax.random.PRNGKey(0), a.batch)
    tokens = jnp.ones((a.batch, ag.max_text_len), jnp.int32)
    t0 = time.perf_counter()
    lowered = run.lower(keys, tokens)
    t1 = time.perf_counter()
    lowered.compile()
    t2 = time.perf_counter()
    row = {
        "preset": a.preset,
        "task": a.task,
        "batch": a.batch,
        "steps": int(env.episode_length),
        "trace_lower_s": t1 - t0,
        "xla_compile_s": t2 - t1,
        **speed.hardware_info(),
    }
    print(json.dumps(row))
    print(f"{'preset':>8s} {'task':>10s} {'batch':>6s} {'trace+lower s':>14s} {'XLA compile s':>14s}")
    print(f"{a.preset:>8s} {a.task:>10s} {a.batch:6d} {row['trace_lower_s']:14.1f} {row['xla_compile_s']:14.1f}")


if __name__ == "__main__":
    main()
