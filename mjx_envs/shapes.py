"""Peg cross-sections of the ten tasks, and the convex pieces MJX can collide.

MJX collides convex shapes only, so every peg is a union of convex polygons
(extruded to prisms) and every hole is the fixture block minus the peg outline
grown by the clearance, cut into convex pieces. Everything is generated from
2-D outlines here; nothing is hand-typed per task. `PEG_TASKS` is the task
registry: every task-keyed value (outline, reward weights) lives in its entry.

Units: metres. The peg's insertion axis is z; outlines live in the x-y plane
of the peg frame, centred on the peg's axis.

Sources: the seven convex sections follow the MIT `tactile_envs` assets as
listed in SPEC.md section 1. X-shape, V-shape and RJ45 are new in the paper and
their dimensions are not given there: our readings are in their entries'
`dimensions_note` (joined in `NEW_SHAPES_NOTE`).
"""
from __future__ import annotations

import dataclasses
import math
import types
from typing import Callable, Mapping

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry import Polygon, box as shapely_box
from shapely.ops import unary_union

MM = 1e-3
PEG_HEIGHT = 30 * MM
DEFAULT_CLEARANCE = 1.25 * MM
MAX_MESH_VERTICES = 16


def _rect(w: float, h: float, cx: float = 0.0, cy: float = 0.0, angle_deg: float = 0.0) -> Polygon:
    poly = shapely_box(cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)
    return affinity.rotate(poly, angle_deg, origin=(0.0, 0.0)) if angle_deg else poly


def _regular_triangle(side: float) -> Polygon:
    r = side / math.sqrt(3.0)  # circumradius; centroid at the origin
    pts = [(r * math.cos(a), r * math.sin(a)) for a in np.deg2rad([90.0, 210.0, 330.0])]
    return Polygon(pts)


def _trapezoid(bottom: float, top: float, height: float) -> Polygon:
    # Centred on the centroid of the area so the peg axis sits at its middle.
    poly = Polygon([(-bottom / 2, -height / 2), (bottom / 2, -height / 2),
                    (top / 2, height / 2), (-top / 2, height / 2)])
    c = poly.centroid
    return affinity.translate(poly, -c.x, -c.y)


def _rhombus(d_x: float, d_y: float) -> Polygon:
    return Polygon([(d_x / 2, 0.0), (0.0, d_y / 2), (-d_x / 2, 0.0), (0.0, -d_y / 2)])


def _v_shape(length: float, width: float, opening_deg: float) -> list[Polygon]:
    """A chevron cut along its axis into two convex quadrilaterals."""
    k = 1.0 / math.tan(math.radians(opening_deg / 2))  # slope of the arms
    rise = length * math.cos(math.radians(opening_deg / 2))
    thick = width * math.sqrt(1 + k * k)  # vertical thickness giving arm width `width`
    halves = [Polygon([(0.0, 0.0), (s * rise / k, rise), (s * (rise - thick) / k, rise), (0.0, thick)])
              for s in (-1.0, 1.0)]
    c = unary_union(halves).centroid
    return [affinity.translate(h, -c.x, -c.y) for h in halves]


def _x_shape(bar_length: float, bar_width: float) -> list[Polygon]:
    """Two bars crossing at right angles, rotated 45 deg, as three disjoint convex pieces
    (one long bar and two stubs: overlapping pieces double-count contacts)."""
    long_bar = _rect(bar_width, bar_length, angle_deg=45.0)
    stub_len = (bar_length - bar_width) / 2
    offset = bar_width / 2 + stub_len / 2
    return [long_bar] + [_rect(stub_len, bar_width, s * offset, 0.0, angle_deg=45.0) for s in (-1, 1)]


def _rj45(body_w: float, body_h: float, tab_w: float, tab_h: float) -> list[Polygon]:
    """A plug body with a latch tab on the middle of its top side, the bounding box centred on the axis."""
    return [_rect(body_w, body_h, 0.0, -tab_h / 2), _rect(tab_w, tab_h, 0.0, body_h / 2)]


@dataclasses.dataclass(frozen=True)
class PegTask:
    """One task: its peg's cross-section and the reward weights that depend on the task.

    Everything keyed by task (env, presets, CLIs, tests) reads `PEG_TASKS`, so a
    new peg shape is one entry there.
    """
    pieces: Callable[[], list[Polygon]]   # convex pieces (metres) whose union is the cross-section
    insertion_weight: float = 40.0        # w_i of the insertion stage (paper: 70 for RJ45, else 40)
    force_weight: float = 0.5             # w_f of the force penalty (paper: 0.8 X, 0.5 V; 0.5 elsewhere, ours)
    dimensions_note: str = ""             # our reading of dimensions the paper does not give


PEG_TASKS: Mapping[str, PegTask] = types.MappingProxyType({
    "square": PegTask(lambda: [_rect(30 * MM, 30 * MM)]),
    "rectangle": PegTask(lambda: [_rect(20 * MM, 10 * MM)]),
    "horizontal": PegTask(lambda: [_rect(60 * MM, 20 * MM)]),
    "vertical": PegTask(lambda: [_rect(20 * MM, 50 * MM)]),
    "triangle": PegTask(lambda: [_regular_triangle(30 * MM)]),
    "trapezoid": PegTask(lambda: [_trapezoid(40 * MM, 25 * MM, 12.99 * MM)]),
    "rhombus": PegTask(lambda: [_rhombus(30 * MM, 50 * MM)]),
    "x_shape": PegTask(lambda: _x_shape(50 * MM, 14 * MM), force_weight=0.8,
                       dimensions_note="two 50x14 mm bars crossing at right angles, rotated 45 deg"),
    "v_shape": PegTask(lambda: _v_shape(40 * MM, 12 * MM, 60.0), force_weight=0.5,
                       dimensions_note="two 40x12 mm bars meeting at the bottom at a 60 deg opening"),
    "rj45": PegTask(lambda: _rj45(24 * MM, 16 * MM, 8 * MM, 4 * MM), insertion_weight=70.0,
                    dimensions_note="8P8C plug scaled 2x (body 24x16 mm, latch tab 8x4 mm centred on a "
                                    "long side)"),
})
TASKS = tuple(PEG_TASKS)

NEW_SHAPES_NOTE = "; ".join(f"{name}: {t.dimensions_note}" for name, t in PEG_TASKS.items()
                            if t.dimensions_note) + ". Chosen by us: the paper gives no dimensions."


def peg_task(task: str) -> PegTask:
    """The registry entry of `task`; ValueError naming the allowed tasks."""
    if task not in PEG_TASKS:
        raise ValueError(f"unknown task {task!r}; allowed: {', '.join(TASKS)}")
    return PEG_TASKS[task]


def peg_pieces_2d(task: str) -> list[Polygon]:
    """Convex polygons whose union is the peg's cross-section."""
    return peg_task(task).pieces()


def _as_polygons(geom) -> list[Polygon]:
    if geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    return [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon) and g.area > 0]


def convex_decompose(poly: Polygon, tol: float = 1e-9) -> list[Polygon]:
    """Cut a polygon (holes allowed) into convex pieces by vertical slabs.

    Between two consecutive vertex x-coordinates no edge ends, so every
    connected part of a slab is a trapezoid: convex by construction. Adjacent
    slab pieces are then merged greedily while their union stays convex, which
    turns e.g. the square-hole fixture into four boxes.
    """
    xs = sorted({round(x, 12) for ring in [poly.exterior, *poly.interiors] for x, _ in ring.coords})
    ymin, ymax = poly.bounds[1] - 1.0, poly.bounds[3] + 1.0
    pieces: list[Polygon] = []
    for x0, x1 in zip(xs[:-1], xs[1:]):
        if x1 - x0 < tol:
            continue
        slab = shapely_box(x0, ymin, x1, ymax)
        pieces += [_simplify(p) for p in _as_polygons(poly.intersection(slab)) if p.area > tol * tol]
    return _merge_convex(pieces)


def _simplify(p: Polygon) -> Polygon:
    return shapely.set_precision(p.simplify(1e-9), 1e-9).normalize()


def _is_convex(p: Polygon, tol: float = 1e-12) -> bool:
    return abs(p.convex_hull.area - p.area) <= tol + 1e-9 * p.area


def _merge_convex(pieces: list[Polygon]) -> list[Polygon]:
    merged = True
    while merged:
        merged = False
        for i in range(len(pieces)):
            for j in range(i + 1, len(pieces)):
                a, b = pieces[i], pieces[j]
                if a.intersection(b).length <= 0:  # must share an edge
                    continue
                u = unary_union([a, b])
                if isinstance(u, Polygon) and _is_convex(u) and len(u.exterior.coords) - 1 <= MAX_MESH_VERTICES // 2:
                    pieces[i] = _simplify(u)
                    del pieces[j]
                    merged = True
                    break
            if merged:
                break
    return pieces


@dataclasses.dataclass(frozen=True)
class Prism:
    """A convex vertical prism: a convex 2-D polygon extruded over [z0, z1].

    `as_box` is set when the polygon is a rectangle, so the scene can use an
    MJX box (cheaper and exact) instead of a mesh.
    """
    polygon: tuple[tuple[float, float], ...]  # counter-clockwise, no repeat
    z0: float
    z1: float

    def vertices(self) -> np.ndarray:
        xy = np.asarray(self.polygon)
        bottom = np.c_[xy, np.full(len(xy), self.z0)]
        top = np.c_[xy, np.full(len(xy), self.z1)]
        return np.concatenate([bottom, top])

    def as_box(self):
        """(centre, half_size, yaw) if the polygon is a rectangle, else None."""
        xy = np.asarray(self.polygon)
        if len(xy) != 4:
            return None
        edges = np.roll(xy, -1, axis=0) - xy
        lengths = np.linalg.norm(edges, axis=1)
        cosines = np.sum(edges * np.roll(edges, -1, axis=0), axis=1) / (lengths * np.roll(lengths, -1))
        if np.any(np.abs(cosines) > 1e-7):
            return None
        e0, e1 = edges[0], edges[1]
        centre = np.r_[xy.mean(0), (self.z0 + self.z1) / 2]
        half = np.array([np.linalg.norm(e0) / 2, np.linalg.norm(e1) / 2, (self.z1 - self.z0) / 2])
        yaw = math.atan2(e0[1], e0[0])
        return centre, half, yaw


def placement(mesh: Prism, prism: Prism, tol: float = 1e-9):
    """(pos, quat) of a rigid motion taking the centred prism `mesh` onto `prism`, or None.

    A mirror image counts: a prism is symmetric in z, so a reflection of its
    polygon is a half turn about a horizontal axis. Congruent pieces (the X hole's
    walls, the V peg's bars) then share one mesh, and MJX compiles one collision
    function per distinct mesh (mujoco.mjx collision_driver), not per geom.
    """
    a, b = np.asarray(mesh.polygon), np.asarray(prism.polygon)
    centre = b.mean(0)
    b = b - centre
    if len(a) != len(b) or abs((mesh.z1 - mesh.z0) - (prism.z1 - prism.z0)) > tol:
        return None
    pos = np.r_[centre, (prism.z0 + prism.z1) / 2]
    for flip in (False, True):
        src = a[::-1] * (1.0, -1.0) if flip else a     # the x-axis mirror, still counter-clockwise
        for k in range(len(b)):
            yaw = math.atan2(b[k, 1], b[k, 0]) - math.atan2(src[0, 1], src[0, 0])
            c, s = math.cos(yaw), math.sin(yaw)
            if np.allclose(src @ np.array([[c, s], [-s, c]]), np.roll(b, -k, axis=0), rtol=0, atol=tol):
                h = yaw / 2     # yaw about z after (flip) a half turn about x
                return pos, (np.array([0.0, math.cos(h), math.sin(h), 0.0]) if flip
                             else np.array([math.cos(h), 0.0, 0.0, math.sin(h)]))
    return None


def centred(prism: Prism) -> Prism:
    """`prism` moved so its vertex mean is the origin and its z range symmetric: a shared mesh's own frame."""
    xy = np.asarray(prism.polygon)
    xy = xy - xy.mean(0)
    h = (prism.z1 - prism.z0) / 2
    return Prism(tuple((float(x), float(y)) for x, y in xy), -h, h)


def _prism(poly: Polygon, z0: float, z1: float) -> Prism:
    poly = shapely.geometry.polygon.orient(_simplify(poly), 1.0)
    coords = tuple((float(x), float(y)) for x, y in poly.exterior.coords[:-1])
    if 2 * len(coords) > MAX_MESH_VERTICES:
        raise ValueError(f"piece with {len(coords)} corners exceeds {MAX_MESH_VERTICES} prism vertices")
    return Prism(coords, z0, z1)


@dataclasses.dataclass(frozen=True)
class TaskGeometry:
    """Everything the scene needs to know about one peg/hole pair."""
    task: str
    peg: tuple[Prism, ...]          # in the peg frame: tip at z = 0, top at PEG_HEIGHT
    hole_walls: tuple[Prism, ...]   # in the fixture frame: top surface at z = 0
    fixture_floor: Prism            # the block below the hole
    peg_outline: Polygon
    hole_outline: Polygon
    clearance: float
    hole_depth: float
    fixture_half_width: float

    @property
    def peg_half_extent_xy(self) -> np.ndarray:
        x0, y0, x1, y1 = self.peg_outline.bounds
        return np.array([max(-x0, x1), max(-y0, y1)])


def task_geometry(task: str, clearance: float = DEFAULT_CLEARANCE, hole_depth: float = 25 * MM,
                  fixture_half_width: float = 80 * MM, fixture_height: float = 50 * MM) -> TaskGeometry:
    """Peg prisms and hole-wall prisms for a task, from its 2-D outline."""
    peg = peg_task(task)
    if not (0.1 * MM <= clearance <= 5 * MM):
        raise ValueError(f"clearance {clearance!r} m out of range; allowed: 0.0001 to 0.005 m "
                         f"(default {DEFAULT_CLEARANCE})")
    pieces = peg.pieces()
    outline = unary_union(pieces)
    hole = outline.buffer(clearance, join_style="mitre", mitre_limit=10.0)
    hole = _simplify(hole)
    block = shapely_box(-fixture_half_width, -fixture_half_width, fixture_half_width, fixture_half_width)
    walls = convex_decompose(block.difference(hole))
    floor_top = -hole_depth
    return TaskGeometry(
        task=task,
        peg=tuple(_prism(p, 0.0, PEG_HEIGHT) for p in pieces),
        hole_walls=tuple(_prism(w, floor_top, 0.0) for w in walls),
        fixture_floor=_prism(block, -fixture_height, floor_top),
        peg_outline=outline,
        hole_outline=hole,
        clearance=clearance,
        hole_depth=hole_depth,
        fixture_half_width=fixture_half_width,
    )
