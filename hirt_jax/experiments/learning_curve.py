"""Learning curve of one training run: validation loss and closed-loop success against steps.

    python -m hirt_jax.experiments.learning_curve --run RUN --episodes 32 --out OUT

Evaluates every kept checkpoint of RUN (RUN/checkpoints/<step>) on selection seeds (never
the reporting seeds: a curve is for choosing settings) at VLM interval 1, reads the
validation losses from RUN/metrics.jsonl, and writes OUT/learning_curve.json and
OUT/learning_curve.png (two panels: validation loss; pooled success with its 95 % Wilson
interval), and prints one table line per step and one JSON line. The checkpoints a run keeps
are its last `keep_last` and its best (TrainConfig), so a run meant for a curve sets
`--set keep_last=...` large enough.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from envs_mjx import runtime

runtime.setup()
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


def curve(run_dir: str, episodes: int, val_losses: dict[int, float], batch_size: int = 64, log=print) -> list[dict]:
    """One point per kept checkpoint, oldest first: {step, val_loss, successes, episodes,
    rate, ci95, per_task}; val_losses: {step: loss} (`validation_losses`). Raises E.EvalError
    on a bad run directory."""
    ckdir = os.path.join(run_dir, "checkpoints")
    steps = checkpoint.committed_steps(ckdir)
    if not steps:
        raise E.EvalError(f"no checkpoints under {ckdir!r}")
    points = []
    for step in steps:
        recs = E.evaluate(
            os.path.join(ckdir, str(step)),
            intervals=(1,),
            episodes=episodes,
            seed_range="selection",
            batch_size=batch_size,
            speed_calls=10,
            log=log,
        )
        per_task = {r["task"]: [int(r["successes"]), int(r["episodes"])] for r in recs}
        points.append({"step": step, "val_loss": val_losses.get(step), **pooled(recs), "per_task": per_task})
    return points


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
    try:
        losses = validation_losses(args.run)
        points = curve(args.run, args.episodes, losses, args.batch_size, log=lambda *_: None)
    except E.EvalError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "learning_curve.json"), "w") as f:
        json.dump({"run": os.path.abspath(args.run), "points": points, "val_losses": losses}, f, indent=1)
    title = args.title or os.path.basename(args.run.rstrip("/"))
    plot(points, os.path.join(args.out, "learning_curve.png"), title, losses)
    print(f"{'step':>6} {'val loss':>9} {'success':>9} {'95% CI':>14}")
    for q in points:
        v = f"{q['val_loss']:.3f}" if q["val_loss"] is not None else "-"
        print(f"{q['step']:>6} {v:>9} {q['successes']:>4}/{q['episodes']:<4} [{q['ci95'][0]:.2f}, {q['ci95'][1]:.2f}]")
    print(
        json.dumps(
            {
                "learning_curve": args.run,
                "points": [{k: q[k] for k in ("step", "val_loss", "successes", "episodes")} for q in points],
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
