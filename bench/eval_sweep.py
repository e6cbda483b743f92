"""Wall time of a whole evaluation sweep (issue: "a full default sweep, all tasks x 5 intervals
x 50 episodes, in under 5 minutes on one H100"), through `hirt_jax.evaluate.evaluate`, the
code path of eval.py: every task's rollout compiled first (concurrently), then every
(task, interval) setting run in chunks of --batch-size envs.

    python bench/eval_sweep.py --preset base --episodes 50 --intervals 1 2 4 6 8
    python bench/eval_sweep.py --ckpt RUN_DIR          # a trained checkpoint instead

Random weights of a preset by default (speed does not depend on the values; success rates of
random weights are meaningless and not printed). Prints phase times, a table per task and
one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # workers share the device

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
from _models import add_model_args, random_weights
from hirt_jax import speed


def main(argv=None):
    from envs_mjx.tasks import FAMILIES

    p = argparse.ArgumentParser()
    add_model_args(p)
    p.add_argument(
        "--tasks", nargs="+", default=None, help="default: every family (random weights) or the checkpoint's tasks"
    )
    p.add_argument("--intervals", type=int, nargs="+", default=[1, 2, 4, 6, 8])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--split", default="seen")
    p.add_argument("--compile-workers", type=int, default=None)
    p.add_argument(
        "--processes", type=int, default=None, help="worker processes (default: min(tasks, CPU count // 2, 8))"
    )
    p.add_argument("--speed-calls", type=int, default=speed.MIN_CALLS)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)

    runtime.enable_compilation_cache()  # HIRT_JAX_CACHE_DIR=off for a cold timing
    from hirt_jax import evaluate as E

    t0 = time.perf_counter()
    rw = random_weights(a)
    tasks = a.tasks or (None if a.ckpt else sorted(FAMILIES))

    def log(msg):
        print(f"  {time.perf_counter() - t0:7.1f}s {msg}", flush=True)

    recs = E.evaluate(
        a.ckpt,
        tasks=tasks,
        intervals=a.intervals,
        episodes=a.episodes,
        batch_size=a.batch_size,
        split=a.split,
        speed_calls=a.speed_calls,
        compile_workers=a.compile_workers,
        processes=a.processes,
        random_weights=rw,
        log=log,
    )
    if not recs:
        raise SystemExit("eval sweep: no records")
    total = time.perf_counter() - t0
    tasks = list(dict.fromkeys(r["task"] for r in recs))
    # In one process, compile_s_all_tasks is one number for all tasks; with worker processes
    # each worker reports its own, and their compiles and episodes overlap in time.
    compile_s = max(r["compile_s_all_tasks"] for r in recs)
    run_s = sum(r["wall_s"] for r in recs)
    env_steps = sum(r["episodes"] * r["episode_length"] for r in recs)
    hw = speed.hardware_info()
    what = a.ckpt or f"{a.preset}/{a.variant}{''.join(' ' + x for x in a.set)} (random init)"
    print(
        f"eval sweep: {what}, "
        f"{len(tasks)} tasks x {len(a.intervals)} intervals x {a.episodes} episodes, "
        f"batch {a.batch_size}, {hw['n_devices']} x {hw['device_kind']} / {hw['cpu']}"
    )
    print(f"{'task':14s} {'k':>3s} {'wall s':>8s} {'env steps/s':>12s}")
    for r in recs:
        print(f"{r['task']:14s} {r['interval']:3d} {r['wall_s']:8.2f} {r['env_steps_per_s']:12.0f}")
    print(
        f"total {total:.1f} s wall: rollout compile {compile_s:.1f} (longest "
        f"process), episodes {run_s:.1f} summed over settings (worker processes overlap); "
        f"{env_steps} env steps, {env_steps / total:.0f} env steps/s over the sweep"
    )
    out = {
        "bench": "eval_sweep",
        "preset": None if a.ckpt else a.preset,
        "variant": None if a.ckpt else a.variant,
        "ckpt": a.ckpt,
        "model_overrides": a.set,
        "tasks": tasks,
        "intervals": a.intervals,
        "episodes": a.episodes,
        "batch_size": a.batch_size,
        "total_s": total,
        "compile_s": compile_s,
        "episodes_s": run_s,
        "env_steps": env_steps,
        "rows": [
            {k: r[k] for k in ("task", "interval", "wall_s", "env_steps_per_s", "vlm_ms", "policy_ms")} for r in recs
        ],
        **hw,
    }
    r0 = recs[0]
    out["speed"] = {
        "vlm_ms": r0["vlm_ms"],
        "policy_ms": r0["policy_ms"],
        "step_ms": r0["step_ms"],
        "hz": speed.hz_table(r0["policy_ms"], r0["vlm_ms"], a.intervals),
    }
    print(
        f"speed protocol (batch 1, median of {a.speed_calls}): VLM {r0['vlm_ms']:.2f} ms, "
        f"policy {r0['policy_ms']:.2f} ms, agent step {r0['step_ms']:.2f} ms"
    )
    print(speed.format_hz_table(out["speed"]["hz"]))
    print(json.dumps(out), flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
