"""Same pixels on CPU and GPU: render fixed random Panda-scene states, save or compare.

    python bench/render_parity.py --save cpu.npz            # on one backend
    python bench/render_parity.py --save gpu.npz            # on the other
    python bench/render_parity.py --compare cpu.npz gpu.npz # prints JSON: identical-pixel fraction

The states are a deterministic function of --seed (random joint angles and object
positions through mujoco.mj_forward on the host, float64 -> float32), so both backends
render exactly the same inputs; only the renderer runs on the device.
"""

import argparse
import json
import sys

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
import jax
import numpy as np


def render_states(n: int, size: int, seed: int, shadows: bool, cull_tile: int = 0) -> np.ndarray:
    import mujoco
    from mujoco import mjx

    from envs_mjx.env import EnvConfig, make_env
    from envs_mjx.render import make_renderer

    env = make_env("reach", "seen", EnvConfig(image_size=size, render=False))
    m = env.mj_model
    renderer = make_renderer(
        m, camera_names=("front", "wrist"), height=size, width=size, shadows=shadows, cull_tile=cull_tile
    )
    rng = np.random.default_rng(seed)
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    datas = []
    for _ in range(n):
        d = mujoco.MjData(m)
        rng.uniform(-1, 1, m.nq)  # unused draw: keeps the benchmark's joint configurations
        limited = m.jnt_limited.astype(bool)
        for j in range(m.njnt):
            adr = m.jnt_qposadr[j]
            if limited[j] and m.jnt_type[j] in (2, 3):  # slide / hinge
                d.qpos[adr] = rng.uniform(lo[j], hi[j])
        mujoco.mj_forward(m, d)
        datas.append(mjx.put_data(m, d))
    batch = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *datas)
    rgb, _ = jax.jit(jax.vmap(renderer.render))(batch)
    return np.asarray(rgb)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--save", help="render and save uint8 images [N, cams, H, W, 3] to this .npz")
    p.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two saved .npz files")
    p.add_argument("--n", type=int, default=16)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--shadows", action="store_true")
    p.add_argument("--cull-tile", type=int, default=0, help="tile culling tile size (0 = off)")
    a = p.parse_args(argv)
    if a.compare:
        x, y = (np.load(f)["rgb"] for f in a.compare)
        if x.shape != y.shape:
            sys.exit(f"render_parity: shapes differ {x.shape} vs {y.shape}; render both with the same --n/--size")
        same = np.all(x == y, axis=-1)
        out = {
            "pixels": int(same.size),
            "identical_fraction": float(same.mean()),
            "max_abs_diff": int(np.abs(x.astype(int) - y.astype(int)).max()),
        }
        print(json.dumps(out))
        return out
    if not a.save:
        sys.exit("render_parity: give --save PATH or --compare A B")
    rgb = render_states(a.n, a.size, a.seed, a.shadows, a.cull_tile)
    np.savez_compressed(a.save, rgb=rgb, backend=jax.default_backend(), device=jax.devices()[0].device_kind)
    print(json.dumps({"saved": a.save, "shape": list(rgb.shape), "backend": jax.default_backend()}))


if __name__ == "__main__":
    main()
