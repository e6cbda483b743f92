"""Tests for envs_mjx.render: agreement with mujoco.mj_ray, golden image, jit/vmap/scan."""

import os

import numpy as np
import pytest

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from envs_mjx.render import make_renderer

GOLDEN = os.path.join(os.path.dirname(__file__), "golden", "render_golden.npz")
_TYPES = ("sphere", "capsule", "ellipsoid", "cylinder", "box")


def random_scene_xml(rng: np.random.Generator, n_geoms: int = 10) -> str:
    """Random primitives on free bodies + a finite plane, two cameras looking at the origin."""
    bodies = []
    for i in range(n_geoms):
        typ = _TYPES[i % len(_TYPES)]
        size = rng.uniform(0.03, 0.2, 3)
        pos = rng.uniform([-0.5, -0.5, 0.0], [0.5, 0.5, 0.6])
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        rgba = np.append(rng.uniform(0.1, 1.0, 3), 1.0)
        alpha_zero = " rgba='1 0 0 0'" if i == 3 else f" rgba='{' '.join(map(str, rgba))}'"
        group = " group='4'" if i == 5 else ""
        bodies.append(
            f"<body pos='{' '.join(map(str, pos))}' quat='{' '.join(map(str, quat))}'>"
            f"<geom type='{typ}' size='{' '.join(map(str, size))}'{alpha_zero}{group}/></body>"
        )
    cams = []
    for name in ("front", "wrist"):
        eye = rng.uniform([-1.5, -1.5, 0.4], [1.5, 1.5, 1.5])
        eye[:2] += np.sign(eye[:2]) * 0.5
        cams.append(
            f"<camera name='{name}' pos='{' '.join(map(str, eye))}' mode='targetbody' "
            f"target='target' fovy='{50 if name == 'front' else 70}'/>"
        )
    return f"""<mujoco><worldbody>
    <light pos='0 0 3' dir='0 0 -1' directional='true'/>
    <light pos='0.5 0.5 2' dir='0 0 -1' castshadow='true'/>
    <geom type='plane' size='1.2 0.9 0.1' rgba='0.6 0.6 0.6 1'/>
    <body name='target' pos='0 0 0.2'/>
    {''.join(cams)}{''.join(bodies)}
  </worldbody></mujoco>"""


def _forward(m):
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return d


def _mj_ray_image(m, d, renderer):
    """Native mj_ray per pixel: geom id [C, R] (-1 = miss), distance [C, R] (inf = miss)."""
    group = np.array([1, 1, 1, 0, 0, 0], np.uint8)
    rays = renderer.rays_cam.astype(np.float64)  # [C, R, 3]
    C, R = rays.shape[:2]
    ids = np.full((C, R), -1, np.int64)
    dist = np.full((C, R), np.inf)
    gid = np.zeros(1, np.int32)
    for c, cam in enumerate(renderer.cam_ids):
        pnt = d.cam_xpos[cam].copy()
        world = rays[c] @ d.cam_xmat[cam].reshape(3, 3).T
        assert np.allclose(np.linalg.norm(world, axis=-1), 1.0)
        for r in range(R):
            x = mujoco.mj_ray(m, d, pnt, world[r], group, 1, -1, gid)
            if x >= 0:
                ids[c, r], dist[c, r] = gid[0], x
    return ids, dist


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_mj_ray(seed):
    m = mujoco.MjModel.from_xml_string(random_scene_xml(np.random.default_rng(seed), 12))
    d = _forward(m)
    renderer = make_renderer(m, ("front", "wrist"), 32, 32)
    _, depth = jax.jit(renderer.render)(mjx.put_data(m, d))
    # which geom: recompute with the renderer's internals through the public depth + a
    # segmentation built by id-colouring geoms (unique colours per geom)
    ids_ref, dist_ref = _mj_ray_image(m, d, renderer)
    depth = np.asarray(depth).reshape(dist_ref.shape)
    seg = _segmentation(m, d, renderer)
    agree = seg == ids_ref
    print('agreement', agree.mean())
    assert agree.mean() >= 0.99, agree.mean()
    both = agree & (ids_ref >= 0)
    assert both.sum() > 0.2 * both.size  # the scene actually covers the image
    np.testing.assert_allclose(depth[both], dist_ref[both], atol=1e-3)
    assert np.all(np.isinf(depth[seg < 0])) and np.all(np.isfinite(depth[seg >= 0]))


def _segmentation(m, d, renderer):
    """Geom id per pixel from the renderer's tracer [C, R] (-1 = miss)."""
    data = mjx.put_data(m, d)

    @jax.jit
    def seg(data):
        pos, mat = renderer._geom_frames(data)
        t, idx = renderer._primary_hits(data, pos, mat, None)[:2]
        return jnp.where(jnp.isfinite(t), jnp.asarray(renderer.geom_ids)[idx], -1)

    return np.asarray(seg(data))


def golden_scene() -> mujoco.MjModel:
    """Small fixed scene (independent of the Panda assets) for the golden-image test."""
    return mujoco.MjModel.from_xml_string("""<mujoco><worldbody>
    <light pos='0.3 -0.3 2' dir='-0.1 0.1 -1' directional='true' diffuse='0.6 0.6 0.6'/>
    <light pos='-0.5 0.5 1.5' dir='0.3 -0.3 -1' diffuse='0.3 0.3 0.3' castshadow='true'/>
    <geom type='plane' size='0 0 0.1' rgba='0.7 0.7 0.65 1'/>
    <geom type='box' pos='0 0 0.05' size='0.05 0.05 0.05' euler='0 0 30' rgba='0.9 0.2 0.2 1'/>
    <geom type='sphere' pos='0.15 0.1 0.06' size='0.06' rgba='0.2 0.8 0.2 1'/>
    <geom type='capsule' pos='-0.15 0.1 0.04' size='0.04 0.08' euler='90 0 20' rgba='0.2 0.3 0.9 1'/>
    <geom type='cylinder' pos='-0.1 -0.15 0.05' size='0.05 0.05' rgba='0.9 0.8 0.1 1'/>
    <geom type='ellipsoid' pos='0.15 -0.12 0.04' size='0.07 0.04 0.04' euler='0 0 45' rgba='0.8 0.2 0.8 1'/>
    <camera name='front' pos='0 -0.7 0.5' xyaxes='1 0 0 0 0.6 0.8' fovy='45'/>
    <camera name='wrist' pos='0.0 0.0 0.45' xyaxes='1 0 0 0 1 0' fovy='45'/>
  </worldbody></mujoco>""")


def _render_golden(shadows):
    m = golden_scene()
    d = _forward(m)
    r = make_renderer(m, ("front", "wrist"), 48, 48, shadows=shadows)
    rgb, depth = jax.jit(r.render)(mjx.put_data(m, d))
    return np.asarray(rgb), np.asarray(depth)


def test_golden_image():
    rgb, depth = _render_golden(False)
    rgb_s, _ = _render_golden(True)
    if os.environ.get("UPDATE_GOLDEN") or not os.path.exists(GOLDEN):
        os.makedirs(os.path.dirname(GOLDEN), exist_ok=True)
        np.savez_compressed(GOLDEN, rgb=rgb, rgb_shadow=rgb_s, depth=depth)
        pytest.skip("golden image written")
    ref = np.load(GOLDEN)
    for got, want in ((rgb, ref["rgb"]), (rgb_s, ref["rgb_shadow"])):
        assert got.shape == want.shape and got.dtype == np.uint8
        same = np.all(got == want, -1).mean()
        assert same >= 0.999, same
        assert np.abs(got.astype(int) - want).max() <= 2
    fin = np.isfinite(ref["depth"])
    np.testing.assert_array_equal(np.isfinite(depth), fin)
    np.testing.assert_allclose(depth[fin], ref["depth"][fin], atol=1e-4)
    assert not np.array_equal(rgb, rgb_s)  # shadows change something


def test_jit_vmap_scan_and_rgba_override():
    m = golden_scene()
    r = make_renderer(m, ("front", "wrist"), 16, 16)
    data = mjx.put_data(m, _forward(m))
    B, T = 3, 2
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), data)
    rgba = jnp.broadcast_to(jnp.asarray(m.geom_rgba), (B, T, m.ngeom, 4))
    rgba = rgba.at[1, :, 1].set(jnp.array([0.0, 0.0, 1.0, 1.0]))  # box blue in env 1
    rgba = rgba.at[2, :, 1, 3].set(0.0)  # box hidden in env 2

    def episode(d, rgba_t):
        def step(carry, col):
            return carry, r.render(carry, col)

        return jax.lax.scan(step, d, rgba_t)[1]

    rgb, depth = jax.jit(jax.vmap(episode))(batch, rgba)
    assert rgb.shape == (B, T, 2, 16, 16, 3) and rgb.dtype == jnp.uint8
    assert depth.shape == (B, T, 2, 16, 16) and depth.dtype == jnp.float32
    rgb, depth = np.asarray(rgb), np.asarray(depth)
    ref_rgb, ref_depth = (np.asarray(x) for x in jax.jit(r.render)(data))
    np.testing.assert_array_equal(rgb[0, 0], ref_rgb)
    np.testing.assert_allclose(depth[0, 1], ref_depth, atol=1e-5)
    assert not np.array_equal(rgb[1, 0], ref_rgb)
    assert np.any(depth[2, 0] > ref_depth + 1e-3)  # hidden box: see the floor


def _hits(r):
    """jit(vmap) of the primary trace: (t [N, C, R], winner geom id [N, C, R], -1 = miss)."""

    def one(data, rgba):
        pos, mat = r._geom_frames(data)
        alive = rgba[jnp.asarray(r.geom_ids), 3] > 0
        t, idx = r._primary_hits(data, pos, mat, alive)[:2]
        return t, jnp.where(jnp.isfinite(t), jnp.asarray(r.geom_ids)[idx], -1)

    return jax.jit(jax.vmap(one))


def test_tile_culling_keeps_the_winners(seed=1):
    # Culled trace == full trace (winning geom per pixel, distance to float rounding, rgb), in
    # all three branches of the batch-level decision: culled with no overflow budget used,
    # overflowing tiles traced in full, and the whole batch traced in full; plus a hidden geom
    # and nested vmap. Random 12-primitive scenes, 32x32, tile 8.
    import dataclasses

    rng = np.random.default_rng(seed)
    m = mujoco.MjModel.from_xml_string(random_scene_xml(rng, 12))
    full = make_renderer(m, ("front", "wrist"), 32, 32)
    cull = make_renderer(m, ("front", "wrist"), 32, 32, cull_tile=8)
    assert full.cull_tile == 0 and cull.cull_tile == 8 and len(cull.cull_slots) == len(cull.groups)
    base = mjx.put_data(m, _forward(m))  # static bodies: move the geoms in the data directly
    datas = [
        base.replace(geom_xpos=base.geom_xpos + rng.normal(0, 0.05, base.geom_xpos.shape).astype(np.float32) * (i > 0))
        for i in range(4)
    ]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *datas)
    rgba = jnp.broadcast_to(jnp.asarray(full.geom_rgba), (4, m.ngeom, 4))
    rgba = rgba.at[1, int(full.geom_ids[-1]), 3].set(0.0)  # hidden in env 1
    t_ref, id_ref = (np.asarray(x) for x in _hits(full)(batch, rgba))
    rgb_ref = np.asarray(jax.jit(jax.vmap(full.render))(batch, rgba)[0])
    assert (id_ref >= 0).mean() > 0.2
    sizes = tuple(b - a for _, a, b in cull.groups)
    variants = {
        "calibrated": cull,
        "overflow tiles": dataclasses.replace(cull, cull_slots=(1,) * len(sizes), cull_budget=1.0),
        "whole batch": dataclasses.replace(cull, cull_slots=(1,) * len(sizes), cull_budget=1e-6),
    }
    for name, r in variants.items():
        t, ids = (np.asarray(x) for x in _hits(r)(batch, rgba))
        np.testing.assert_array_equal(ids, id_ref, err_msg=name)
        fin = id_ref >= 0
        np.testing.assert_allclose(t[fin], t_ref[fin], rtol=1e-4, atol=1e-5, err_msg=name)
        rgb = np.asarray(jax.jit(jax.vmap(r.render))(batch, rgba)[0])
        assert np.all(rgb == rgb_ref, -1).mean() >= 0.999, name
    # the calibrated slots really cull (fewer slots than geoms in some group) on this scene
    w = jax.vmap(
        lambda d: jnp.einsum(
            "cji,cgj->cgi",
            d.cam_xmat[cull.cam_ids].reshape(-1, 3, 3),
            cull._geom_frames(d)[0][None] - d.cam_xpos[cull.cam_ids][:, None],
        )
    )(batch)
    _, valid, _ = jax.vmap(cull._candidates)(w, jnp.ones((4, len(cull.geom_ids)), bool))
    assert sum(cull.cull_slots) < len(cull.geom_ids)
    assert np.asarray(valid).sum(-1).min() < len(cull.geom_ids)
    # nested vmap (2 x 2 envs) and a single unbatched env give the same images
    nested = jax.jit(jax.vmap(jax.vmap(cull.render)))(
        jax.tree.map(lambda x: x.reshape((2, 2) + x.shape[1:]), batch), rgba.reshape(2, 2, m.ngeom, 4)
    )[0]
    np.testing.assert_array_equal(
        np.asarray(nested).reshape(rgb_ref.shape), np.asarray(jax.jit(jax.vmap(cull.render))(batch, rgba)[0])
    )
    np.testing.assert_array_equal(
        np.asarray(jax.jit(cull.render)(datas[0], rgba[0])[0]),
        np.asarray(jax.jit(jax.vmap(cull.render))(batch, rgba)[0])[0],
    )


def test_cull_tile_must_divide_the_image():
    with pytest.raises(ValueError, match="must divide"):
        make_renderer(golden_scene(), ("front", "wrist"), 30, 30, cull_tile=8)
