"""Record scripted-expert demos into the chunked HDF5 container (envs_mjx/recording.py).

    python -m envs_mjx.record --tasks all --episodes-per-task 50 --split seen --out DIR
    python -m envs_mjx.record --tasks reach,button,push --episodes-per-task 1000,push=4000 --out DIR
    python -m envs_mjx.record --gif DIR --out docs/demos        # export GIFs of a dataset

Attempt i of a task uses seed `--seed-base + i` (default `seeds.DEMO_SEED_BASE`), in batches
of --batch envs; successful episodes are kept until the task has --episodes-per-task of them
(one count for every task, or N,FAMILY=M,... for more of some families).
A killed run leaves only whole shards, and a rerun of the same command skips them; the same
command gives the same bytes.
"""

from __future__ import annotations

import argparse
import sys
import time

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
from envs_mjx import dataset as ds
from envs_mjx import seeds
from envs_mjx._paths import dir_problem
from envs_mjx.console import add_verbosity_args, apply_verbosity
from envs_mjx.env import EnvConfig
from envs_mjx.panda import FRONT_VIEWS
from envs_mjx.recording import export_gifs, record
from envs_mjx.tasks import SPLITS, episode_counts, resolve_tasks


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="all", help="'all' or comma list, e.g. button,pick_place/red/green")
    p.add_argument(
        "--episodes-per-task",
        default="50",
        help="successful episodes per task: N, or N,FAMILY=M,... for M of FAMILY's tasks (default 50)",
    )
    p.add_argument("--split", default="seen", choices=SPLITS)
    p.add_argument("--out", required=True)
    p.add_argument("--batch", type=int, default=16, help="envs per jitted batch (= attempts per shard)")
    p.add_argument("--seed-base", type=int, default=seeds.DEMO_SEED_BASE)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--gif", default=None, metavar="DATA_DIR", help="export GIFs of DATA_DIR into --out instead")
    p.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help="DART noise: std (m) added to the executed expert Δxyz; labels stay clean (default 0)",
    )
    p.add_argument(
        "--instructions",
        default="train",
        choices=("train", "colour"),
        help="instruction set: 'train' (the families' templates, default) or 'colour' (the bare goal colour "
        "words: the target given); held-out paraphrases are never recorded",
    )
    p.add_argument(
        "--front-view",
        default="scene",
        choices=tuple(FRONT_VIEWS),
        help="the front camera's pose: 'scene' (robot, table and backdrop; default) or 'table' (closer: "
        "the workspace fills the image)",
    )
    p.add_argument(
        "--scene-jitter",
        type=float,
        default=0.0,
        help="domain randomisation: per-episode uniform offset (at most 0.08) on each RGB channel of the "
        "seen table, floor and backdrop colours; object colours unchanged (default 0)",
    )
    p.add_argument("--no-progress", action="store_true")
    add_verbosity_args(p)
    a = p.parse_args(argv)
    if problem := dir_problem(a.out):
        print(f"error: --out {a.out}: {problem}", file=sys.stderr)
        return 2
    apply_verbosity(a)
    runtime.enable_compilation_cache()  # a second recording reuses the compiled expert rollouts
    try:
        if a.gif:
            for path in export_gifs(a.gif, a.out):
                print(path)
            return 0
        tasks = resolve_tasks(a.tasks)
        episode_counts(tasks, a.episodes_per_task, "--episodes-per-task")  # bad counts: before any work
        t0 = time.time()
        meta = record(
            tasks,
            a.episodes_per_task,
            a.split,
            a.out,
            a.batch,
            a.seed_base,
            EnvConfig(
                image_size=a.image_size,
                instructions=a.instructions,
                front_view=a.front_view,
                scene_jitter=a.scene_jitter,
            ),
            progress=not (a.no_progress or a.quiet),
            action_noise=a.action_noise,
            log=None if a.quiet else print,
        )
    except (ValueError, ds.DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(
        f"{meta['n_episodes']} episodes, {meta['n_steps']} steps in {len(meta['shards'])} shards "
        f"-> {a.out} ({time.time() - t0:.0f} s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
