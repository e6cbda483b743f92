"""Learning curve of one training run: validation loss and closed-loop success against steps.

    python -m hirt_jax.experiments.learning_curve --run RUN --episodes 32 --out OUT

Evaluates every kept checkpoint of RUN (RUN/checkpoints/<step>) on selection seeds (never
the reporting seeds: a curve is for choosing settings) at VLM interval 1, reads the
validation losses from RUN/metrics.jsonl, and writes OUT/learning_curve.json and
OUT/learning_curve.png (two panels: validation loss; pooled success with its 95 % Wilson
interval), printing one table line per step as it is evaluated and one JSON line at the end.
The JSON's `selected_step` is the checkpoint with the most successes: selection by success on
selection seeds, beside the run's best by validation loss (evaluate it on reporting seeds with
`python eval.py --ckpt RUN/checkpoints/STEP`). The checkpoints share one compile
(`evaluate.evaluate_checkpoints`). Each finished step is kept in
OUT/learning_curve.partial.json, so a killed run continues where it stopped. The checkpoints a
run keeps are its last `keep_last` and its best (TrainConfig), so a run meant for a curve sets
`--set keep_last=...` large enough.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from envs_mjx import runtime

runtime.setup()
from envs_mjx.dataset import write_atomic_json
from hirt_jax import checkpoint
from hirt_jax import evaluate as E


def validation_losses(run_dir: str) -> dict[int, float]:
    """{step: validation loss} from RUN/metrics.jsonl (empty when the file is missing)."""
    path = os.path.join(run_dir, "metrics.jsonl")
    out = {}
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                m = json.loads(line)
                if m.get("val_loss") is not None:
                    out[int(m["step"])] = float(m["val_loss"])
    return out


def pooled(records: list[dict]) -> dict:
    """Successes / episodes over the tasks of one setting, with the Wilson interval."""
    s = sum(int(r["successes"]) for r in records)
    n = sum(int(r["episodes"]) for r in records)
    lo, hi = E.wilson_interval(s, n)
    return {"successes": s, "episodes": n, "rate": s / n if n else 0.0, "ci95": [lo, hi]}


def curve(
    run_dir: str,
    episodes: int,
    val_losses: dict[int, float],
    batch_size: int = 64,
    log=print,
    done: dict[int, dict] | None = None,
    on_point=None,
) -> list[dict]:
    """One point per kept checkpoint, oldest first: {step, val_loss, successes, episodes,
    rate, ci95, per_task}; val_losses: {step: loss} (`validation_losses`). `done`: points
    already evaluated, by step (not evaluated again); on_point(point) is called as each new
    one is ready. Raises E.EvalError on a bad run directory."""
    ckdir = os.path.join(run_dir, "checkpoints")
    steps = checkpoint.committed_steps(ckdir)
    if not steps:
        raise E.EvalError(f"no checkpoints under {ckdir!r}")
    points = {s: p for s, p in (done or {}).items() if s in steps}
    todo = [os.path.join(ckdir, str(s)) for s in steps if s not in points]
    if todo:
        for path, recs in E.evaluate_checkpoints(todo, episodes=episodes, batch_size=batch_size, log=log):
            step = int(os.path.basename(path))
            per_task = {r["task"]: [int(r["successes"]), int(r["episodes"])] for r in recs}
            points[step] = {"step": step, "val_loss": val_losses.get(step), **pooled(recs), "per_task": per_task}
            if on_point is not None:
                on_point(points[step])
    return [points[s] for s in steps]


def select_step(points: list[dict]) -> int:
    """The step of the point with the most successes; ties go to the lower validation loss
    (a point without one ranks after those with one), then to the later step."""
    if not points:
        raise ValueError("no points to select from")

    def rank(q):
        loss = q["val_loss"] if q["val_loss"] is not None else float("inf")
        return q["successes"], -loss, q["step"]

    return int(max(points, key=rank)["step"])


def _line(q: dict) -> str:
    v = f"{q['val_loss']:.3f}" if q["val_loss"] is not None else "-"
    return f"{q['step']:>6} {v:>9} {q['successes']:>4}/{q['episodes']:<4} [{q['ci95'][0]:.2f}, {q['ci95'][1]:.2f}]"


def plot(points: list[dict], path: str, title: str, val_losses: dict[int, float] | None = None) -> None:
    """Two panels: every validation loss of the run (`val_losses`, else the points'), and the
    points' pooled success with its 95 % Wilson interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [p["step"] for p in points]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
    vs = (
        sorted(val_losses.items())
        if val_losses
        else [(p["step"], p["val_loss"]) for p in points if p["val_loss"] is not None]
    )
    a.plot([s for s, _ in vs], [v for _, v in vs], "o-")
    a.set_xlabel("training step")
    a.set_ylabel("validation loss (BC)")
    rate = [p["rate"] for p in points]
    err = [[p["rate"] - p["ci95"][0] for p in points], [p["ci95"][1] - p["rate"] for p in points]]
    b.errorbar(steps, rate, yerr=err, fmt="o-", capsize=3)
    b.set_ylim(0, 1)
    b.set_xlabel("training step")
    b.set_ylabel("success (selection seeds, 95 % CI)")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="training run directory (train.py --out)")
    p.add_argument("--episodes", type=int, default=32, help="episodes per task and checkpoint")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--out", required=True, help="directory for learning_curve.json / .png")
    p.add_argument("--title", default=None)
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be >= 1")
    run = os.path.abspath(args.run)
    partial = os.path.join(args.out, "learning_curve.partial.json")
    done = {}
    if os.path.exists(partial):
        try:
            with open(partial) as f:
                kept = json.load(f)
        except (OSError, ValueError):
            kept = {}  # unreadable: evaluate every step again
        if kept.get("run") == run and kept.get("episodes") == args.episodes:
            done = {int(q["step"]): q for q in kept["points"]}
            print(f"continuing: {len(done)} step(s) already evaluated ({partial})")
    losses = validation_losses(args.run)

    def keep(q):
        done[q["step"]] = q
        write_atomic_json(
            partial, {"run": run, "episodes": args.episodes, "points": sorted(done.values(), key=lambda p: p["step"])}
        )
        print(_line(q), flush=True)

    ckdir = os.path.join(args.run, "checkpoints")
    if not checkpoint.committed_steps(ckdir):
        print(f"error: no checkpoints under {ckdir!r}", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    print(f"{'step':>6} {'val loss':>9} {'success':>9} {'95% CI':>14}", flush=True)
    for q in sorted(done.values(), key=lambda p: p["step"]):
        print(_line(q))
    try:
        points = curve(args.run, args.episodes, losses, args.batch_size, log=lambda *_: None, done=done, on_point=keep)
    except E.EvalError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    selected = select_step(points)
    write_atomic_json(
        os.path.join(args.out, "learning_curve.json"),
        {"run": run, "points": points, "val_losses": losses, "selected_step": selected},
    )
    title = args.title or os.path.basename(args.run.rstrip("/"))
    plot(points, os.path.join(args.out, "learning_curve.png"), title, losses)
    if os.path.exists(partial):
        os.remove(partial)
    print(
        json.dumps(
            {
                "learning_curve": args.run,
                "points": [{k: q[k] for k in ("step", "val_loss", "successes", "episodes")} for q in points],
                "selected_step": selected,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
