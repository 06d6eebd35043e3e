"""Plan FOV-feasible polylines for a unicycle with a forward camera and several features.

A path is a sequence of straight segments, each driven forwards or backwards at a constant
heading, joined by rotations in place (free in length). It keeps every feature in view when

* on each segment, every feature's bearing from the camera satisfies ``|beta| <= L`` at both
  ends (``L = Delta - plan_margin``): along a straight line at constant heading the camera
  also moves on a straight line, and the direction from it to a fixed point is monotone, so
  both ends suffice (the argument of
  :func:`vslam_fg.control.shortest.straight_line_feasible`, extended to ``d != 0``);
* at each vertex the rotation goes the short way between two headings that are both feasible
  there: for a fixed axle position ``d beta_i / d phi = -(1 + d cos(beta_i) / rho_i) < 0``
  (for ``d < rho_i``), so the feasible headings form one interval narrower than ``2 Delta``
  and the short arc between two of its points stays inside it;
* the axle segment keeps ``clearance_m`` from every feature.

The search (derived here, not taken from the papers) is Dijkstra on a grid graph whose edges
are the feasible segments between nearby nodes (plus the start and the goal), followed by
greedy string pulling (jump to the farthest feasible vertex) and a local descent that moves
each vertex to shorten the path while keeping it feasible. The result approximates the
shortest FOV-feasible path of Bhattacharya, Murrieri and Bicchi (T-RO 2007) and Salaris et
al. (T-RO 2010), whose optimal words are made of straight lines and logarithmic spirals; a
polyline replaces each spiral arc by chords, so its length is an upper bound on the optimum.
"""

from __future__ import annotations

import heapq
import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vslam_fg.errors import ConfigError
from vslam_fg.geometry.se2 import wrap_angle

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, kw_only=True)
class PlannerParams:
    """Parameters of the polyline planner.

    Attributes:
        spacing_m: grid spacing of the search graph, metres.
        radius_m: nodes closer than this are joined by a candidate edge, metres.
        region_margin_m: the grid covers the start, goal and features plus this margin, metres.
        clearance_m: minimum distance of the axle path from every feature, metres.
        plan_margin_rad: the plan keeps bearings within ``Delta - plan_margin``, radians.
        refine_iters: passes of the local vertex descent.
        fallback_levels: when the search fails, retry this many times with the grid
            spacing (and the edge radius, down to ``1.5 spacing``) halved.
        endpoint_rays: add graph nodes along the feasible directions of motion from the
            start and the goal (finds plans where the features nearly fill the FOV and the
            feasible cone is narrower than the grid's angular resolution).
    """

    spacing_m: float = 0.2
    radius_m: float = 1.2
    region_margin_m: float = 2.0
    clearance_m: float = 0.3
    plan_margin_rad: float = math.radians(1.0)
    refine_iters: int = 16
    fallback_levels: int = 0
    endpoint_rays: bool = False

    def __post_init__(self) -> None:
        for name in ("spacing_m", "radius_m", "region_margin_m", "clearance_m"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val > 0):
                raise ConfigError(f"{name} must be positive, got {val}")
        if self.radius_m < self.spacing_m * math.sqrt(2.0):
            raise ConfigError(
                f"radius_m ({self.radius_m}) must be at least sqrt(2) * spacing_m "
                f"({self.spacing_m})"
            )
        if self.plan_margin_rad < 0 or self.refine_iters < 0:
            raise ConfigError("plan_margin_rad and refine_iters must be >= 0")
        if self.fallback_levels < 0:
            raise ConfigError(f"fallback_levels must be >= 0, got {self.fallback_levels}")


@dataclass(frozen=True, kw_only=True)
class FovPlan:
    """A FOV-feasible polyline from the start position to the goal position.

    Attributes:
        waypoints_xy: (M+1, 2) vertices in the goal frame, metres; the first is the start,
            the last the goal.
        headings_rad: (M,) robot heading on each segment, radians.
        directions: (M,) +1 to drive forwards on the segment, -1 backwards.
        length_m: total length, metres.
    """

    waypoints_xy: FloatArray
    headings_rad: FloatArray
    directions: IntArray
    length_m: float

    @property
    def n_segments(self) -> int:
        """Return the number of straight segments ``M``."""
        return int(self.headings_rad.shape[0])


def _bearings_ok(
    p_xy: FloatArray, heading_rad: FloatArray, feats: FloatArray, limit_rad: float, d: float
) -> NDArray[np.bool_]:
    """Tell, per row, whether every feature is within ``limit`` of the camera axis.

    Args:
        p_xy: (E, 2) axle positions.
        heading_rad: (E,) headings.
        feats: (N, 2) features.
        limit_rad: bearing limit.
        d: camera offset ahead of the axle, metres.
    """
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    cx = p_xy[:, 0] + d * c
    cy = p_xy[:, 1] + d * s
    ang = np.arctan2(feats[None, :, 1] - cy[:, None], feats[None, :, 0] - cx[:, None])
    beta = wrap_angle(ang - heading_rad[:, None])
    out: NDArray[np.bool_] = np.all(np.abs(beta) <= limit_rad, axis=1)
    return out


def segment_directions(
    a_xy: ArrayLike,
    b_xy: ArrayLike,
    features_xy: ArrayLike,
    limit_rad: float,
    forward_m: float,
    clearance_m: float,
) -> IntArray:
    """Return, per segment, +1 if it can be driven forwards, -1 backwards, 0 if infeasible.

    Feasibility is symmetric: ``b -> a`` uses the same two headings. Segments of zero length
    are feasible forwards when the features are in view at heading 0 of ``a`` only if the
    caller checks it; here they get 0.

    Args:
        a_xy: (E, 2) segment starts, metres.
        b_xy: (E, 2) segment ends, metres.
        features_xy: (N, 2) features, metres.
        limit_rad: bearing limit ``L``, radians.
        forward_m: camera offset ``d``, metres.
        clearance_m: minimum distance from the axle segment to every feature, metres.

    Returns:
        (E,) int64 in {-1, 0, 1}.
    """
    a = np.asarray(a_xy, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(b_xy, dtype=np.float64).reshape(-1, 2)
    f = np.asarray(features_xy, dtype=np.float64).reshape(-1, 2)
    ab = b - a
    length = np.hypot(ab[:, 0], ab[:, 1])
    h = np.arctan2(ab[:, 1], ab[:, 0])
    # Clearance: distance from each feature to the segment.
    safe_len = np.where(length > 0, length, 1.0)
    t = ((f[None, :, 0] - a[:, None, 0]) * ab[:, None, 0]) + (
        (f[None, :, 1] - a[:, None, 1]) * ab[:, None, 1]
    )
    t = np.clip(t / (safe_len[:, None] ** 2), 0.0, 1.0)
    qx = a[:, None, 0] + t * ab[:, None, 0] - f[None, :, 0]
    qy = a[:, None, 1] + t * ab[:, None, 1] - f[None, :, 1]
    clear = np.all(np.hypot(qx, qy) >= clearance_m, axis=1) & (length > 0)
    out = np.zeros(a.shape[0], dtype=np.int64)
    for sign, hh in ((1, h), (-1, h + math.pi)):
        ok = clear & _bearings_ok(a, hh, f, limit_rad, forward_m)
        ok &= _bearings_ok(b, hh, f, limit_rad, forward_m)
        out = np.where(ok & (out == 0), sign, out)
    return out


def heading_feasible(
    p_xy: ArrayLike, heading_rad: float, features_xy: ArrayLike, limit_rad: float, d: float
) -> bool:
    """Tell whether every feature is within ``limit`` at axle position ``p`` and heading."""
    p = np.asarray(p_xy, dtype=np.float64).reshape(1, 2)
    f = np.asarray(features_xy, dtype=np.float64).reshape(-1, 2)
    return bool(_bearings_ok(p, np.array([heading_rad]), f, limit_rad, d)[0])


def _dijkstra(n: int, edges: IntArray, weights: FloatArray, src: int, dst: int) -> list[int]:
    """Return the node sequence of a shortest path ``src -> dst`` (empty if none)."""
    adj: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for (i, j), wgt in zip(edges.tolist(), weights.tolist(), strict=True):
        adj[i].append((j, wgt))
        adj[j].append((i, wgt))
    dist = [math.inf] * n
    prev = [-1] * n
    dist[src] = 0.0
    heap = [(0.0, src)]
    while heap:
        dcur, u = heapq.heappop(heap)
        if dcur > dist[u]:
            continue
        if u == dst:
            break
        for v, wgt in adj[u]:
            nd = dcur + wgt
            if nd < dist[v]:
                dist[v] = nd
                prev[v] = u
                heapq.heappush(heap, (nd, v))
    if not math.isfinite(dist[dst]):
        return []
    path = [dst]
    while path[-1] != src:
        path.append(prev[path[-1]])
    return path[::-1]


def _feasible_chain(pts: FloatArray, check: _Checker) -> bool:
    return bool(np.all(check(pts[:-1], pts[1:]) != 0))


class _Checker:
    """Segment check bound to the features and limits (a plain callable)."""

    def __init__(self, feats: FloatArray, limit: float, d: float, clearance: float) -> None:
        self.feats, self.limit, self.d, self.clearance = feats, limit, d, clearance

    def __call__(self, a: FloatArray, b: FloatArray) -> IntArray:
        return segment_directions(a, b, self.feats, self.limit, self.d, self.clearance)


def _string_pull(pts: FloatArray, check: _Checker) -> FloatArray:
    """Keep, from each vertex, the farthest later vertex reachable by one feasible segment."""
    out = [0]
    i = 0
    n = pts.shape[0]
    while i < n - 1:
        cand = np.arange(i + 1, n)
        ok = check(np.repeat(pts[i : i + 1], cand.size, axis=0), pts[cand]) != 0
        j = int(cand[np.nonzero(ok)[0][-1]]) if bool(np.any(ok)) else i + 1
        out.append(j)
        i = j
    return pts[out]


def _refine(pts: FloatArray, check: _Checker, step_m: float, iters: int) -> FloatArray:
    """Move interior vertices to shorten the polyline while every segment stays feasible."""
    p = pts.copy()
    g = np.linspace(-1.0, 1.0, 5)
    offs = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    step = step_m
    for _ in range(iters):
        for k in range(1, p.shape[0] - 1):
            cand = p[k] + step * offs
            ok = (check(np.repeat(p[k - 1 : k], len(cand), 0), cand) != 0) & (
                check(cand, np.repeat(p[k + 1 : k + 2], len(cand), 0)) != 0
            )
            if not bool(np.any(ok)):
                continue
            cost = np.hypot(*(cand - p[k - 1]).T) + np.hypot(*(p[k + 1] - cand).T)
            cost = np.where(ok, cost, np.inf)
            p[k] = cand[int(np.argmin(cost))]
        # Drop vertices that became unnecessary.
        keep = [0]
        for k in range(1, p.shape[0] - 1):
            seg = check(p[keep[-1] : keep[-1] + 1], p[k + 1 : k + 2])
            if int(seg[0]) == 0:
                keep.append(k)
        keep.append(p.shape[0] - 1)
        p = p[keep]
        step *= 0.6
    return p


def _ray_nodes(
    q: FloatArray, f: FloatArray, limit: float, d: float, spacing: float, radius: float
) -> FloatArray:
    """Return points along the feasible directions of motion from ``q`` (forwards and back).

    Where the features nearly fill the FOV the feasible headings form a narrow interval that
    the grid may miss; these rays give the endpoint its own candidate edges.
    """
    hs = np.linspace(-math.pi, math.pi, 180, endpoint=False)
    ok = _bearings_ok(np.repeat(q[None], hs.size, 0), hs, f, limit, d)
    hs = hs[ok]
    if hs.size == 0:
        return np.zeros((0, 2))
    dist = np.arange(1, int(radius / spacing) + 1) * spacing
    u = np.stack([np.cos(hs), np.sin(hs)], axis=1)
    u = np.vstack([u, -u])
    out: FloatArray = (q[None, None, :] + dist[None, :, None] * u[:, None, :]).reshape(-1, 2)
    return out


def _grid_search(
    s: FloatArray,
    g: FloatArray,
    f: FloatArray,
    check: _Checker,
    h: float,
    radius: float,
    params: PlannerParams,
) -> FloatArray | None:
    """Return a feasible polyline ``s -> g`` from Dijkstra on a grid graph, or None."""
    allp = np.vstack([s, g, f])
    lo = allp.min(axis=0) - params.region_margin_m
    hi = allp.max(axis=0) + params.region_margin_m
    xs = np.arange(lo[0], hi[0] + 0.5 * h, h)
    ys = np.arange(lo[1], hi[1] + 0.5 * h, h)
    nx, ny = xs.size, ys.size
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    rays = [
        _ray_nodes(q, f, check.limit, check.d, h, radius)
        if params.endpoint_rays
        else np.zeros((0, 2))
        for q in (s, g)
    ]
    extra = np.vstack([*rays, s, g])
    nodes = np.vstack([np.stack([gx.ravel(), gy.ravel()], axis=1), extra])
    n = nodes.shape[0]
    idx = np.arange(nx * ny).reshape(nx, ny)
    r_cells = int(radius / h)
    pairs = []
    for di in range(0, r_cells + 1):
        for dj in range(-r_cells, r_cells + 1):
            if (di == 0 and dj <= 0) or math.hypot(di, dj) * h > radius:
                continue
            a = idx[: nx - di, max(0, -dj) : ny - max(0, dj)]
            b = idx[di:nx, max(0, dj) : ny + min(0, dj)]
            pairs.append(np.stack([a.ravel(), b.ravel()], axis=1))
    others = np.arange(n)
    for k in range(nx * ny, n):
        near = others[(np.hypot(*(nodes - nodes[k]).T) <= radius) & (others != k)]
        pairs.append(np.stack([np.full(near.size, k), near], axis=1))
    # the rays of an endpoint are joined to it whatever their length
    base = nx * ny
    for q_idx, ray in zip((n - 2, n - 1), rays, strict=True):
        ids = np.arange(base, base + ray.shape[0])
        pairs.append(np.stack([np.full(ids.size, q_idx), ids], axis=1))
        base += ray.shape[0]
    edges = np.vstack(pairs).astype(np.int64)
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    dirs = check(nodes[edges[:, 0]], nodes[edges[:, 1]])
    edges = edges[dirs != 0]
    w = np.hypot(*(nodes[edges[:, 1]] - nodes[edges[:, 0]]).T)
    path = _dijkstra(n, edges, w, n - 2, n - 1)
    if not path:
        return None
    pts = _string_pull(nodes[path], check)
    pts = _refine(pts, check, 0.5 * h, params.refine_iters)
    if not _feasible_chain(pts, check):
        return None
    return pts


def plan_fov_path(
    start_xy: ArrayLike,
    goal_xyt: ArrayLike,
    features_xy: ArrayLike,
    *,
    delta_rad: float,
    forward_m: float,
    params: PlannerParams,
) -> FovPlan | None:
    """Plan a short FOV-feasible polyline from ``start_xy`` to the goal position.

    The goal heading must be feasible at the goal (the features are in view in the goal
    image); the rotation from the last segment's heading to it is then feasible too.

    Args:
        start_xy: (2,) start axle position in the goal frame, metres.
        goal_xyt: (3,) goal pose, usually ``(0, 0, 0)``.
        features_xy: (N, 2) features in the same frame, metres.
        delta_rad: usable half FOV ``Delta``, radians.
        forward_m: camera offset ``d``, metres.
        params: planner parameters.

    Returns:
        The plan, or None if the search found no feasible path (then the start or the goal is
        outside the feasible region, or the region is disconnected at this resolution).
    """
    s = np.asarray(start_xy, dtype=np.float64).reshape(2)
    g3 = np.asarray(goal_xyt, dtype=np.float64).reshape(3)
    g = g3[:2]
    f = np.asarray(features_xy, dtype=np.float64).reshape(-1, 2)
    limit = delta_rad - params.plan_margin_rad
    if not limit > 0:
        raise ConfigError(f"plan margin {params.plan_margin_rad} leaves no FOV of {delta_rad}")
    check = _Checker(f, limit, forward_m, params.clearance_m)
    found: FloatArray | None = None
    if float(np.hypot(*(g - s))) < 1e-9 or int(check(s[None], g[None])[0]) != 0:
        found = np.stack([s, g])
    else:
        spacing, radius = params.spacing_m, params.radius_m
        for _ in range(1 + params.fallback_levels):
            found = _grid_search(s, g, f, check, spacing, radius, params)
            if found is not None:
                break
            logger.debug("no plan at %.3f m spacing; refining the grid", spacing)
            spacing *= 0.5
            radius = max(0.5 * radius, 1.5 * spacing)
    if found is None:
        return None
    pts = found
    dirs = check(pts[:-1], pts[1:])
    seg = pts[1:] - pts[:-1]
    heading = np.arctan2(seg[:, 1], seg[:, 0]) + np.where(dirs < 0, math.pi, 0.0)
    length = float(np.sum(np.hypot(seg[:, 0], seg[:, 1])))
    if pts.shape[0] == 2 and float(np.hypot(*seg[0])) < 1e-9:
        return FovPlan(
            waypoints_xy=pts[:1],
            headings_rad=np.zeros(0),
            directions=np.zeros(0, dtype=np.int64),
            length_m=0.0,
        )
    return FovPlan(
        waypoints_xy=pts,
        headings_rad=wrap_angle(heading),
        directions=dirs.astype(np.int64),
        length_m=length,
    )
