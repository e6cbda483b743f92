"""Run the scripted experts batched (physics only, no rendering) and report success per task.

    python -m envs_mjx.check_experts --episodes 200 --json PATH [--tasks all] [--split seen]

Episode i of a task uses seed `--seed-base + i` (key = `dataset.episode_key(seed)`), the
same keys `envs_mjx.record` uses, so a seed that succeeds here is recorded there. Writes
{task: {"success_rate", "mean_length", "episodes", "seconds"}} to --json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
import jax
import numpy as np

from envs_mjx import dataset, seeds
from envs_mjx._paths import file_problem
from envs_mjx.env import EnvConfig, make_env
from envs_mjx.tasks import SPLITS, resolve_tasks


def check_task(task: str, split: str, episodes: int, batch: int, seed_base: int, cfg: EnvConfig | None = None) -> dict:
    env = make_env(task, split, cfg or EnvConfig(render=False))

    def outcome(keys):  # expert episodes -> (success bool [B], length int32 [B])
        s, _ = env.expert_batch(keys, until_done=True)
        return s.success, s.step_count

    run = jax.jit(outcome)
    succ, length = [], []
    t0 = time.time()
    for start in range(0, episodes, batch):
        seeds = np.arange(start, min(start + batch, episodes)) + seed_base
        n = len(seeds)
        keys = dataset.episode_keys(np.pad(seeds, (0, batch - n), mode="edge"))
        s, ln = jax.device_get(run(keys))
        succ.append(s[:n])
        length.append(ln[:n])
    succ, length = np.concatenate(succ), np.concatenate(length)
    return {
        "success_rate": float(succ.mean()),
        "mean_length": float(length.mean()),
        "episodes": int(episodes),
        "seconds": round(time.time() - t0, 2),
        "failed_seeds": [int(x) for x in (np.arange(episodes) + seed_base)[~succ][:20]],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--tasks", default="all", help="'all' or comma list, e.g. button,pick_place/red/green")
    p.add_argument("--split", default="seen", choices=SPLITS)
    p.add_argument("--batch", type=int, default=50, help="envs per jitted batch")
    p.add_argument("--seed-base", type=int, default=seeds.DEMO_SEED_BASE)
    p.add_argument("--json", default=None, help="write results here")
    p.add_argument("--min-success", type=float, default=0.0, help="exit 1 if any task is below")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.batch < 1:
        p.error("--episodes and --batch must be >= 1")
    if not 0.0 <= a.min_success <= 1.0:
        p.error(f"--min-success {a.min_success}: want a success rate in [0, 1]")
    if a.json and (problem := file_problem(a.json)):
        p.error(f"--json {a.json}: {problem}")
    try:
        seeds.check_demo_seeds(a.seed_base, a.episodes)
    except seeds.SeedError as e:
        p.error(str(e))
    try:
        tasks = resolve_tasks(a.tasks)
    except ValueError as e:
        p.error(str(e))
    results = {}
    for t in tasks:
        r = check_task(t, a.split, a.episodes, min(a.batch, a.episodes), a.seed_base)
        results[t] = r
        print(
            f"{t:24s} {a.split:13s} success {r['success_rate']:6.1%}  mean length {r['mean_length']:6.1f}"
            f"  ({r['seconds']:.0f} s)",
            flush=True,
        )
    if a.json:
        os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
        with open(a.json, "w") as f:
            json.dump(
                {"split": a.split, "episodes": a.episodes, "seed_base": a.seed_base, "tasks": results}, f, indent=2
            )
    bad = [t for t, r in results.items() if r["success_rate"] < a.min_success]
    if bad:
        print(f"below --min-success {a.min_success}: {', '.join(bad)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
