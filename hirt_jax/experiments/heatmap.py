"""Success over VLM refresh interval k and VLM latency d: one checkpoint's k x d heat map.

    python -m hirt_jax.experiments.heatmap --ckpt RUN --tasks dynamic_pick,dynamic_reach \
        --intervals 1 2 4 8 --latencies 0 1 2 4 8 --episodes 64 --out OUT

Evaluates RUN's best checkpoint with the ideal schedule (`latency_mode="none"`): the VLM
called every k policy steps, its latent used d control ticks after the frame it saw (d = 0:
at once; `--vlm-in-flight 1`: one VLM worker, so with d > k the due refreshes that find it
busy are skipped). The same episodes for every cell, on reporting seeds (`--seeds selection` to
choose settings with it). Writes OUT/heatmap.json (every cell's successes, episodes, rate
and 95 % Wilson interval, pooled over the tasks, and per task), OUT/heatmap.csv and
OUT/heatmap.png, and prints the grid and one JSON line. One `evaluate` call per latency d
(all intervals at once); a cell already in OUT/heatmap.json is kept, so a killed run
continues where it stopped.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from typing import Callable, Sequence

from envs_mjx import runtime

runtime.setup()
from hirt_jax import evaluate as E
from hirt_jax.experiments.learning_curve import pooled


def check_grid(intervals: Sequence[int], latencies: Sequence[int]) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The sorted unique k >= 1 and d >= 0; EvalError naming a bad one."""
    ks = E.check_intervals(tuple(intervals))
    bad = [d for d in latencies if isinstance(d, bool) or not isinstance(d, int) or d < 0]
    if bad or not latencies:
        raise E.EvalError(f"latencies must be integers >= 0 control ticks, got {list(latencies)!r}")
    return tuple(sorted(set(ks))), tuple(sorted(set(latencies)))


def heatmap(
    ckpt: str,
    intervals: Sequence[int],
    latencies: Sequence[int],
    episodes: int,
    tasks: Sequence[str] | None = None,
    seed_range: str = "reporting",
    done: dict | None = None,
    evaluate: Callable = E.evaluate,
    log=print,
    save: Callable[[dict], None] | None = None,
    **eval_kw,
) -> dict:
    """{"k,d": cell} for every k x d, cell = {k, d, successes, episodes, rate, ci95,
    per_task}; cells in `done` (an earlier run's) are kept and not evaluated again.
    save(cells), if given, is called after each latency's cells, so a killed run keeps them."""
    ks, ds = check_grid(intervals, latencies)
    cells = dict(done or {})
    for d in ds:
        todo = tuple(k for k in ks if f"{k},{d}" not in cells)
        if not todo:
            continue
        recs = evaluate(
            ckpt,
            tasks=tasks,
            intervals=todo,
            latency=d,
            latency_mode="none",
            episodes=episodes,
            seed_range=seed_range,
            log=log,
            **eval_kw,
        )
        for k in todo:
            rk = [r for r in recs if r["interval"] == k and r.get("variant") != "do-nothing"]
            per_task = {r["task"]: [int(r["successes"]), int(r["episodes"])] for r in rk}
            cells[f"{k},{d}"] = {"k": k, "d": d, **pooled(rk), "per_task": per_task}
        if save is not None:
            save(dict(cells))
    return cells


def plot(cells: dict, path: str, title: str) -> None:
    """Success rate as colour over k (columns) and d (rows), each cell labelled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    ks = sorted({c["k"] for c in cells.values()})
    ds = sorted({c["d"] for c in cells.values()})
    grid = np.full((len(ds), len(ks)), np.nan)
    for c in cells.values():
        grid[ds.index(c["d"]), ks.index(c["k"])] = c["rate"]
    fig, ax = plt.subplots(figsize=(1.1 * len(ks) + 2, 0.8 * len(ds) + 1.6))
    im = ax.imshow(grid, vmin=0, vmax=1, cmap="viridis", origin="lower", aspect="auto")
    for i in range(len(ds)):
        for j in range(len(ks)):
            if not np.isnan(grid[i, j]):
                ax.text(j, i, f"{grid[i, j]:.2f}", ha="center", va="center", color="w" if grid[i, j] < 0.6 else "k")
    ax.set_xticks(range(len(ks)), [str(k) for k in ks])
    ax.set_yticks(range(len(ds)), [str(d) for d in ds])
    ax.set_xlabel("VLM refresh interval k (policy steps)")
    ax.set_ylabel("VLM latency d (control ticks)")
    fig.colorbar(im, ax=ax, label="success")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(cells: dict, out: str, meta: dict, title: str) -> None:
    os.makedirs(out, exist_ok=True)
    tmp = os.path.join(out, "heatmap.json.tmp")
    with open(tmp, "w") as f:
        json.dump({**meta, "cells": cells}, f, indent=1)
    os.replace(tmp, os.path.join(out, "heatmap.json"))
    with open(os.path.join(out, "heatmap.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["k", "d", "successes", "episodes", "rate", "ci_low", "ci_high"])
        for c in sorted(cells.values(), key=lambda c: (c["d"], c["k"])):
            w.writerow(
                [c["k"], c["d"], c["successes"], c["episodes"], f"{c['rate']:.4f}", *(f"{x:.4f}" for x in c["ci95"])]
            )
    plot(cells, os.path.join(out, "heatmap.png"), title)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True, help="training run directory (its best checkpoint) or a step dir")
    p.add_argument("--tasks", default=None, help="comma-separated tasks (default: the checkpoint's)")
    p.add_argument("--intervals", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--latencies", type=int, nargs="+", default=[0, 1, 2, 4, 8])
    p.add_argument("--episodes", type=int, default=64, help="episodes per task and cell")
    p.add_argument("--seeds", default="reporting", choices=("reporting", "selection"))
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--out", required=True, help="directory for heatmap.json / .csv / .png")
    p.add_argument(
        "--vlm-in-flight", type=int, default=None, help="at most N VLM calls at once (default: no limit, pipelined)"
    )
    p.add_argument("--title", default=None)
    a = p.parse_args(argv)
    path = os.path.join(a.out, "heatmap.json")
    meta = {
        "ckpt": os.path.abspath(a.ckpt),
        "tasks": a.tasks,
        "seeds": a.seeds,
        "episodes": a.episodes,
        "vlm_in_flight": a.vlm_in_flight,
    }
    try:
        check_grid(a.intervals, a.latencies)
        E.check_args(
            intervals=tuple(a.intervals),
            episodes=a.episodes,
            seed_range=a.seeds,
            batch_size=a.batch_size,
            vlm_in_flight=a.vlm_in_flight,
        )
        if not os.path.exists(a.ckpt):
            raise E.EvalError(f"no checkpoint at {a.ckpt!r} (give a run dir or a step dir)")
        done = {}
        if os.path.exists(path):
            with open(path) as f:
                old = json.load(f)
            if {k: old.get(k) for k in meta} != meta:
                raise E.EvalError(f"{path} holds another heat map ({old.get('ckpt')}); use a new --out")
            done = old["cells"]
        tasks = a.tasks.split(",") if a.tasks else None
        title = a.title or f"{os.path.basename(a.ckpt.rstrip('/'))}: success over k and d"
        cells = heatmap(
            a.ckpt,
            a.intervals,
            a.latencies,
            a.episodes,
            tasks,
            a.seeds,
            done,
            log=lambda *_: None,
            save=lambda c: write(c, a.out, meta, title),
            batch_size=a.batch_size,
            vlm_in_flight=a.vlm_in_flight,
        )
    except E.EvalError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    write(cells, a.out, meta, title)
    ks, ds = check_grid(a.intervals, a.latencies)
    print(f"{'d / k':>6}" + "".join(f"{k:>15}" for k in ks))
    for d in ds:
        row = [cells[f"{k},{d}"] for k in ks]
        print(f"{d:>6}" + "".join(f"{c['successes']:>6}/{c['episodes']:<3} {c['rate']:.2f}" for c in row))
    print(json.dumps({"heatmap": a.ckpt, "cells": {n: [c["successes"], c["episodes"]] for n, c in cells.items()}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
