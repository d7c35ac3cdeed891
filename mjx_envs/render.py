"""Batched pure-JAX ray caster for small RGB wrist-camera frames.

Why not `mjx.render` / triangles: `mjx.render` needs Warp (GPU only, fixed
world count, not inside vmap/scan), and triangle rasterisers in JAX scatter or
sort per pixel. Our scene is a few dozen convex primitives, so we cast one ray
per pixel analytically and keep the whole frame a dense, fusable computation:

* Every box / convex mesh / plane is an intersection of half-spaces
  n.x <= c in the geom frame (padded to a fixed plane count). A ray hits it
  where max(entering t) < min(exiting t). All primary rays share the camera
  origin, so per (pixel, geom, plane) the work is one 3-dot and one divide.
* Spheres, ellipsoids, cylinders and capsules are "quadric entries": one
  diagonal quadric x^T Q x <= 1 intersected with <= 2 cap planes (capsule =
  cylinder + 2 spheres, as a union).
* Depth test: the hit depth, plane index and primitive index are packed into
  one int32 key (non-negative float bits are monotonic), so "nearest hit and
  which face" is a single integer min over primitives: no argmin/gather over
  big tables. Depth keeps >= 11 mantissa bits (~0.1 mm at 0.2 m).
* Shading: Lambert from one directional light + a camera headlight + ambient,
  per-pixel lookups only into per-env tables of size (num_prims, planes).
  Optional hard shadows (static flag) cast a second ray per pixel to the light.

`render(tables, params, data)` renders ONE env (vmap over envs); `tables` are
static numpy, `params` is a per-env pytree (colours, light, camera jitter,
fovy) so domain randomisation never recompiles.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# Geoms in these groups or with alpha 0 are collision-only (MuJoCo's default
# visualiser also hides groups 3..5).
MAX_VISIBLE_GROUP = 2


@dataclasses.dataclass(frozen=True, eq=False)
class RenderTables:
    """Static geometry tables built once from an MjModel (identity-hashed)."""

    height: int
    width: int
    cam_id: int
    geom_ids: np.ndarray       # (G,) model geom id of each rendered geom
    # Polytope primitives (boxes, meshes, planes).
    poly_geom: np.ndarray      # (Ga,) index into geom_ids
    poly_n: np.ndarray         # (Ga, P, 3) plane normals, geom frame
    poly_c: np.ndarray         # (Ga, P) plane offsets (n.x <= c)
    # Quadric entries (sphere, ellipsoid, cylinder, capsule parts).
    quad_geom: np.ndarray      # (Gb,) index into geom_ids
    quad_off: np.ndarray       # (Gb, 3) entry centre in the geom frame
    quad_q: np.ndarray         # (Gb, 3) diagonal of Q (x^T Q x <= 1)
    quad_n: np.ndarray         # (Gb, 2, 3) cap planes, entry frame
    quad_c: np.ndarray         # (Gb, 2)
    rgb: np.ndarray            # (G, 3) default colours from the model
    fovy: float
    znear: float
    light_dir: np.ndarray      # (3,) default light direction (travel dir)
    light_diffuse: np.ndarray  # (3,) defaults below from the model's lights
    head_diffuse: np.ndarray   # (3,)
    ambient: np.ndarray        # (3,)
    shadows: bool = False

    @property
    def num_geoms(self) -> int:
        return int(self.geom_ids.shape[0])

    @property
    def num_planes(self) -> int:
        return int(self.poly_n.shape[1])

    @property
    def num_prims(self) -> int:
        return int(self.poly_geom.shape[0] + self.quad_geom.shape[0])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RenderParams:
    """Per-env dynamic rendering parameters (all leaves are arrays)."""

    rgb: jax.Array            # (G, 3) geom colours in [0, 1]
    light_dir: jax.Array      # (3,) direction the light travels (world)
    light_diffuse: jax.Array  # (3,) directional light colour
    head_diffuse: jax.Array   # (3,) headlight (at the camera) colour
    ambient: jax.Array        # (3,)
    cam_pos: jax.Array        # (3,) camera position offset, camera frame
    cam_rot: jax.Array        # (3,) axis-angle orientation offset, camera frame
    fovy: jax.Array           # () vertical field of view, degrees


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RenderInputs:
    """The four mjx.Data fields the renderer reads (for MjData / tests)."""

    geom_xpos: jax.Array  # (ngeom, 3)
    geom_xmat: jax.Array  # (ngeom, 3, 3)
    cam_xpos: jax.Array   # (ncam, 3)
    cam_xmat: jax.Array   # (ncam, 3, 3)


def render_inputs(data: Any) -> RenderInputs:
    """RenderInputs of an mujoco.MjData or mjx.Data (copies C arrays)."""
    f = lambda x, s: np.array(x, np.float32).reshape(s) if isinstance(
        x, np.ndarray) else jnp.reshape(x, s)
    return RenderInputs(f(data.geom_xpos, (-1, 3)), f(data.geom_xmat, (-1, 3, 3)),
                        f(data.cam_xpos, (-1, 3)), f(data.cam_xmat, (-1, 3, 3)))


def default_render_params(tables: RenderTables) -> RenderParams:
    """Params that reproduce the model's colours and camera."""
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return RenderParams(
        rgb=f32(tables.rgb),
        light_dir=f32(tables.light_dir),
        light_diffuse=f32(tables.light_diffuse),
        head_diffuse=f32(tables.head_diffuse),
        ambient=f32(tables.ambient),
        cam_pos=f32(np.zeros(3)),
        cam_rot=f32(np.zeros(3)),
        fovy=f32(tables.fovy),
    )


def random_render_params(key: jax.Array, tables: RenderTables,
                         rgb_noise: float = 0.1, light_noise: float = 0.2,
                         cam_pos_noise: float = 0.002, cam_rot_noise: float = 0.02,
                         fovy_noise: float = 1.0) -> RenderParams:
    """Domain-randomised params around the defaults (jittable, per env)."""
    p = default_render_params(tables)
    k = jax.random.split(key, 6)
    n = lambda i, shape: jax.random.normal(k[i], shape)  # noqa: E731
    u = lambda i, shape: jax.random.uniform(k[i], shape, minval=-1, maxval=1)  # noqa: E731
    return RenderParams(
        rgb=jnp.clip(p.rgb + rgb_noise * n(0, p.rgb.shape), 0.0, 1.0),
        light_dir=p.light_dir + light_noise * n(1, (3,)),
        light_diffuse=p.light_diffuse * (1 + light_noise * u(2, ())),
        head_diffuse=p.head_diffuse,
        ambient=p.ambient * (1 + light_noise * u(3, ())),
        cam_pos=cam_pos_noise * n(4, (3,)),
        cam_rot=cam_rot_noise * n(5, (3,)),
        fovy=p.fovy + fovy_noise * u(2, ()),
    )


# ----------------------------------------------------------------------------
# Table construction (numpy, once per model).

def _box_planes(half):
    n = np.concatenate([np.eye(3), -np.eye(3)])
    c = np.concatenate([half, half])
    return n, c


def _mesh_planes(model: mujoco.MjModel, mesh_id: int):
    """Unique face planes of a convex mesh (coplanar triangles merged)."""
    va, vn = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
    fa, fn = model.mesh_faceadr[mesh_id], model.mesh_facenum[mesh_id]
    v = np.asarray(model.mesh_vert[va:va + vn], np.float64)
    f = np.asarray(model.mesh_face[fa:fa + fn])
    centre = v.mean(0)
    planes = []
    for tri in f:
        a, b, c = v[tri]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n = n / norm
        d = float(n @ a)
        if d < float(n @ centre):  # orient outwards
            n, d = -n, -d
        if not any(np.allclose(n, pn, atol=1e-5) and abs(d - pd) < 1e-6
                   for pn, pd in planes):
            planes.append((n, d))
    return np.array([p[0] for p in planes]), np.array([p[1] for p in planes])


def _visible(model: mujoco.MjModel, g: int) -> bool:
    if model.geom_group[g] > MAX_VISIBLE_GROUP:
        return False
    return _geom_rgba(model, g)[3] > 0


def _geom_rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    mat = model.geom_matid[g]
    return np.asarray(model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g])


def build_render_tables(model: mujoco.MjModel, camera: str | int = 0,
                        height: int = 96, width: int = 96,
                        shadows: bool | None = None,
                        plane_extent: float = 10.0) -> RenderTables:
    """Collects visible geoms as half-space polytopes and quadric entries.

    Lighting defaults copy MuJoCo's: the first light (direction, diffuse,
    castshadow -> `shadows` unless given), the headlight, summed ambients.
    """
    if isinstance(camera, str):
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise ValueError(f"no camera named {camera!r}")
    else:
        cam_id = int(camera)
    T = mujoco.mjtGeom
    geom_ids, rgb = [], []
    polys, quads = [], []  # (render index, n, c) / (render index, off, q, n, c)
    z_caps = lambda h: (np.array([[0, 0, 1.0], [0, 0, -1.0]]), np.array([h, h]))
    no_caps = (np.zeros((2, 3)), np.ones(2))
    for g in range(model.ngeom):
        if not _visible(model, g):
            continue
        t, s = model.geom_type[g], np.asarray(model.geom_size[g], np.float64)
        k = len(geom_ids)
        if t == T.mjGEOM_BOX:
            polys.append((k, *_box_planes(s)))
        elif t == T.mjGEOM_MESH:
            polys.append((k, *_mesh_planes(model, model.geom_dataid[g])))
        elif t == T.mjGEOM_PLANE:
            sx = s[0] if s[0] > 0 else plane_extent
            sy = s[1] if s[1] > 0 else plane_extent
            n = np.array([[0, 0, 1.0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]])
            polys.append((k, n, np.array([0.0, sx, sx, sy, sy])))
        elif t == T.mjGEOM_SPHERE:
            quads.append((k, np.zeros(3), np.full(3, 1 / s[0] ** 2), *no_caps))
        elif t == T.mjGEOM_ELLIPSOID:
            quads.append((k, np.zeros(3), 1 / s[:3] ** 2, *no_caps))
        elif t == T.mjGEOM_CYLINDER:
            quads.append((k, np.zeros(3), np.array([1, 1, 0]) / s[0] ** 2, *z_caps(s[1])))
        elif t == T.mjGEOM_CAPSULE:
            r, h = s[0], s[1]
            quads.append((k, np.zeros(3), np.array([1, 1, 0]) / r ** 2, *z_caps(h)))
            for z in (h, -h):
                quads.append((k, np.array([0, 0, z]), np.full(3, 1 / r ** 2), *no_caps))
        else:
            continue  # heightfields, SDFs: not in our scenes
        geom_ids.append(g)
        rgb.append(_geom_rgba(model, g)[:3])
    P = max([len(c) for _, _, c in polys], default=1)
    poly_n = np.zeros((len(polys), P, 3))
    poly_c = np.ones((len(polys), P))  # padding: 0.x <= 1, never binds
    for i, (_, n, c) in enumerate(polys):
        poly_n[i, :len(c)], poly_c[i, :len(c)] = n, c
    light_dir, light_diffuse = np.array([0.0, 0.0, -1.0]), np.zeros(3)
    ambient = np.asarray(model.vis.headlight.ambient, np.float64)
    if model.nlight:
        light_dir = np.asarray(model.light_dir[0], np.float64)
        light_diffuse = np.asarray(model.light_diffuse[0], np.float64)
        ambient = ambient + model.light_ambient.sum(0)
        if shadows is None:
            shadows = bool(model.light_castshadow[0])
    f32 = lambda x, shape: np.asarray(x, np.float32).reshape(shape)
    Gb = len(quads)
    return RenderTables(
        height=height, width=width, cam_id=cam_id,
        geom_ids=np.asarray(geom_ids, np.int32),
        poly_geom=np.asarray([p[0] for p in polys], np.int32),
        poly_n=poly_n.astype(np.float32), poly_c=poly_c.astype(np.float32),
        quad_geom=np.asarray([q[0] for q in quads], np.int32),
        quad_off=f32([q[1] for q in quads], (Gb, 3)),
        quad_q=f32([q[2] for q in quads], (Gb, 3)),
        quad_n=f32([q[3] for q in quads], (Gb, 2, 3)),
        quad_c=f32([q[4] for q in quads], (Gb, 2)),
        rgb=f32(rgb, (len(rgb), 3)),
        fovy=float(model.cam_fovy[cam_id]),
        znear=float(model.vis.map.znear * model.stat.extent),
        light_dir=(light_dir / np.linalg.norm(light_dir)).astype(np.float32),
        light_diffuse=light_diffuse.astype(np.float32),
        head_diffuse=np.asarray(model.vis.headlight.diffuse, np.float32),
        ambient=ambient.astype(np.float32),
        shadows=bool(shadows),
    )


# ----------------------------------------------------------------------------
# Ray casting (jax).

def _bit_widths(tables: RenderTables):
    pb = int(np.ceil(np.log2(tables.num_planes + 2)))  # planes + quadric code
    gb = int(np.ceil(np.log2(tables.num_prims + 1)))
    if pb + gb > 12:
        raise ValueError(f"{tables.num_prims} prims x {tables.num_planes} planes "
                         "leave too few depth bits in the packed key")
    return pb, gb


def _rodrigues(aa: jax.Array) -> jax.Array:
    """Rotation matrix of an axis-angle vector (safe at zero)."""
    th2 = jnp.sum(aa * aa)
    th = jnp.sqrt(th2 + 1e-24)
    k = jnp.array([[0.0, -aa[2], aa[1]], [aa[2], 0.0, -aa[0]], [-aa[1], aa[0], 0.0]])
    small = th2 < 1e-12
    a = jnp.where(small, 1.0 - th2 / 6, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24, (1 - jnp.cos(th)) / (th2 + 1e-24))
    return jnp.eye(3) + a * k + b * (k @ k)


def _poses(tables: RenderTables, data: Any):
    """World frames of polytopes and quadric entries, from data."""
    xpos = jnp.asarray(data.geom_xpos).reshape((-1, 3))
    xmat = jnp.asarray(data.geom_xmat).reshape((-1, 3, 3))
    gid = tables.geom_ids
    pa = gid[tables.poly_geom] if tables.poly_geom.size else None
    qa = gid[tables.quad_geom] if tables.quad_geom.size else None
    poly = None
    if pa is not None:
        R, p = xmat[pa], xpos[pa]
        n_w = jnp.einsum("gij,gpj->gpi", R, tables.poly_n)
        c_w = tables.poly_c + jnp.einsum("gpi,gi->gp", n_w, p)
        poly = (n_w, c_w)                       # world: n_w.x <= c_w
    quad = None
    if qa is not None:
        R = xmat[qa]
        centre = xpos[qa] + jnp.einsum("gij,gj->gi", R, tables.quad_off)
        quad = (R, centre)
    return poly, quad


def _dot3(a, b):
    """a.b over the last axis as broadcast multiply-adds (fuses; a dot won't)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _slab_update(key, t_exit, denom, num, pid, pb):
    """Fold one half-space t*denom <= num into (entering key, exit t)."""
    t = num / jnp.where(denom == 0, 1.0, denom)
    low = (1 << pb) - 1
    k = (jax.lax.bitcast_convert_type(jnp.maximum(t, 0.0), jnp.int32) & ~low) | pid
    key = jnp.where(denom < 0, jnp.maximum(key, k), key)
    out = jnp.where(denom > 0, t, jnp.where((denom == 0) & (num < 0), -1.0, jnp.inf))
    return key, jnp.minimum(t_exit, out)


def _poly_hits(n_w, c_w, o, d, pb):
    """Entering key (max over planes, plane id packed) and exit t per prim.

    o: (M, 3) or (3,) origins, d: (M, 3) or (3,) directions; result (M, Ga).
    The plane loop is unrolled so everything is elementwise over (M, Ga):
    XLA then fuses the whole slab test into the min over prims (a reduce
    over a small plane axis would materialise (M, Ga, P) arrays on CPU).
    """
    shape = jnp.broadcast_shapes(o.shape[:-1], d.shape[:-1]) + (n_w.shape[0],)
    key = jnp.zeros(shape, jnp.int32)
    t_exit = jnp.full(shape, jnp.inf)
    for p in range(n_w.shape[1]):
        denom = _dot3(d[..., None, :], n_w[:, p])
        num = c_w[:, p] - _dot3(o[..., None, :], n_w[:, p])
        key, t_exit = _slab_update(key, t_exit, denom, num, p, pb)
    return key, t_exit


def _quad_hits(tables, R, centre, o, d, pb):
    """Same as `_poly_hits` for quadric entries (quadric surface = code P)."""
    Rt = jnp.swapaxes(R, -1, -2)                      # rows = local axes
    o_l = _dot3((o[..., None, :] - centre)[..., None, :], Rt)   # (..., g, 3)
    d_l = _dot3(d[..., None, None, :], Rt)
    # Scaled coords (x' = sqrt(q) x): the quadric is |x'| <= 1. The
    # discriminant via the ray's closest approach avoids B^2 - 4AC cancellation.
    sq_q = np.sqrt(tables.quad_q)
    os_, ds_ = o_l * sq_q, d_l * sq_q
    A = _dot3(ds_, ds_)
    ok_a = A > 1e-12
    Bh = _dot3(os_, ds_)                          # half of B
    s_mid = -Bh / jnp.where(ok_a, A, 1.0)         # closest approach parameter
    perp = os_ + s_mid[..., None] * ds_
    h2 = 1.0 - _dot3(perp, perp)                  # disc / A^2 * A
    ok = ok_a & (h2 >= 0)
    half = jnp.sqrt(jnp.maximum(h2, 0.0) / jnp.where(ok_a, A, 1.0))
    axial_in = ~ok_a & (_dot3(os_, os_) <= 1)     # along a cylinder's axis, inside
    q0 = jnp.where(ok, s_mid - half, jnp.where(axial_in, -jnp.inf, jnp.inf))
    q1 = jnp.where(ok, s_mid + half, jnp.where(axial_in, jnp.inf, -jnp.inf))
    low = (1 << pb) - 1
    qcode = low  # reserved plane code for "quadric surface"
    key = (jax.lax.bitcast_convert_type(jnp.maximum(q0, 0.0), jnp.int32) & ~low) | qcode
    t_exit = q1
    for p in range(2):  # cap planes in the entry frame
        denom = _dot3(d_l, tables.quad_n[:, p])
        num = tables.quad_c[:, p] - _dot3(o_l, tables.quad_n[:, p])
        key, t_exit = _slab_update(key, t_exit, denom, num, p, pb)
    return key, t_exit


def _nearest(tables, poly, quad, o, d, znear):
    """Packed key of the nearest hit per ray (int32 max = background)."""
    pb, gb = _bit_widths(tables)
    keys = []
    prim0 = 0
    if poly is not None:
        k_in, t_out = _poly_hits(*poly, o, d, pb)
        keys.append((k_in, t_out, prim0))
        prim0 += poly[0].shape[0]
    if quad is not None:
        k_in, t_out = _quad_hits(tables, *quad, o, d, pb)
        keys.append((k_in, t_out, prim0))
    lowmask = (1 << (pb + gb)) - 1
    best = None
    for k_in, t_out, start in keys:
        t_in = jax.lax.bitcast_convert_type(k_in & ~lowmask, jnp.float32)
        hit = (t_in < t_out) & (t_in >= znear)
        prim = jnp.arange(start, start + k_in.shape[-1], dtype=jnp.int32)
        key = (k_in & ~lowmask) | (prim << pb) | (k_in & ((1 << pb) - 1))
        key = jnp.where(hit, key, jnp.iinfo(jnp.int32).max)
        m = jnp.min(key, axis=-1)
        best = m if best is None else jnp.minimum(best, m)
    return best


def _any_hit(tables, poly, quad, o, d, eps):
    """Whether each ray (o per pixel, shared d) hits anything beyond eps."""
    pb, _ = _bit_widths(tables)
    blocked = jnp.zeros(o.shape[:-1], bool)
    for hits, part in ((lambda: _poly_hits(*poly, o, d, pb), poly),
                       (lambda: _quad_hits(tables, *quad, o, d, pb), quad)):
        if part is None:
            continue
        k_in, t_out = hits()
        t_in = jax.lax.bitcast_convert_type(k_in & ~((1 << pb) - 1), jnp.float32)
        blocked |= jnp.any((jnp.maximum(t_in, eps) < t_out), axis=-1)
    return blocked


def camera_rays(tables: RenderTables, params: RenderParams, data: Any):
    """(ray origin, camera rotation, (H*W, 3) ray directions) of one env's camera: what the
    rasteriser casts, public so tools can measure what a pixel sees."""
    cam_pos = jnp.asarray(data.cam_xpos).reshape((-1, 3))[tables.cam_id]
    cam_mat = jnp.asarray(data.cam_xmat).reshape((-1, 3, 3))[tables.cam_id]
    o = cam_pos + cam_mat @ params.cam_pos
    Rc = cam_mat @ _rodrigues(params.cam_rot)
    H, W = tables.height, tables.width
    th = jnp.tan(jnp.deg2rad(params.fovy) / 2)
    u = (2 * (np.arange(W) + 0.5) / W - 1) * (W / H)
    v = 1 - 2 * (np.arange(H) + 0.5) / H
    uu, vv = np.meshgrid(u, v)            # row 0 = top of the image
    d_cam = jnp.stack([uu.ravel() * th, vv.ravel() * th,
                       -jnp.ones(H * W)], -1)  # z = -1: t is view depth
    return o, Rc, d_cam @ Rc.T


def render_with_segmentation(tables: RenderTables, params: RenderParams,
                             data: Any):
    """(uint8 (H, W, 3) RGB, int32 (H, W) model geom id or -1) for one env."""
    H, W = tables.height, tables.width
    pb, gb = _bit_widths(tables)
    poly, quad = _poses(tables, data)
    o, Rc, d = camera_rays(tables, params, data)
    key = _nearest(tables, poly, quad, o, d, tables.znear)   # (HW,)
    bg = key == jnp.iinfo(jnp.int32).max
    plane = key & ((1 << pb) - 1)
    prim = jnp.where(bg, 0, (key >> pb) & ((1 << gb) - 1))
    depth = jax.lax.bitcast_convert_type(key & ~((1 << (pb + gb)) - 1), jnp.float32)
    x = o + depth[:, None] * d

    prim_geom = jnp.asarray(np.concatenate([tables.poly_geom, tables.quad_geom]))
    ridx = prim_geom[prim]                                     # render index
    Ga = tables.poly_geom.shape[0]
    normal = jnp.zeros((H * W, 3))
    if poly is not None:
        n_tab = jnp.concatenate([poly[0], jnp.zeros((Ga, 1, 3))], 1)
        n_tab = n_tab.reshape(-1, 3)
        pi = jnp.clip(prim, 0, Ga - 1) * (tables.num_planes + 1)
        pi = pi + jnp.minimum(plane, tables.num_planes)
        normal = n_tab[pi]
    if quad is not None:
        R, centre = quad
        e = jnp.clip(prim - Ga, 0, R.shape[0] - 1)
        Re = R[e]
        xl = jnp.einsum("mi,mij->mj", x - centre[e], Re)
        is_q = plane == (1 << pb) - 1
        caps = jnp.asarray(tables.quad_n)[e, jnp.minimum(plane, 1)]
        nl = jnp.where(is_q[:, None], jnp.asarray(tables.quad_q)[e] * xl, caps)
        nq = jnp.einsum("mij,mj->mi", Re, nl)
        normal = jnp.where((prim >= Ga)[:, None], nq, normal)
    normal = normal / jnp.maximum(jnp.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)

    L = params.light_dir / jnp.linalg.norm(params.light_dir)
    lam = jnp.maximum(-normal @ L, 0.0)
    if tables.shadows:
        eps = 1e-4
        lit = ~_any_hit(tables, poly, quad, x + eps * normal, -L, eps)
        lam = jnp.where(lit, lam, 0.0)
    head = jnp.maximum(normal @ Rc[:, 2], 0.0)  # MuJoCo: along the view axis
    light = (params.ambient + lam[:, None] * params.light_diffuse
             + head[:, None] * params.head_diffuse)
    rgb = params.rgb[ridx] * light
    rgb = jnp.where(bg[:, None], 0.0, rgb)
    img = jnp.clip(jnp.round(rgb * 255), 0, 255).astype(jnp.uint8)
    seg = jnp.where(bg, -1, jnp.asarray(tables.geom_ids)[ridx])
    return img.reshape(H, W, 3), seg.reshape(H, W)


def render(tables: RenderTables, params: RenderParams, data: Any) -> jax.Array:
    """uint8 (H, W, 3) RGB frame of one env; vmap over envs."""
    return render_with_segmentation(tables, params, data)[0]
