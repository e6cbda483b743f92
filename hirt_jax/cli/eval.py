"""Evaluate trained HiRT checkpoints in batched MJX envs.

    python eval.py --ckpt RUN_DIR [RUN_DIR2 ...] --intervals 1 2 4 6 8 --latency 0 \
        --split seen --episodes 50 --out EVAL_DIR [--tasks reach/red ...] [--seed 0] \
        [--latency-mode none|parallel|in-turn] [--vlm-in-flight 1] [--time-scale 1.0] [--videos 2] [--expert]

Writes EVAL_DIR/results.json, results.csv, success_vs_hz.png and videos/*.gif; prints a
table (success with 95% Wilson intervals per task and interval, and the average).
"""

from __future__ import annotations

import argparse
import os
import sys

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters

# Evaluation worker processes share the accelerator with this one: allocate as needed.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", nargs="+", default=[], help="run dir(s), checkpoints dir or step dir")
    p.add_argument("--which", default="best", choices=("best", "latest"))
    p.add_argument("--tasks", nargs="+", default=None, help="default: the checkpoint's training tasks")
    p.add_argument("--intervals", nargs="+", type=int, default=[1])
    p.add_argument("--latency", type=int, default=0, help="VLM latency d in control steps (mode none)")
    p.add_argument("--latency-mode", default="none", choices=("none", "parallel", "in-turn"))
    p.add_argument(
        "--vlm-in-flight",
        type=int,
        default=None,
        help="at most N VLM calls running at once (1: one VLM worker that skips refreshes while "
        "busy; default: no limit, a pipelined VLM)",
    )
    p.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        help="multiply measured compute times (simulated slower/faster hardware)",
    )
    p.add_argument("--vlm-ms", type=float, default=None, help="use this VLM latency instead of measuring")
    p.add_argument("--policy-ms", type=float, default=None, help="use this policy latency instead of measuring")
    p.add_argument("--split", default="seen")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0, help="evaluation seed in [0, 10) of the --seeds range")
    p.add_argument(
        "--seeds",
        default="reporting",
        choices=("reporting", "selection"),
        help="episode-seed range: 'selection' to choose settings, 'reporting' (default) "
        "for the numbers you report; both are disjoint from the demo seeds",
    )
    p.add_argument("--videos", type=int, default=0, help="GIFs of the first N episodes per setting")
    p.add_argument("--expert", action="store_true", help="also evaluate the scripted experts")
    p.add_argument(
        "--zero", action="store_true", help="also evaluate the do-nothing baseline (zero action) on the same episodes"
    )
    p.add_argument("--speed-calls", type=int, default=100)
    p.add_argument(
        "--compile-workers",
        type=int,
        default=None,
        help="rollout programs compiled at once (default: min(CPU count, 8))",
    )
    p.add_argument(
        "--processes",
        type=int,
        default=None,
        help="worker processes, one group of tasks each (default: min(tasks, CPU count // 2, 8))",
    )
    p.add_argument(
        "--instructions",
        default=None,
        choices=("train", "heldout", "colour"),
        help="instruction set: 'train' templates, 'heldout' paraphrases no demo uses, 'colour' words "
        "(default: the checkpoint's demos')",
    )
    p.add_argument(
        "--object-speed",
        type=float,
        default=None,
        help="factor on the moving tasks' object speeds (0: the same episodes with the objects still; default 1)",
    )
    p.add_argument("--out", default=None, help="EVAL_DIR (default: no files written)")
    from envs_mjx.console import add_verbosity_args

    add_verbosity_args(p)  # -q: the table only; -v: third-party notices too
    return p.parse_args(argv)


def main(argv=None) -> int:
    a = parse_args(argv)
    from envs_mjx.console import apply_verbosity

    say = apply_verbosity(a)
    runtime.enable_compilation_cache()  # a repeated sweep loads its programs (HIRT_JAX_CACHE_DIR=off: none)
    from hirt_jax import evaluate as E

    if not a.ckpt and not a.expert and not a.zero:
        print("eval.py: error: give --ckpt RUN_DIR (or --expert / --zero --tasks ...)", file=sys.stderr)
        return 2
    timings = {k: v for k, v in (("vlm_ms", a.vlm_ms), ("policy_ms", a.policy_ms)) if v is not None}
    common = dict(
        intervals=a.intervals,
        episodes=a.episodes,
        split=a.split,
        latency=a.latency,
        latency_mode=a.latency_mode,
        seed=a.seed,
        seed_range=a.seeds,
        videos=a.videos,
        out_dir=a.out,
        time_scale=a.time_scale,
        batch_size=a.batch_size,
        speed_calls=a.speed_calls,
        timings_ms=timings or None,
        compile_workers=a.compile_workers,
        processes=a.processes,
        instructions=a.instructions,
        object_speed=a.object_speed,
        vlm_in_flight=a.vlm_in_flight,
        log=say,
    )
    records = []
    try:
        E.check_args(**{k: v for k, v in common.items() if k != "log"})  # before any checkpoint is loaded
        for ck in a.ckpt:
            if not os.path.exists(ck):
                raise E.EvalError(f"no checkpoint at {ck!r} (give a run dir, its checkpoints dir or a step dir)")
        if a.zero and not a.ckpt and not a.tasks:
            raise E.EvalError("--zero needs --ckpt or --tasks")
        for i, ck in enumerate(a.ckpt):
            # The do-nothing baseline rides on the first checkpoint's rollout programs (the
            # zero-action flag is a traced argument): the same episodes, no extra compile.
            share = a.zero and i == 0
            records += E.evaluate(ck, tasks=a.tasks, which=a.which, with_baseline=share, **common)
        if a.zero and not a.ckpt:
            records += E.evaluate(
                None,
                tasks=a.tasks,
                baseline="zero",
                **{**common, "timings_ms": None, "intervals": [1]},
            )
        if a.expert:
            # Given --vlm-ms/--policy-ms apply to the expert only without a checkpoint (the
            # expert then acts on the latency-aware schedule of those timings).
            records += E.evaluate(
                a.ckpt[0] if a.ckpt else None,
                tasks=a.tasks,
                expert=True,
                **{**common, "timings_ms": None if a.ckpt else (timings or None)},
            )
    except E.EvalError as e:
        print(f"eval.py: error: {e}", file=sys.stderr)
        return 2
    print(E.format_table(records))
    if a.out:
        paths = E.write_outputs(records, a.out)
        print("wrote " + ", ".join(paths.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
