"""Pure-JAX ray-cast camera renderer for MJX scenes.

    renderer = make_renderer(mj_model, camera_names=("front", "wrist"), height=64, width=64)
    rgb, depth = renderer.render(data)            # one env: uint8 [C,H,W,3], float32 [C,H,W]
    rgb, depth = jax.vmap(renderer.render)(batched_data, batched_rgba)   # many envs

Everything that depends only on the model (camera rays in the camera frame, which geoms are
drawn, geom types/sizes, lights) is computed once in numpy by `make_renderer`; `render` is a
pure function of `mjx.Data` (and an optional per-geom colour override), so it works under
jit, vmap and lax.scan, on CPU and GPU.

Formulation (what XLA fuses well): geoms are grouped by type at build time. For each type the
intersection of every (camera, pixel ray, geom) triple is one broadcasted elementwise
expression in the geom's local frame, immediately min-reduced over that type's geoms (XLA fuses
producer + reduction, so the [C, R, G] distances are never materialised). The per-type winners
are then combined, and only the winning geom is shaded (normal, colour, lights) per pixel.

Performance notes (XLA:CPU, measured with bench/render_throughput.py):
- jnp.argmin over geoms (a variadic value+index reduce) was 6x slower than all the
  intersection math; the winner index is a second plain min-reduce instead (same result).
- A dynamic per-(ray, geom) visibility mask (geom_rgba alpha 0) made the fused loop ~9x
  slower; hidden geoms are instead moved out of every camera ray's reach through their
  per-(camera, geom) frame (exact). Shadow rays still use the per-pair mask (optional path).
- Per-pixel work is structure-of-arrays ([C, R] per component); [..., 3] minor axes and
  per-pixel 3x3 einsums (tiny batched dots) were several times slower.
- Tile culling (optional, `cull_tile` px tiles, off by default): each tile of each camera is a
  cone holding its pixel rays; a drawn geom is a candidate for the tile when its bounding
  sphere meets the cone (conservative, with margin). Camera rays are traced only against K
  candidate slots per geom type group ([C, T, K, P] instead of [C, G, R]); the Ks are
  calibrated in `make_renderer` on seeded joint configurations around qpos0 (the smallest
  total with at most `cull_target` of tiles overflowing). Overflowing tiles are traced against
  all geoms (a static budget of `cull_budget` of the batch's tiles, gathered across the
  batch); a batch over the budget is traced in full (`lax.cond`). So the pixels are those of
  the full trace, up to float rounding: the [C, T, K, P] layout fuses differently from [C, G,
  R], so hit distances can differ in the last bits (measured <= 1.2e-5 m) and a pixel in ~10^5
  may round to a neighbouring colour; the winning geom never changed. Under vmap a per-env
  `lax.cond` would become a select and run both branches, so the trace is a
  `jax.custom_batching.custom_vmap` whose batching rule makes that decision once for the whole
  (flattened) batch. Shadow rays are not culled. On the Panda scene the calibration keeps 16
  of 22 geoms as slots (the wrist camera sits inside the hand) and culling is within noise of
  the full trace on CPU (BENCHMARKS.md), hence off by default.

Conventions / choices:
- Camera: MuJoCo convention, looks along -z of cam_xmat, +y up, vertical field of view
  `cam_fovy` (per camera), square pixels, pixel centres at (i + 0.5, j + 0.5). Row 0 is
  the top row.
- depth: Euclidean distance from the camera centre along the pixel ray (metres), `inf` where
  the ray hits nothing.
- Geoms drawn: model rgba alpha > 0 (material rgba if the geom uses a material and has the
  default rgba), geom group < 3 (MuJoCo's default visible groups 0, 1, 2), and a supported type.
  With `geom_rgba` given, geoms whose override alpha is 0 are skipped as well.
- Planes match `mujoco.mj_ray`: one-sided (visible only from their +z side) and finite when
  size x / y > 0 (|x| <= size_x, |y| <= size_y), infinite along an axis whose size is 0.
  They get a checkerboard of cell size `size[2]` (MuJoCo's grid spacing) if > 0.
- Meshes are drawn as their bounding box (`geom_aabb`); height fields and SDFs are not drawn.
- Lighting: ambient + Lambert diffuse, per MuJoCo light (directional, point and spot with
  cutoff/exponent, attenuation) plus the model's headlight (directional along the view
  direction, no shadow). Lights attached to moving bodies follow their body (light_mode
  tracking variants are treated as fixed to the body). Specular, emission, textures,
  reflections and transparency are ignored. Back faces are lit like front faces.
- shadows=True: one hard shadow ray per pixel per light with castshadow, against all drawn
  geoms.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.custom_batching import custom_vmap

_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
_MESH = int(mujoco.mjtGeom.mjGEOM_MESH)
_DRAWN_TYPES = (_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX)

_LIGHT_SPOT = int(mujoco.mjtLightType.mjLIGHT_SPOT)
_LIGHT_DIRECTIONAL = int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)

BACKGROUND_RGB = (0.12, 0.12, 0.14)
_VISIBLE_GROUPS = 3  # MuJoCo's default mjvOption shows geom groups 0, 1, 2
_SHADOW_EPS = 1e-4  # shadow ray origin offset along the normal (metres)
_INF = np.float32(np.inf)
# Full f32 for the few small matrix products: on GPUs XLA's default f32 dot may use TF32
# (10-bit mantissa), which would change pixels and break CPU/GPU agreement.
_einsum = functools.partial(jnp.einsum, precision=jax.lax.Precision.HIGHEST)


# ----------------------------------------------------------------------------------------
# Ray / primitive intersections in the geom's local frame, structure-of-arrays:
# o = (ox, oy, oz), d = (dx, dy, dz), s = (sx, sy, sz): arrays broadcastable to [..., G, R]
# (rays on the minor axis so XLA vectorises over rays). d need not be unit length: t is in
# units of |d|. Each returns t [..., G, R]: nearest hit with t >= 0, inf on a miss.
# ----------------------------------------------------------------------------------------


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _roots(a, b, c):
    """Roots t0 <= t1 of a t^2 + 2 b t + c = 0 (a > 0), both inf if there are none."""
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    inv_a = 1.0 / a
    real = disc >= 0
    return jnp.where(real, (-b - sq) * inv_a, _INF), jnp.where(real, (-b + sq) * inv_a, _INF)


def _nearest_root(a, b, c):
    """Smallest root >= 0 of a t^2 + 2 b t + c = 0 (inf if none)."""
    t0, t1 = _roots(a, b, c)
    return jnp.where(t0 >= 0, t0, jnp.where(t1 >= 0, t1, _INF))


def _hit_plane(o, d, s):
    dz = jnp.where(d[2] < 0, d[2], -1.0)
    t = -o[2] / dz
    x = o[0] + t * d[0]
    y = o[1] + t * d[1]
    inside = ((s[0] <= 0) | (jnp.abs(x) <= s[0])) & ((s[1] <= 0) | (jnp.abs(y) <= s[1]))
    return jnp.where((d[2] < 0) & (t >= 0) & inside, t, _INF)


def _hit_sphere(o, d, s):
    return _nearest_root(_dot(d, d), _dot(o, d), _dot(o, o) - s[0] * s[0])


def _hit_ellipsoid(o, d, s):
    inv = [1.0 / s[i] for i in range(3)]
    os_ = [o[i] * inv[i] for i in range(3)]
    ds = [d[i] * inv[i] for i in range(3)]
    return _nearest_root(_dot(ds, ds), _dot(os_, ds), _dot(os_, os_) - 1.0)


def _hit_side(o, d, r, h):
    """Lateral surface of the z-aligned cylinder of radius r, half-height h."""
    a = d[0] * d[0] + d[1] * d[1]
    b = o[0] * d[0] + o[1] * d[1]
    c = o[0] * o[0] + o[1] * o[1] - r * r
    a_safe = jnp.maximum(a, 1e-12)
    disc = b * b - a_safe * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    inv_a = 1.0 / a_safe
    t0 = (-b - sq) * inv_a
    t1 = (-b + sq) * inv_a
    ok0 = (t0 >= 0) & (jnp.abs(o[2] + t0 * d[2]) <= h)
    ok1 = (t1 >= 0) & (jnp.abs(o[2] + t1 * d[2]) <= h)
    t = jnp.where(ok0, t0, jnp.where(ok1, t1, _INF))
    return jnp.where((disc >= 0) & (a > 1e-12), t, _INF)


def _hit_capsule(o, d, s):
    r, h = s[0], s[1]
    t = _hit_side(o, d, r, h)
    a = _dot(d, d)
    b0 = _dot(o, d)
    c0 = _dot(o, o) - r * r + h * h
    for sgn in (1.0, -1.0):  # end spheres centred at z = +-h
        # Only an end sphere's outer hemisphere is capsule surface, so both roots are tried (as
        # MuJoCo does): from inside the capsule the near root lies on the inner hemisphere.
        for tr in _roots(a, b0 - sgn * h * d[2], c0 - 2.0 * sgn * h * o[2]):
            outer = sgn * (o[2] + tr * d[2]) >= h
            t = jnp.minimum(t, jnp.where((tr >= 0) & outer, tr, _INF))
    return t


def _hit_cylinder(o, d, s):
    r, h = s[0], s[1]
    t = _hit_side(o, d, r, h)
    inv_dz = 1.0 / jnp.where(jnp.abs(d[2]) > 1e-12, d[2], 1e-12)
    for sgn in (1.0, -1.0):  # end caps at z = +-h
        tc = (sgn * h - o[2]) * inv_dz
        x = o[0] + tc * d[0]
        y = o[1] + tc * d[1]
        ok = (tc >= 0) & (x * x + y * y <= r * r)
        t = jnp.minimum(t, jnp.where(ok, tc, _INF))
    return t


def _hit_box(o, d, s):
    tmin, tmax = None, None
    for i in range(3):
        inv = 1.0 / jnp.where(jnp.abs(d[i]) > 1e-12, d[i], 1e-12)
        ta = (-s[i] - o[i]) * inv
        tb = (s[i] - o[i]) * inv
        lo, hi = jnp.minimum(ta, tb), jnp.maximum(ta, tb)
        tmin = lo if tmin is None else jnp.maximum(tmin, lo)
        tmax = hi if tmax is None else jnp.minimum(tmax, hi)
    t = jnp.where(tmin >= 0, tmin, tmax)
    return jnp.where((tmax >= tmin) & (tmax >= 0), t, _INF)


_HIT = {
    _PLANE: _hit_plane,
    _SPHERE: _hit_sphere,
    _CAPSULE: _hit_capsule,
    _ELLIPSOID: _hit_ellipsoid,
    _CYLINDER: _hit_cylinder,
    _BOX: _hit_box,
}


# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Renderer:
    """Static, model-derived data; `render` is a pure jittable function of mjx.Data.

    All fields are numpy arrays / Python scalars (no pytree leaves), so a Renderer can be closed
    over or passed as a static argument.
    """

    camera_names: tuple[str, ...]
    height: int
    width: int
    shadows: bool
    cam_ids: np.ndarray  # int32 [C]
    rays_cam: np.ndarray  # float32 [C, H*W, 3] unit ray directions in the camera frame
    ray_uv: np.ndarray  # float32 [C, H*W, 2] unnormalised camera ray = (u, v, -1)
    ray_norm: np.ndarray  # float32 [C, H*W] |(u, v, -1)|
    geom_ids: np.ndarray  # int32 [Gd] drawn geoms, grouped by type (order of `groups`)
    groups: tuple[tuple[int, int, int], ...]  # (geom type, start, stop) into geom_ids
    geom_type: np.ndarray  # int32 [Gd]
    geom_size: np.ndarray  # float32 [Gd, 3] (meshes: aabb half sizes)
    geom_offset: np.ndarray  # float32 [Gd, 3] local centre offset (meshes: aabb centre)
    geom_rgba: np.ndarray  # float32 [ngeom, 4] model colours (material-resolved)
    checker: np.ndarray  # float32 [Gd] checker cell size (0 = flat)
    light_body: np.ndarray  # int32 [L]
    light_pos: np.ndarray  # float32 [L, 3] in the body frame
    light_dir: np.ndarray  # float32 [L, 3] in the body frame
    light_type: np.ndarray  # int32 [L]
    light_ambient: np.ndarray  # float32 [L, 3]
    light_diffuse: np.ndarray  # float32 [L, 3]
    light_atten: np.ndarray  # float32 [L, 3]
    light_cos_cutoff: np.ndarray  # float32 [L]
    light_exponent: np.ndarray  # float32 [L]
    light_shadow: np.ndarray  # bool [L]
    head_ambient: np.ndarray  # float32 [3] (zeros if the headlight is off)
    head_diffuse: np.ndarray  # float32 [3]
    # tile culling (cull_tile 0 = off): T tiles of P = cull_tile^2 pixels per camera
    cull_tile: int = 0
    cull_slots: tuple[int, ...] = ()  # candidate slots K per entry of `groups`
    cull_budget: float = 0.1  # fraction of a batch's tiles that may be traced in full
    geom_radius: np.ndarray | None = None  # float32 [Gd] bounding-sphere radius (inf: planes)
    tile_uv: np.ndarray | None = None  # float32 [C, T, P, 2] ray_uv in tile order
    tile_axis: np.ndarray | None = None  # float32 [C, T, 3] unit cone axis (camera frame)
    tile_half_angle: np.ndarray | None = None  # float32 [C, T] cone half angle incl. margin
    tile_inverse: np.ndarray | None = None  # int32 [H*W]: ray r is element tile_inverse[r] of T*P

    # -- geometry --------------------------------------------------------------------------

    def _geom_frames(self, data):
        """World pose of drawn geoms: centre [Gd, 3] (with local offset), rotation [Gd, 3, 3]."""
        pos = data.geom_xpos[self.geom_ids]
        mat = data.geom_xmat[self.geom_ids].reshape(-1, 3, 3)
        pos = pos + _einsum("gij,gj->gi", mat, self.geom_offset)
        return pos, mat

    def _trace(self, local_rays, alive, any_hit_within=None):
        """Nearest hit of rays against all drawn geoms.

        local_rays(start, stop) -> (o, d): component triples broadcastable to [..., G, R], the
        rays in the local frames of drawn geoms start:stop. alive: bool [Gd] dynamic mask or
        None (all drawn).
        Returns (t [..., R] in units of |d|, index into geom_ids [..., R] int32), or, with
        any_hit_within [..., R] given, bool [..., R]: some geom is hit at 0 <= t < any_hit_within.
        """
        best_t, best_i = None, None
        for gtype, start, stop in self.groups:
            o, d = local_rays(start, stop)
            size = [self.geom_size[start:stop, i, None] for i in range(3)]  # [G, 1]
            t = _HIT[gtype](o, d, size)
            if alive is not None:
                t = jnp.where(alive[start:stop, None], t, _INF)
            if any_hit_within is not None:
                hit = jnp.any(t < any_hit_within[..., None, :], axis=-2)
                best_t = hit if best_t is None else best_t | hit
                continue
            tmin = jnp.min(t, -2)
            # == jnp.argmin (first minimum), but as a plain min-reduce: XLA:CPU runs argmin's
            # variadic (value, index) reduce ~6x slower than the whole intersection test.
            gi = jnp.arange(stop - start, dtype=jnp.int32)[:, None]
            imin = jnp.min(jnp.where(t == tmin[..., None, :], gi, stop - start), -2) + start
            if best_t is None:
                best_t, best_i = tmin, imin
            else:
                better = tmin < best_t
                best_t = jnp.where(better, tmin, best_t)
                best_i = jnp.where(better, imin, best_i)
        return best_t if any_hit_within is not None else (best_t, best_i)

    def _primary_hits(self, data, pos, mat, alive):
        """Camera rays: t [C, R] (metres, inf = miss), winner index [C, R], world dirs [C, R, 3]."""
        C = len(self.cam_ids)
        cam_pos = data.cam_xpos[self.cam_ids].astype(jnp.float32)  # [C, 3]
        cam_mat = data.cam_xmat[self.cam_ids].reshape(C, 3, 3).astype(jnp.float32)
        # camera-frame ray = (u, v, -1) (unnormalised); in geom frame g: u*A + v*B - Z with
        # A = mat_g^T cam_x etc., so each (ray, geom) costs 2 FMAs per component.
        basis = _einsum("gji,cjk->cgki", mat, cam_mat)  # [C, Gd, 3(axis), 3]
        o_loc = _einsum("gji,cgj->cgi", mat, cam_pos[:, None, :] - pos)  # [C, Gd, 3]
        if alive is not None:
            # Hidden geoms: give them the camera's frame and put the camera 1e6 m behind them, so
            # every camera ray (local direction (u, v, -1)) moves away and misses any primitive.
            # Exact, and unlike a per-(ray, geom) mask it keeps XLA's fused loop fast (a dynamic
            # [C, Gd, R] mask made the trace ~9x slower on CPU).
            basis = jnp.where(alive[None, :, None, None], basis, jnp.eye(3, dtype=basis.dtype))
            o_loc = jnp.where(alive[None, :, None], o_loc, jnp.asarray([0.0, 0.0, -1e6], o_loc.dtype))
        if self.cull_tile:
            w = _einsum("cji,cgj->cgi", cam_mat, pos[None] - cam_pos[:, None, :])  # [C, Gd, 3] cam frame
            alive_ = jnp.ones(len(self.geom_ids), bool) if alive is None else alive
            t, idx = self._culled_trace(basis, o_loc, w, alive_)
        else:
            t, idx = self._full_trace(basis, o_loc, self.ray_uv)
        t = t * self.ray_norm  # -> metres
        dirs = _einsum("cij,crj->cri", cam_mat, self.rays_cam)  # [C, R, 3] unit
        return t, idx, dirs, cam_pos, cam_mat

    def _full_trace(self, basis, o_loc, uv):
        """Camera rays (u, v, -1) against every drawn geom. basis [C, Gd, 3, 3], o_loc [C, Gd, 3]
        (camera in the geom frames), uv [C, R, 2] -> t [C, R] (units of |(u, v, -1)|), idx [C, R]."""
        u, v = uv[:, None, :, 0], uv[:, None, :, 1]  # [C, 1, R]

        def local_rays(start, stop):
            bs, oo = basis[:, start:stop, :, :, None], o_loc[:, start:stop, :, None]
            o = tuple(oo[:, :, i] for i in range(3))
            d = tuple(u * bs[:, :, 0, i] + v * bs[:, :, 1, i] - bs[:, :, 2, i] for i in range(3))
            return o, d

        return self._trace(local_rays, None)

    # -- tile culling ------------------------------------------------------------------------

    def _candidates(self, w, alive):
        """One env. w [C, Gd, 3] geom centres in the camera frames, alive [Gd] ->
        slots int32 [C, T, K] (indices into geom_ids, ascending per group), valid bool [C, T, K],
        overflow bool [C, T] (some group has more candidates than slots)."""
        cand = _sphere_meets_cone(
            w, jnp.asarray(self.geom_radius), jnp.asarray(self.tile_axis), jnp.asarray(self.tile_half_angle), jnp
        )  # [C, T, Gd]
        cand = cand & alive[None, None, :]
        slots, valid, over = [], [], []
        for (_, start, stop), k in zip(self.groups, self.cull_slots):
            c = cand[..., start:stop]
            n = stop - start
            score = jnp.where(c, n - jnp.arange(n, dtype=jnp.int32), 0)  # lower index first
            val, i = jax.lax.top_k(score, k)
            slots.append(i.astype(jnp.int32) + start)
            valid.append(val > 0)
            over.append(jnp.sum(c, -1) > k)
        return (jnp.concatenate(slots, -1), jnp.concatenate(valid, -1), functools.reduce(jnp.logical_or, over))

    def _slot_trace(self, basis, o_loc, slots, valid):
        """One env, culled: tile rays against their candidate slots only.
        -> t [C, T, P], idx [C, T, P] (`_full_trace`'s winners where t is finite, for tiles that
        do not overflow; idx is arbitrary where t is inf)."""
        C = basis.shape[0]
        ci = jnp.arange(C)[:, None, None]
        b = jnp.where(valid[..., None, None], basis[ci, slots], jnp.eye(3, dtype=basis.dtype))
        o = jnp.where(
            valid[..., None],
            o_loc[ci, slots],  # empty slot: the
            jnp.asarray([0.0, 0.0, -1e6], o_loc.dtype),
        )  # hidden-geom trick
        size = jnp.asarray(self.geom_size)[slots]  # [C, T, K, 3]
        uv = jnp.asarray(self.tile_uv)
        u, v = uv[:, :, None, :, 0], uv[:, :, None, :, 1]  # [C, T, 1, P]
        best_t, best_i = None, None
        k0 = 0
        for (gtype, _, _), k in zip(self.groups, self.cull_slots):
            sl = slice(k0, k0 + k)
            k0 += k
            bs = b[:, :, sl, :, :, None]  # [C, T, K, 3, 3, 1]
            oo = tuple(o[:, :, sl, i, None] for i in range(3))  # [C, T, K, 1]
            d = tuple(u * bs[:, :, :, 0, i] + v * bs[:, :, :, 1, i] - bs[:, :, :, 2, i] for i in range(3))
            t = _HIT[gtype](oo, d, [size[:, :, sl, i, None] for i in range(3)])  # [C, T, K, P]
            tmin = jnp.min(t, -2)
            gi = slots[:, :, sl, None]
            imin = jnp.min(jnp.where(t == tmin[..., None, :], gi, jnp.int32(2**30)), -2)
            if best_t is None:
                best_t, best_i = tmin, imin
            else:  # groups are in geom_ids order: a tie goes to the earlier group, as in _trace
                better = tmin < best_t
                best_t = jnp.where(better, tmin, best_t)
                best_i = jnp.where(better, imin, best_i)
        return best_t, best_i

    def _trace_batch(self, basis, o_loc, w, alive):
        """N envs: basis [N, C, Gd, 3, 3], o_loc [N, C, Gd, 3], w [N, C, Gd, 3], alive [N, Gd]
        -> t [N, C, R], idx [N, C, R]: vmap(_full_trace)'s winners (idx where t is finite), t up
        to float rounding."""
        N, C = basis.shape[:2]
        T, P = self.tile_uv.shape[1:3]
        slots, valid, over = jax.vmap(self._candidates)(w, alive)
        budget = max(1, math.ceil(self.cull_budget * N * C * T))
        uv_rays = jnp.asarray(self.ray_uv)
        inverse = jnp.asarray(self.tile_inverse)

        def culled(_):
            t, idx = jax.vmap(self._slot_trace)(basis, o_loc, slots, valid)  # [N, C, T, P]
            flat = over.reshape(-1)
            pick = jnp.nonzero(flat, size=budget, fill_value=N * C * T)[0]  # overflowing tiles
            pick_c = jnp.minimum(pick, N * C * T - 1)
            n_i, c_i, t_i = pick_c // (C * T), (pick_c // T) % C, pick_c % T
            tf, idf = self._full_trace(basis[n_i, c_i], o_loc[n_i, c_i], jnp.asarray(self.tile_uv)[c_i, t_i])  # [M, P]
            t = t.reshape(N * C * T, P).at[pick].set(tf, mode="drop")
            idx = idx.reshape(N * C * T, P).at[pick].set(idf, mode="drop")
            t, idx = t.reshape(N, C, T * P), idx.reshape(N, C, T * P)
            return t[..., inverse], idx[..., inverse]

        def full(_):
            return jax.vmap(lambda b, o: self._full_trace(b, o, uv_rays))(basis, o_loc)

        return jax.lax.cond(jnp.sum(over) > budget, full, culled, None)

    @functools.cached_property
    def _culled_trace(self):
        """custom_vmap'd per-env trace (basis, o_loc, w, alive) -> (t [C, R], idx [C, R]): any
        number of nested vmaps reach `_trace_batch` once, over the flattened batch."""

        def lead(axis_size, in_batched, args):
            return [a if b else jnp.broadcast_to(a, (axis_size,) + a.shape) for a, b in zip(args, in_batched)]

        @custom_vmap
        def batch(basis, o_loc, w, alive):
            return self._trace_batch(basis, o_loc, w, alive)

        @batch.def_vmap
        def _batch_rule(axis_size, in_batched, *args):
            args = lead(axis_size, in_batched, args)
            n = args[0].shape[1]
            t, i = batch(*[a.reshape((axis_size * n,) + a.shape[2:]) for a in args])
            return (t.reshape((axis_size, n) + t.shape[1:]), i.reshape((axis_size, n) + i.shape[1:])), (True, True)

        @custom_vmap
        def one(basis, o_loc, w, alive):
            t, i = batch(basis[None], o_loc[None], w[None], alive[None])
            return t[0], i[0]

        @one.def_vmap
        def _one_rule(axis_size, in_batched, *args):
            return batch(*lead(axis_size, in_batched, args)), (True, True)

        return one

    # -- public ------------------------------------------------------------------------------

    def render(self, data, geom_rgba: jax.Array | None = None):
        """Render all cameras of ONE env.

        data: mjx.Data (needs cam_xpos, cam_xmat, geom_xpos, geom_xmat, xpos, xmat: run
          mjx.forward / kinematics first). geom_rgba: optional float32 [ngeom, 4] colour override.
        Returns rgb uint8 [C, H, W, 3], depth float32 [C, H, W] (inf = background).
        """
        C, H, W = len(self.cam_ids), self.height, self.width
        rgba = jnp.asarray(self.geom_rgba if geom_rgba is None else geom_rgba, jnp.float32)
        drawn_rgba = rgba[self.geom_ids]  # [Gd, 4]
        # None: the static mask applied in make_renderer is all there is
        alive = None if geom_rgba is None else drawn_rgba[:, 3] > 0

        pos, mat = self._geom_frames(data)
        pos, mat = pos.astype(jnp.float32), mat.astype(jnp.float32)
        if len(self.geom_ids) == 0:
            t = jnp.full((C, H * W), _INF)
            idx = jnp.zeros((C, H * W), jnp.int32)
            cam_mat = data.cam_xmat[self.cam_ids].reshape(C, 3, 3).astype(jnp.float32)
        else:
            t, idx, dirs, cam_pos, cam_mat = self._primary_hits(data, pos, mat, alive)
        hit = jnp.isfinite(t)
        t_safe = jnp.where(hit, t, 0.0)

        # shade only the winner. Structure-of-arrays: every per-pixel quantity is a [C, R] array
        # per component (rays minor), scalar attributes gathered from small [Gd] tables.
        bg = jnp.asarray(BACKGROUND_RGB, jnp.float32)
        if len(self.geom_ids) == 0:
            color = jnp.broadcast_to(bg, (C, H * W, 3))
        else:
            take = lambda table: jnp.take(table, idx, axis=0)  # [Gd] -> [C, R]
            gtype = take(jnp.asarray(self.geom_type))
            gpos = [take(pos[:, i]) for i in range(3)]
            gmat = [[take(mat[:, i, j]) for j in range(3)] for i in range(3)]
            gsize = [take(jnp.asarray(self.geom_size[:, i])) for i in range(3)]
            base = [take(drawn_rgba[:, i]) for i in range(3)]
            cell = take(jnp.asarray(self.checker))
            d = [dirs[..., i] for i in range(3)]
            pw = [cam_pos[:, i, None] + t_safe * d[i] for i in range(3)]
            rel = [pw[i] - gpos[i] for i in range(3)]
            pl = [sum(gmat[i][j] * rel[i] for i in range(3)) for j in range(3)]  # mat^T (p - c)
            nl = _local_normal_soa(gtype, pl, gsize)
            n = [sum(gmat[i][j] * nl[j] for j in range(3)) for i in range(3)]
            flip = jnp.where(_dot(n, d) > 0, -1.0, 1.0)  # two-sided
            n = [ni * flip for ni in n]
            safe_cell = jnp.where(cell > 0, cell, 1.0)
            parity = jnp.floor(pl[0] / safe_cell) + jnp.floor(pl[1] / safe_cell)
            shade = jnp.where((cell > 0) & (jnp.mod(parity, 2.0) > 0.5), 0.8, 1.0)
            light = self._lighting(data, pw, n, cam_mat, pos, mat, alive)
            color = jnp.stack([jnp.where(hit, base[k] * shade * light[k], bg[k]) for k in range(3)], -1)
        rgb = jnp.floor(jnp.clip(color, 0.0, 1.0) * 255.0 + 0.5).astype(jnp.uint8)
        depth = jnp.where(hit, t, _INF)
        return rgb.reshape(C, H, W, 3), depth.reshape(C, H, W)

    def _lighting(self, data, p, n, cam_mat, pos, mat, alive):
        """Light factor (3 x [C, R]) for hit points p (3 x [C, R]), normals n facing the camera."""
        head_dir = [-cam_mat[:, i, 2, None] for i in range(3)]  # camera -z, [C, 1]
        lam = jnp.maximum(-_dot(n, head_dir), 0.0)
        total = [self.head_ambient[k] + lam * self.head_diffuse[k] for k in range(3)]
        if len(self.light_body) == 0:
            return total
        bx = data.xpos[self.light_body].astype(jnp.float32)  # [L, 3]
        bm = data.xmat[self.light_body].reshape(-1, 3, 3).astype(jnp.float32)
        lpos = bx + _einsum("lij,lj->li", bm, self.light_pos)
        ldir = _einsum("lij,lj->li", bm, self.light_dir)
        ldir = ldir / jnp.maximum(jnp.linalg.norm(ldir, axis=-1, keepdims=True), 1e-12)
        for li in range(len(self.light_body)):
            if self.light_type[li] == _LIGHT_DIRECTIONAL:
                to_light = [jnp.broadcast_to(-ldir[li, i], p[0].shape) for i in range(3)]
                dist = jnp.full(p[0].shape, _INF)
                atten = 1.0
            else:
                v = [lpos[li, i] - p[i] for i in range(3)]
                dist = jnp.sqrt(_dot(v, v))
                inv = 1.0 / jnp.maximum(dist, 1e-12)
                to_light = [vi * inv for vi in v]
                a = self.light_atten[li]
                atten = 1.0 / jnp.maximum(a[0] + a[1] * dist + a[2] * dist * dist, 1e-6)
                if self.light_type[li] == _LIGHT_SPOT:
                    cosang = -_dot(to_light, [ldir[li, i] for i in range(3)])
                    spot = jnp.where(
                        cosang >= self.light_cos_cutoff[li], jnp.maximum(cosang, 0.0) ** self.light_exponent[li], 0.0
                    )
                    atten = atten * spot
            lam = jnp.maximum(_dot(n, to_light), 0.0) * atten
            if self.shadows and self.light_shadow[li] and len(self.geom_ids):
                origin = [p[i] + _SHADOW_EPS * n[i] for i in range(3)]
                blocked = self._trace(
                    functools.partial(_world_to_local, origin, to_light, pos, mat),
                    alive,
                    any_hit_within=dist - 2 * _SHADOW_EPS,
                )
                lam = jnp.where(blocked, 0.0, lam)
            total = [total[k] + self.light_ambient[li, k] + lam * self.light_diffuse[li, k] for k in range(3)]
        return total


def _local_normal_soa(gtype, p, size):
    """Outward local normal (3 x [C, R]) at local hit point p of a geom of type gtype [C, R]."""
    px, py, pz = p
    zeros, ones = jnp.zeros_like(px), jnp.ones_like(px)
    h, r = size[1], size[0]
    cz = pz - jnp.clip(pz, -h, h)
    rxy = jnp.sqrt(px * px + py * py)
    on_cap = jnp.abs(jnp.abs(pz) - h) < jnp.abs(rxy - r)
    q = [jnp.abs(p[i]) / jnp.maximum(size[i], 1e-12) for i in range(3)]
    bx = (q[0] >= q[1]) & (q[0] >= q[2])
    by = ~bx & (q[1] >= q[2])
    bz = ~bx & ~by
    is_ = {k: gtype == k for k in (_PLANE, _SPHERE, _ELLIPSOID, _CAPSULE, _CYLINDER)}
    per_type = (  # (type, (nx, ny, nz)); box is the default
        (_PLANE, (zeros, zeros, ones)),
        (_SPHERE, (px, py, pz)),
        (_ELLIPSOID, tuple(p[i] / (size[i] * size[i]) for i in range(3))),
        (_CAPSULE, (px, py, cz)),
        (_CYLINDER, (jnp.where(on_cap, 0.0, px), jnp.where(on_cap, 0.0, py), jnp.where(on_cap, jnp.sign(pz), 0.0))),
    )
    n = [jnp.where(b, jnp.sign(p[i]), 0.0) for i, b in enumerate((bx, by, bz))]
    for k, comps in per_type:
        n = [jnp.where(is_[k], c, ni) for c, ni in zip(comps, n)]
    inv = 1.0 / jnp.maximum(jnp.sqrt(_dot(n, n)), 1e-12)
    return [ni * inv for ni in n]


def _world_to_local(origin, dirs, pos, mat, start, stop):
    """Per-pixel world rays origin/dirs (3 x [C, R]) -> local component triples [C, G, R]."""
    rel = [origin[i][:, None, :] - pos[start:stop, i, None] for i in range(3)]  # [C, G, R]
    dw = [dirs[i][:, None, :] for i in range(3)]
    m = mat[start:stop, :, :, None]  # [G, 3, 3, 1]
    o = tuple(sum(rel[i] * m[:, i, j] for i in range(3)) for j in range(3))
    d = tuple(sum(dw[i] * m[:, i, j] for i in range(3)) for j in range(3))
    return o, d


def camera_rays(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """Unit ray directions in the MuJoCo camera frame (-z forward, +y up): float32 [H*W, 3]."""
    half_h = math.tan(math.radians(fovy_deg) / 2.0)
    half_w = half_h * width / height
    x = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * half_w
    y = (1.0 - (np.arange(height) + 0.5) / height * 2.0) * half_h
    xx, yy = np.meshgrid(x, y)  # [H, W]
    d = np.stack([xx, yy, -np.ones_like(xx)], -1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


def model_geom_rgba(mj_model: mujoco.MjModel) -> np.ndarray:
    """Per-geom colour as MuJoCo draws it (material rgba when the geom rgba is the default)."""
    rgba = np.array(mj_model.geom_rgba, np.float32).copy()
    default = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
    for g in range(mj_model.ngeom):
        mat = mj_model.geom_matid[g]
        if mat >= 0 and np.allclose(rgba[g], default):
            rgba[g] = mj_model.mat_rgba[mat]
    return rgba


def drawn_geoms(mj_model: mujoco.MjModel) -> np.ndarray:
    """bool [ngeom]: geoms the renderer draws (alpha > 0, group < 3, supported type)."""
    rgba = model_geom_rgba(mj_model)
    types = np.asarray(mj_model.geom_type)
    ok_type = np.isin(types, _DRAWN_TYPES + (_MESH,))
    return (rgba[:, 3] > 0) & (np.asarray(mj_model.geom_group) < _VISIBLE_GROUPS) & ok_type


_CULL_ANGLE_MARGIN = 1e-3  # rad added to each tile cone (f32 angle error is ~1e-6)
_CULL_RADIUS_MARGIN = 1e-3  # relative, plus 1e-4 m, added to each bounding sphere


def geom_bounding_radius(gtype: int, size: np.ndarray) -> float:
    """Radius of a sphere about the geom centre holding the geom (inf for infinite planes)."""
    if gtype == _PLANE:
        return float(np.hypot(size[0], size[1])) if size[0] > 0 and size[1] > 0 else math.inf
    if gtype == _SPHERE:
        return float(size[0])
    if gtype == _CAPSULE:
        return float(size[0] + size[1])
    if gtype == _CYLINDER:
        return float(np.hypot(size[0], size[1]))
    if gtype == _ELLIPSOID:
        return float(np.max(size))
    return float(np.linalg.norm(size))  # box (and meshes drawn as their aabb box)


def _sphere_meets_cone(w, radius, axis, half, xp):
    """Bounding spheres (centres w [..., G, 3] in the camera frame, radii [G]) against tile
    cones (unit axes [..., T, 3], half angles [..., T]) -> bool [..., T, G]: a ray of the cone
    may hit the sphere (the camera is inside it, or its angle to the axis is at most the half
    angle plus its angular radius). xp: numpy (calibration) or jax.numpy (render)."""
    dist = xp.sqrt(xp.sum(w * w, -1))  # [..., G]
    a, c = axis[..., :, None, :], w[..., None, :, :]
    cross = xp.cross(a, c)
    phi = xp.arctan2(xp.sqrt(xp.sum(cross * cross, -1)), xp.sum(a * c, -1))  # [..., T, G]
    alpha = xp.arcsin(xp.clip(radius / xp.maximum(dist, 1e-12), 0.0, 1.0))  # angular radius
    return (dist <= radius)[..., None, :] | (phi <= half[..., :, None] + alpha[..., None, :])


def _tile_cones(rays: np.ndarray, height: int, width: int, tile: int):
    """rays [C, H*W, 3] -> tile order [H*W] (ray index per slot), inverse [H*W], axis [C, T, 3],
    half angle [C, T] (exact over the tile's pixel rays, plus margin)."""
    ty, tx = height // tile, width // tile
    order = np.arange(height * width).reshape(ty, tile, tx, tile).transpose(0, 2, 1, 3).reshape(-1)
    inverse = np.argsort(order).astype(np.int32)
    r = rays.astype(np.float64)[:, order].reshape(rays.shape[0], ty * tx, tile * tile, 3)
    axis = r.mean(2)
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    cos = np.clip(np.sum(r * axis[:, :, None], -1), -1.0, 1.0)
    half = np.arccos(cos).max(-1) + _CULL_ANGLE_MARGIN
    return order, inverse, axis.astype(np.float32), half.astype(np.float32)


def _calibrate_slots(
    mj_model,
    cam_ids,
    geom_ids,
    offset,
    groups,
    radius,
    axis,
    half,
    target: float,
    n_states: int = 32,
    seed: int = 0,
    joint_noise: float = 0.6,
) -> tuple[int, ...]:
    """Slot count K per type group: the smallest total sum(K) with at most `target` of tiles
    overflowing (some group with more candidates than its K), over `n_states` seeded joint
    configurations (qpos0 plus uniform +-joint_noise rad/m on limited hinge/slide joints, host
    MuJoCo); with many groups (over 20,000 combinations) each group gets its own K at
    target / n_groups instead. Only speed depends on it: overflowing tiles are traced in full."""
    rng = np.random.default_rng(seed)
    m = mj_model
    d = mujoco.MjData(m)
    counts = [[] for _ in groups]
    # int(): `np.int32 in (mjtJoint, ...)` compares enum == np.int32, which is always False
    moving = [
        j
        for j in range(m.njnt)
        if m.jnt_limited[j]
        and int(m.jnt_type[j]) in (int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE))
    ]
    for _ in range(n_states):
        d.qpos[:] = m.qpos0
        for j in moving:
            a = m.jnt_qposadr[j]
            d.qpos[a] = np.clip(m.qpos0[a] + rng.uniform(-joint_noise, joint_noise), *m.jnt_range[j])
        mujoco.mj_forward(m, d)
        pos = d.geom_xpos[geom_ids] + np.einsum("gij,gj->gi", d.geom_xmat[geom_ids].reshape(-1, 3, 3), offset)
        for c, cam in enumerate(cam_ids):
            w = (pos - d.cam_xpos[cam]) @ d.cam_xmat[cam].reshape(3, 3)  # [Gd, 3] camera frame
            cand = _sphere_meets_cone(w, radius, axis[c].astype(np.float64), half[c], np)  # [T, Gd]
            for gi, (_, start, stop) in enumerate(groups):
                counts[gi].append(cand[:, start:stop].sum(1))
    counts = np.stack([np.concatenate(c) for c in counts])  # [groups, tiles]
    sizes = [stop - start for _, start, stop in groups]
    if math.prod(sizes) > 20000:  # many type groups: each group on its own share of the target
        return tuple(
            next(k for k in range(1, n + 1) if np.mean(c > k) <= target / len(sizes)) for n, c in zip(sizes, counts)
        )
    best = tuple(sizes)
    for ks in itertools.product(*[range(1, n + 1) for n in sizes]):
        if sum(ks) < sum(best) and np.mean(np.any(counts > np.asarray(ks)[:, None], 0)) <= target:
            best = ks
    return tuple(int(k) for k in best)


def make_renderer(
    mj_model: mujoco.MjModel,
    camera_names: Sequence[str] = ("front", "wrist"),
    height: int = 64,
    width: int = 64,
    shadows: bool = False,
    cull_tile: int = 0,
    cull_target: float = 0.05,
    cull_budget: float = 0.1,
) -> Renderer:
    """Precompute everything model-dependent (see the module docstring).

    cull_tile: tile side in pixels for tile culling (0, the default, = trace every ray against
    every geom; 8 is a good tile); must divide height and width. cull_target: calibration
    target (fraction of tiles whose candidates may exceed a group's slots). cull_budget:
    fraction of a batch's tiles that may overflow before the batch is traced in full. None of
    them changes which geom a pixel shows; culled hit distances may differ from the full
    trace's in the last bits."""
    if cull_tile and (height % cull_tile or width % cull_tile):
        raise ValueError(
            f"render: cull_tile {cull_tile} must divide the image size {height}x{width}; "
            f"pick a divisor or cull_tile=0 (no culling)"
        )
    cam_ids = []
    for name in camera_names:
        cid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cid < 0:
            raise ValueError(f"camera {name!r} not in model")
        cam_ids.append(cid)
    rays = np.stack([camera_rays(float(mj_model.cam_fovy[c]), height, width) for c in cam_ids])
    uv = (rays[..., :2] / -rays[..., 2:]).astype(np.float32)

    drawn = drawn_geoms(mj_model)
    types = np.asarray(mj_model.geom_type).copy()
    size = np.array(mj_model.geom_size, np.float32).copy()
    offset = np.zeros((mj_model.ngeom, 3), np.float32)
    aabb = np.array(mj_model.geom_aabb, np.float32).reshape(-1, 6)
    mesh = types == _MESH
    types[mesh] = _BOX
    offset[mesh] = aabb[mesh, :3]
    size[mesh] = aabb[mesh, 3:]

    ids, groups = [], []
    for gtype in _DRAWN_TYPES:
        sel = np.nonzero(drawn & (types == gtype))[0]
        if len(sel):
            groups.append((gtype, len(ids), len(ids) + len(sel)))
            ids.extend(sel.tolist())
    ids = np.asarray(ids, np.int32)
    checker = np.where(types[ids] == _PLANE, size[ids, 2], 0.0).astype(np.float32)
    cull = {}
    if cull_tile and len(ids):
        radius = np.array([geom_bounding_radius(types[g], size[g]) for g in ids], np.float64)
        radius = radius * (1 + _CULL_RADIUS_MARGIN) + 1e-4
        order, inverse, axis, half = _tile_cones(rays, height, width, cull_tile)
        slots = _calibrate_slots(mj_model, cam_ids, ids, offset[ids], groups, radius, axis, half, cull_target)
        T = axis.shape[1]
        cull = dict(
            cull_tile=int(cull_tile),
            cull_slots=slots,
            cull_budget=float(cull_budget),
            geom_radius=radius.astype(np.float32),
            tile_uv=uv[:, order].reshape(len(cam_ids), T, cull_tile * cull_tile, 2),
            tile_axis=axis,
            tile_half_angle=half,
            tile_inverse=inverse,
        )

    vis = mj_model.vis.headlight
    head_on = bool(vis.active)
    nl = mj_model.nlight
    active = np.asarray(mj_model.light_active, bool).reshape(nl)
    li = np.nonzero(active)[0]
    f32 = lambda a: np.asarray(a, np.float32)
    return Renderer(
        camera_names=tuple(camera_names),
        height=height,
        width=width,
        shadows=bool(shadows),
        cam_ids=np.asarray(cam_ids, np.int32),
        rays_cam=rays,
        ray_uv=uv,
        ray_norm=np.sqrt(1.0 + np.sum(uv.astype(np.float64) ** 2, -1)).astype(np.float32),
        geom_ids=ids,
        groups=tuple(groups),
        geom_type=types[ids].astype(np.int32),
        geom_size=size[ids],
        geom_offset=offset[ids],
        geom_rgba=model_geom_rgba(mj_model),
        checker=checker,
        light_body=np.asarray(mj_model.light_bodyid, np.int32)[li],
        light_pos=f32(mj_model.light_pos)[li],
        light_dir=f32(mj_model.light_dir)[li],
        light_type=np.asarray(mj_model.light_type, np.int32)[li],
        light_ambient=f32(mj_model.light_ambient)[li],
        light_diffuse=f32(mj_model.light_diffuse)[li],
        light_atten=f32(mj_model.light_attenuation)[li],
        light_cos_cutoff=np.cos(np.radians(f32(mj_model.light_cutoff)[li])).astype(np.float32),
        light_exponent=f32(mj_model.light_exponent)[li],
        light_shadow=np.asarray(mj_model.light_castshadow, bool)[li],
        head_ambient=f32(vis.ambient) * head_on,
        head_diffuse=f32(vis.diffuse) * head_on,
        **cull,
    )
