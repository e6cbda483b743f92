"""Throughput of envs_mjx.render on a tabletop scene.

    python bench/render_throughput.py --batch 64 --size 64 --json out.json

Images/s counts each camera image (front + wrist) as one image. Uses the Panda scene
(envs_mjx.panda) when envs_mjx.env is importable, else a built-in ~30-primitive scene
(primitive arm, table, cubes). The batch of envs gets random arm configurations; only
rendering is timed (jit(vmap(render)) on pre-computed mjx.Data).
"""

import argparse
import json
import time

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx.render import drawn_geoms, make_renderer


def builtin_scene_xml() -> str:
    """~30 primitive geoms: floor, table, 7-link capsule/cylinder arm, gripper, cubes."""
    links = ""
    close = ""
    for i in range(7):
        axis = "0 0 1" if i % 2 == 0 else "0 1 0"
        links += (
            f"<body name='link{i}' pos='0 0 {0.12 if i else 0.05}'>"
            f"<joint name='j{i}' axis='{axis}' range='-2 2'/>"
            f"<geom type='capsule' size='0.045 0.05' pos='0 0 0.05' rgba='0.9 0.9 0.9 1'/>"
            f"<geom type='cylinder' size='0.05 0.02' pos='0 0 0.11' rgba='0.2 0.2 0.2 1'/>"
        )
        close += "</body>"
    hand = (
        "<body name='hand' pos='0 0 0.14'>"
        "<geom type='box' size='0.02 0.09 0.02' rgba='0.9 0.9 0.9 1'/>"
        "<geom type='box' size='0.01 0.01 0.03' pos='0 0.04 0.05' rgba='0.3 0.3 0.3 1'/>"
        "<geom type='box' size='0.01 0.01 0.03' pos='0 -0.04 0.05' rgba='0.3 0.3 0.3 1'/>"
        "<geom type='sphere' size='0.025' pos='0 0 -0.03' rgba='0.9 0.9 0.9 1'/>"
        "<camera name='wrist' pos='0.06 0 0.02' xyaxes='0 -1 0 1 0 0' fovy='58'/>"
        "</body>"
    )
    cubes = ""
    rng = np.random.default_rng(0)
    for i in range(8):
        x, y = rng.uniform([0.3, -0.3], [0.7, 0.3])
        col = " ".join(map(str, rng.uniform(0.1, 1, 3)))
        typ = ("box", "sphere", "cylinder", "ellipsoid")[i % 4]
        cubes += (
            f"<body pos='{x} {y} 0.03'><freejoint/><geom type='{typ}' size='0.025 0.025 0.025' rgba='{col} 1'/></body>"
        )
    return f"""<mujoco><default><geom contype='0' conaffinity='0'/></default><worldbody>
    <light pos='0.5 0 2' dir='0 0 -1' directional='true' diffuse='0.5 0.5 0.5'/>
    <light pos='1 0.5 1.5' dir='-0.5 -0.3 -1' diffuse='0.3 0.3 0.3' castshadow='true'/>
    <geom name='floor' type='plane' pos='0 0 -0.75' size='0 0 0.25' rgba='0.4 0.4 0.4 1'/>
    <geom name='table' type='box' pos='0.5 0 -0.02' size='0.6 0.7 0.02' rgba='0.6 0.5 0.4 1'/>
    <geom type='box' pos='0.5 0.65 -0.4' size='0.02 0.02 0.36' rgba='0.4 0.3 0.2 1'/>
    <geom type='box' pos='0.5 -0.65 -0.4' size='0.02 0.02 0.36' rgba='0.4 0.3 0.2 1'/>
    <geom name='backdrop' type='box' pos='-0.4 0 0.5' size='0.02 1.2 0.8' rgba='0.7 0.75 0.8 1'/>
    <camera name='front' pos='1.3 0 0.7' xyaxes='0 1 0 -0.5 0 0.86' fovy='58'/>
    <geom type='cylinder' size='0.08 0.03' pos='0 0 0.03' rgba='0.2 0.2 0.2 1'/>
    {links}{hand}{close}{cubes}
  </worldbody></mujoco>"""


def load_scene(which="auto"):
    if which == "builtin":
        return mujoco.MjModel.from_xml_string(builtin_scene_xml()), "builtin"
    try:
        import envs_mjx.env  # noqa: F401
        from envs_mjx import panda

        return panda.load_model(), "panda"
    except Exception:  # the Panda env is being written in parallel; fall back
        if which == "panda":
            raise
        return mujoco.MjModel.from_xml_string(builtin_scene_xml()), "builtin"


def batched_data(m, batch, seed=0):
    """mjx.Data of `batch` random joint configurations, built on the device in one vmapped
    mjx.forward (a host loop of put_data calls takes minutes at 4096 envs on a GPU)."""
    rng = np.random.default_rng(seed)
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    hinge = (m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE) & (hi > lo)
    qpos = np.tile(m.qpos0, (batch, 1))
    adr = m.jnt_qposadr[hinge]
    qpos[:, adr] = rng.uniform(lo[hinge], hi[hinge], (batch, int(hinge.sum()))) * 0.5
    mx = mjx.put_model(m)
    d0 = mjx.make_data(mx)
    fwd = jax.jit(jax.vmap(lambda q: mjx.forward(mx, d0.replace(qpos=q))))
    return jax.block_until_ready(fwd(jnp.asarray(qpos, jnp.float32)))


def _loadavg():
    try:
        import os

        return os.getloadavg()[0]
    except OSError:
        return None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--shadows", action="store_true")
    ap.add_argument("--iters", type=int, default=0, help="0: run for ~--seconds")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--json", default="")
    ap.add_argument("--scene", choices=("auto", "panda", "builtin"), default="auto")
    ap.add_argument("--cull-tile", type=int, default=0, help="tile culling tile size (0 = off)")
    args = ap.parse_args()

    m, scene = load_scene(args.scene)
    renderer = make_renderer(
        m, ("front", "wrist"), args.size, args.size, shadows=args.shadows, cull_tile=args.cull_tile
    )
    data = batched_data(m, args.batch)
    rgba = jnp.broadcast_to(jnp.asarray(renderer.geom_rgba), (args.batch, m.ngeom, 4))
    fn = jax.jit(jax.vmap(renderer.render))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(data, rgba))
    compile_s = time.perf_counter() - t0

    # Per-call wall and process CPU time; the min is the least contended call (the CPU is
    # often shared), the CPU time says what the work costs independent of contention.
    walls, cpus = [], []
    t0 = time.perf_counter()
    while (len(walls) < args.iters) if args.iters else (time.perf_counter() - t0 < args.seconds or len(walls) < 2):
        w, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(data, rgba))
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    n = len(walls)
    dt = float(np.mean(walls))
    n_cams = len(renderer.cam_ids)
    res = dict(
        scene=scene,
        backend=jax.default_backend(),
        device=str(jax.devices()[0]),
        batch=args.batch,
        size=args.size,
        shadows=args.shadows,
        n_cams=n_cams,
        cull_tile=args.cull_tile,
        cull_slots=list(renderer.cull_slots),
        n_geoms_drawn=int(drawn_geoms(m).sum()),
        ngeom=int(m.ngeom),
        seconds_per_call=dt,
        images_per_s=args.batch * n_cams / dt,
        env_frames_per_s=args.batch / dt,
        compile_s=compile_s,
        iters=n,
        min_seconds_per_call=min(walls),
        images_per_s_best=args.batch * n_cams / min(walls),
        cpu_seconds_per_call=float(np.median(cpus)),
        images_per_cpu_second=args.batch * n_cams / float(np.median(cpus)),
        load_avg_1min=_loadavg(),
    )
    print(json.dumps(res))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
