"""Render a short scripted-expert episode of a small batch: a GIF and a PNG grid.

    python -m envs_mjx.demo --out DIR [--task reach] [--split seen] [--batch 4] [--steps 30]

Writes DIR/episode.gif (rows = envs, columns = cameras, upscaled) and DIR/grid.png (first
and last frame of every env, both cameras), and prints the instructions and successes.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
import jax
import numpy as np

from envs_mjx._paths import dir_problem
from envs_mjx.env import EnvConfig, make_env
from envs_mjx.tasks import SPLITS, parse_task


def _tile(frames: np.ndarray, scale: int) -> np.ndarray:
    """frames uint8 [B, C, H, W, 3] -> [B*H*s, C*W*s, 3] with 1-px separators."""
    b, c, h, w, _ = frames.shape
    f = frames.repeat(scale, 2).repeat(scale, 3)
    f = np.pad(f, ((0, 0), (0, 0), (0, 1), (0, 1), (0, 0)), constant_values=255)
    return f.transpose(0, 2, 1, 3, 4).reshape(b * (h * scale + 1), c * (w * scale + 1), 3)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--task", default="reach")
    p.add_argument("--split", default="seen", choices=SPLITS)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scale", type=int, default=3, help="upscaling of the saved images")
    a = p.parse_args(argv)
    if a.batch < 1 or a.steps < 1 or a.scale < 1:
        p.error("--batch, --steps and --scale must be >= 1")
    if problem := dir_problem(a.out):
        p.error(f"--out {a.out}: {problem}")
    try:
        cfg = EnvConfig(image_size=a.size)
        parse_task(a.task)
    except ValueError as e:
        p.error(str(e).splitlines()[0])
    import imageio.v2 as imageio

    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    env = make_env(a.task, a.split, cfg)
    keys = jax.random.split(jax.random.PRNGKey(a.seed), a.batch)
    t0 = time.time()
    episode = jax.vmap(lambda k: env.expert_episode(k, lambda s, _a, _s2: s.obs, n_steps=a.steps))
    final, obs = jax.jit(episode)(keys)
    jax.block_until_ready(final)
    print(f"compiled + ran {a.batch} x {a.steps} steps in {time.time() - t0:.1f} s")
    cams = env.cfg.cameras
    imgs = np.stack([np.asarray(obs[c]) for c in cams], axis=2)  # [B, T, C, H, W, 3]
    frames = [_tile(imgs[:, t], a.scale) for t in range(imgs.shape[1])]
    imageio.mimsave(out / "episode.gif", frames, duration=env.cfg.ctrl_dt * 1000 * 2, loop=0)
    first_last = np.concatenate([imgs[:, 0], imgs[:, -1]], axis=1)  # [B, 2C, H, W, 3]
    imageio.imwrite(out / "grid.png", _tile(first_last, a.scale))
    info = jax.tree_util.tree_map(np.asarray, final.info)
    for i in range(a.batch):
        inst = env.instruction(jax.tree_util.tree_map(lambda x: x[i], info), i)
        print(f"env {i}: {inst!r:45s} success={bool(final.success[i])} steps={int(final.step_count[i])}")
    print(f"wrote {out / 'episode.gif'} and {out / 'grid.png'} (columns: {', '.join(cams)}; grid: first | last)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
