"""Batched rollout throughput: env steps per second with the models in the loop.

Real MJX env (`envs_mjx.env.make_env`, physics + rendering) and the HiRT modules (random
weights of a preset, or a checkpoint with --ckpt), whole episodes in one jit per batch size.
Compile time is reported separately; the timed number is the median of --reps episodes.

    python bench/rollout_throughput.py --task reach --batch 1 8 --interval 4 --steps 20

Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
import jax
import jax.numpy as jnp
import numpy as np

from _models import add_model_args, agent
from hirt_jax import rollout as R
from hirt_jax import speed


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="reach")
    add_model_args(p)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    p.add_argument("--interval", type=int, default=4)
    p.add_argument("--steps", type=int, default=20, help="control steps per episode")
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--image-size", type=int, default=64)
    a = p.parse_args(argv)

    from envs_mjx.env import EnvConfig, make_env

    ag = agent(a)
    vlm, policy, context, L, views = ag.vlm_fn, ag.policy, ag.context, ag.max_text_len, ag.views
    env = make_env(a.task, "seen", EnvConfig(image_size=a.image_size, episode_length=a.steps))
    sch = R.Schedule.ideal(a.steps, a.interval)
    rows = []
    for b in a.batch:
        run = R.make_rollout(env, vlm, policy, sch, context, views=views)
        keys = jax.random.split(jax.random.PRNGKey(0), b)
        tokens = jnp.ones((b, L), jnp.int32)
        t0 = time.perf_counter()
        jax.block_until_ready(run(keys, tokens))
        compile_s = time.perf_counter() - t0
        ts = []
        for r in range(a.reps):
            keys = jax.random.split(jax.random.PRNGKey(r + 1), b)
            t0 = time.perf_counter()
            jax.block_until_ready(run(keys, tokens))
            ts.append(time.perf_counter() - t0)
        t = float(np.median(ts))
        rows.append(
            {
                "batch": b,
                "episode_s": t,
                "env_steps_per_s": b * a.steps / t,
                "ms_per_step": 1e3 * t / a.steps,
                "first_call_s": compile_s,
            }
        )
        print(json.dumps({"row": rows[-1]}), flush=True)  # partial result if later rows time out
    hw = speed.hardware_info()
    print(
        f"rollout throughput: task {a.task}, {a.preset}/{a.variant}{' ' + a.ckpt if a.ckpt else ''}, "
        f"k={a.interval}, {a.steps} steps, {a.image_size}px, {hw['n_devices']} x {hw['device_kind']} / {hw['cpu']}"
    )
    print(f"{'batch':>6s} {'env steps/s':>12s} {'ms/step':>9s} {'episode s':>10s} {'1st call s':>11s}")
    for r in rows:
        print(
            f"{r['batch']:6d} {r['env_steps_per_s']:12.1f} {r['ms_per_step']:9.1f} "
            f"{r['episode_s']:10.2f} {r['first_call_s']:11.1f}"
        )
    print(
        json.dumps(
            {
                "bench": "rollout_throughput",
                "task": a.task,
                "preset": a.preset,
                "variant": a.variant,
                "interval": a.interval,
                "steps": a.steps,
                "image_size": a.image_size,
                "rows": rows,
                **hw,
            }
        )
    )


if __name__ == "__main__":
    main()
