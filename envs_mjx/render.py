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
- Bounding-sphere culling is not done: with static shapes a cull can only mask work, not skip
  it, under vmap (lax.cond becomes select), so it would not change the cost.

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
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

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
_VISIBLE_GROUPS = 3          # MuJoCo's default mjvOption shows geom groups 0, 1, 2
_SHADOW_EPS = 1e-4           # shadow ray origin offset along the normal (metres)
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


def _nearest_root(a, b, c):
  """Smallest root >= 0 of a t^2 + 2 b t + c = 0 (inf if none)."""
  disc = b * b - a * c
  sq = jnp.sqrt(jnp.maximum(disc, 0.0))
  inv_a = 1.0 / a
  t0 = (-b - sq) * inv_a
  t1 = (-b + sq) * inv_a
  t = jnp.where(t0 >= 0, t0, jnp.where(t1 >= 0, t1, _INF))
  return jnp.where(disc >= 0, t, _INF)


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
  for sgn in (1.0, -1.0):   # end spheres centred at z = +-h
    t = jnp.minimum(t, _nearest_root(a, b0 - sgn * h * d[2], c0 - 2.0 * sgn * h * o[2]))
  return t


def _hit_cylinder(o, d, s):
  r, h = s[0], s[1]
  t = _hit_side(o, d, r, h)
  inv_dz = 1.0 / jnp.where(jnp.abs(d[2]) > 1e-12, d[2], 1e-12)
  for sgn in (1.0, -1.0):   # end caps at z = +-h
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


_HIT = {_PLANE: _hit_plane, _SPHERE: _hit_sphere, _CAPSULE: _hit_capsule,
        _ELLIPSOID: _hit_ellipsoid, _CYLINDER: _hit_cylinder, _BOX: _hit_box}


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
  cam_ids: np.ndarray        # int32 [C]
  rays_cam: np.ndarray       # float32 [C, H*W, 3] unit ray directions in the camera frame
  ray_uv: np.ndarray         # float32 [C, H*W, 2] unnormalised camera ray = (u, v, -1)
  ray_norm: np.ndarray       # float32 [C, H*W] |(u, v, -1)|
  geom_ids: np.ndarray       # int32 [Gd] drawn geoms, grouped by type (order of `groups`)
  groups: tuple[tuple[int, int, int], ...]   # (geom type, start, stop) into geom_ids
  geom_type: np.ndarray      # int32 [Gd]
  geom_size: np.ndarray      # float32 [Gd, 3] (meshes: aabb half sizes)
  geom_offset: np.ndarray    # float32 [Gd, 3] local centre offset (meshes: aabb centre)
  geom_rgba: np.ndarray      # float32 [ngeom, 4] model colours (material-resolved)
  checker: np.ndarray        # float32 [Gd] checker cell size (0 = flat)
  light_body: np.ndarray     # int32 [L]
  light_pos: np.ndarray      # float32 [L, 3] in the body frame
  light_dir: np.ndarray      # float32 [L, 3] in the body frame
  light_type: np.ndarray     # int32 [L]
  light_ambient: np.ndarray  # float32 [L, 3]
  light_diffuse: np.ndarray  # float32 [L, 3]
  light_atten: np.ndarray    # float32 [L, 3]
  light_cos_cutoff: np.ndarray   # float32 [L]
  light_exponent: np.ndarray     # float32 [L]
  light_shadow: np.ndarray   # bool [L]
  head_ambient: np.ndarray   # float32 [3] (zeros if the headlight is off)
  head_diffuse: np.ndarray   # float32 [3]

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
      size = [self.geom_size[start:stop, i, None] for i in range(3)]       # [G, 1]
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
    cam_pos = data.cam_xpos[self.cam_ids].astype(jnp.float32)             # [C, 3]
    cam_mat = data.cam_xmat[self.cam_ids].reshape(C, 3, 3).astype(jnp.float32)
    # camera-frame ray = (u, v, -1) (unnormalised); in geom frame g: u*A + v*B - Z with
    # A = mat_g^T cam_x etc., so each (ray, geom) costs 2 FMAs per component.
    basis = _einsum("gji,cjk->cgki", mat, cam_mat)                     # [C, Gd, 3(axis), 3]
    o_loc = _einsum("gji,cgj->cgi", mat, cam_pos[:, None, :] - pos)    # [C, Gd, 3]
    if alive is not None:
      # Hidden geoms: give them the camera's frame and put the camera 1e6 m behind them, so
      # every camera ray (local direction (u, v, -1)) moves away and misses any primitive.
      # Exact, and unlike a per-(ray, geom) mask it keeps XLA's fused loop fast (a dynamic
      # [C, Gd, R] mask made the trace ~9x slower on CPU).
      basis = jnp.where(alive[None, :, None, None], basis, jnp.eye(3, dtype=basis.dtype))
      o_loc = jnp.where(alive[None, :, None], o_loc,
                        jnp.asarray([0.0, 0.0, -1e6], o_loc.dtype))
    u, v = self.ray_uv[:, None, :, 0], self.ray_uv[:, None, :, 1]        # [C, 1, R]

    def local_rays(start, stop):
      bs, oo = basis[:, start:stop, :, :, None], o_loc[:, start:stop, :, None]
      o = tuple(oo[:, :, i] for i in range(3))
      d = tuple(u * bs[:, :, 0, i] + v * bs[:, :, 1, i] - bs[:, :, 2, i] for i in range(3))
      return o, d

    t, idx = self._trace(local_rays, None)
    t = t * self.ray_norm                                                 # -> metres
    dirs = _einsum("cij,crj->cri", cam_mat, self.rays_cam)             # [C, R, 3] unit
    return t, idx, dirs, cam_pos, cam_mat

  # -- public ------------------------------------------------------------------------------

  def render(self, data, geom_rgba: jax.Array | None = None):
    """Render all cameras of ONE env.

    data: mjx.Data (needs cam_xpos, cam_xmat, geom_xpos, geom_xmat, xpos, xmat: run
      mjx.forward / kinematics first). geom_rgba: optional float32 [ngeom, 4] colour override.
    Returns rgb uint8 [C, H, W, 3], depth float32 [C, H, W] (inf = background).
    """
    C, H, W = len(self.cam_ids), self.height, self.width
    rgba = jnp.asarray(self.geom_rgba if geom_rgba is None else geom_rgba, jnp.float32)
    drawn_rgba = rgba[self.geom_ids]                                      # [Gd, 4]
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
      take = lambda table: jnp.take(table, idx, axis=0)                   # [Gd] -> [C, R]
      gtype = take(jnp.asarray(self.geom_type))
      gpos = [take(pos[:, i]) for i in range(3)]
      gmat = [[take(mat[:, i, j]) for j in range(3)] for i in range(3)]
      gsize = [take(jnp.asarray(self.geom_size[:, i])) for i in range(3)]
      base = [take(drawn_rgba[:, i]) for i in range(3)]
      cell = take(jnp.asarray(self.checker))
      d = [dirs[..., i] for i in range(3)]
      pw = [cam_pos[:, i, None] + t_safe * d[i] for i in range(3)]
      rel = [pw[i] - gpos[i] for i in range(3)]
      pl = [sum(gmat[i][j] * rel[i] for i in range(3)) for j in range(3)]   # mat^T (p - c)
      nl = _local_normal_soa(gtype, pl, gsize)
      n = [sum(gmat[i][j] * nl[j] for j in range(3)) for i in range(3)]
      flip = jnp.where(_dot(n, d) > 0, -1.0, 1.0)                          # two-sided
      n = [ni * flip for ni in n]
      safe_cell = jnp.where(cell > 0, cell, 1.0)
      parity = jnp.floor(pl[0] / safe_cell) + jnp.floor(pl[1] / safe_cell)
      shade = jnp.where((cell > 0) & (jnp.mod(parity, 2.0) > 0.5), 0.8, 1.0)
      light = self._lighting(data, pw, n, cam_mat, pos, mat, alive)
      color = jnp.stack([jnp.where(hit, base[k] * shade * light[k], bg[k]) for k in range(3)],
                        -1)
    rgb = jnp.floor(jnp.clip(color, 0.0, 1.0) * 255.0 + 0.5).astype(jnp.uint8)
    depth = jnp.where(hit, t, _INF)
    return rgb.reshape(C, H, W, 3), depth.reshape(C, H, W)

  def _lighting(self, data, p, n, cam_mat, pos, mat, alive):
    """Light factor (3 x [C, R]) for hit points p (3 x [C, R]), normals n facing the camera."""
    head_dir = [-cam_mat[:, i, 2, None] for i in range(3)]                # camera -z, [C, 1]
    lam = jnp.maximum(-_dot(n, head_dir), 0.0)
    total = [self.head_ambient[k] + lam * self.head_diffuse[k] for k in range(3)]
    if len(self.light_body) == 0:
      return total
    bx = data.xpos[self.light_body].astype(jnp.float32)                   # [L, 3]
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
          spot = jnp.where(cosang >= self.light_cos_cutoff[li],
                           jnp.maximum(cosang, 0.0) ** self.light_exponent[li], 0.0)
          atten = atten * spot
      lam = jnp.maximum(_dot(n, to_light), 0.0) * atten
      if self.shadows and self.light_shadow[li] and len(self.geom_ids):
        origin = [p[i] + _SHADOW_EPS * n[i] for i in range(3)]
        blocked = self._trace(functools.partial(_world_to_local, origin, to_light, pos, mat),
                              alive, any_hit_within=dist - 2 * _SHADOW_EPS)
        lam = jnp.where(blocked, 0.0, lam)
      total = [total[k] + self.light_ambient[li, k] + lam * self.light_diffuse[li, k]
               for k in range(3)]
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
      (_CYLINDER, (jnp.where(on_cap, 0.0, px), jnp.where(on_cap, 0.0, py),
                   jnp.where(on_cap, jnp.sign(pz), 0.0))),
  )
  n = [jnp.where(b, jnp.sign(p[i]), 0.0) for i, b in enumerate((bx, by, bz))]
  for k, comps in per_type:
    n = [jnp.where(is_[k], c, ni) for c, ni in zip(comps, n)]
  inv = 1.0 / jnp.maximum(jnp.sqrt(_dot(n, n)), 1e-12)
  return [ni * inv for ni in n]


def _world_to_local(origin, dirs, pos, mat, start, stop):
  """Per-pixel world rays origin/dirs (3 x [C, R]) -> local component triples [C, G, R]."""
  rel = [origin[i][:, None, :] - pos[start:stop, i, None] for i in range(3)]   # [C, G, R]
  dw = [dirs[i][:, None, :] for i in range(3)]
  m = mat[start:stop, :, :, None]                                               # [G, 3, 3, 1]
  o = tuple(sum(rel[i] * m[:, i, j] for i in range(3)) for j in range(3))
  d = tuple(sum(dw[i] * m[:, i, j] for i in range(3)) for j in range(3))
  return o, d


def camera_rays(fovy_deg: float, height: int, width: int) -> np.ndarray:
  """Unit ray directions in the MuJoCo camera frame (-z forward, +y up): float32 [H*W, 3]."""
  half_h = math.tan(math.radians(fovy_deg) / 2.0)
  half_w = half_h * width / height
  x = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * half_w
  y = (1.0 - (np.arange(height) + 0.5) / height * 2.0) * half_h
  xx, yy = np.meshgrid(x, y)                                              # [H, W]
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


def make_renderer(mj_model: mujoco.MjModel, camera_names: Sequence[str] = ("front", "wrist"),
                  height: int = 64, width: int = 64, shadows: bool = False) -> Renderer:
  """Precompute everything model-dependent (see the module docstring)."""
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

  vis = mj_model.vis.headlight
  head_on = bool(vis.active)
  nl = mj_model.nlight
  active = np.asarray(mj_model.light_active, bool).reshape(nl)
  li = np.nonzero(active)[0]
  f32 = lambda a: np.asarray(a, np.float32)
  return Renderer(
      camera_names=tuple(camera_names), height=height, width=width, shadows=bool(shadows),
      cam_ids=np.asarray(cam_ids, np.int32), rays_cam=rays, ray_uv=uv,
      ray_norm=np.sqrt(1.0 + np.sum(uv.astype(np.float64) ** 2, -1)).astype(np.float32),
      geom_ids=ids, groups=tuple(groups), geom_type=types[ids].astype(np.int32),
      geom_size=size[ids], geom_offset=offset[ids], geom_rgba=model_geom_rgba(mj_model),
      checker=checker,
      light_body=np.asarray(mj_model.light_bodyid, np.int32)[li],
      light_pos=f32(mj_model.light_pos)[li], light_dir=f32(mj_model.light_dir)[li],
      light_type=np.asarray(mj_model.light_type, np.int32)[li],
      light_ambient=f32(mj_model.light_ambient)[li],
      light_diffuse=f32(mj_model.light_diffuse)[li],
      light_atten=f32(mj_model.light_attenuation)[li],
      light_cos_cutoff=np.cos(np.radians(f32(mj_model.light_cutoff)[li])).astype(np.float32),
      light_exponent=f32(mj_model.light_exponent)[li],
      light_shadow=np.asarray(mj_model.light_castshadow, bool)[li],
      head_ambient=f32(vis.ambient) * head_on, head_diffuse=f32(vis.diffuse) * head_on,
  )
