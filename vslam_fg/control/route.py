"""Route following over the topological map: servo to each node's pose and features in turn.

A route ``A -> B -> C`` (:meth:`vslam_fg.maps.topological.TopologicalMap.route`) becomes a list
of :class:`SubGoal` (:func:`route_subgoals`): each carries the node's pose ``world_T_goal`` and
the world positions of the features its image shows (the landmarks the keyframe sees, from the
feature map). :class:`RouteFollower` (the stateful shell) drives the FOV-aware hybrid
controller (:class:`vslam_fg.control.hybrid.HybridController`) to the current sub-goal with the
estimated relative pose ``goal_T_robot = between(world_T_goal, world_T_robot_est)`` and the
features expressed in the goal frame, and switches to the next sub-goal when the controller
reports ``reached``. Intermediate nodes use a looser tolerance (``intermediate`` parameters)
than the final one.

Route thinning: consecutive keyframes of a map are a few decimetres apart, so
:func:`route_subgoals` keeps a node only when it is at least ``min_spacing_m`` from the last
kept one (the first and the last nodes are always kept).

No-plan rescue: when the controller finds no FOV-feasible plan to the current sub-goal from
the estimated pose (it would fall back to the unfiltered nominal law and lose the features),
:class:`RouteFollower` replaces the sub-goal by :func:`rescue_subgoals`: a subset of its
features (with the node image's spare ones) that a plan keeps in view, or a step-back pose on
the goal's optical axis (reached with the final tolerance) followed by one straight drive to
the goal with the features kept all along. Fewer than ``min_features`` (down to 2) are used
only when no larger set has a plan.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vslam_fg.control.fov import feature_bearings, within_view_limits
from vslam_fg.control.hybrid import ControlOutput, HybridController, HybridParams
from vslam_fg.control.planner import plan_fov_path
from vslam_fg.control.visibility import Evidence
from vslam_fg.errors import ConfigError
from vslam_fg.geometry.se2 import between, compose, inverse, transform_points, wrap_angle
from vslam_fg.maps.mapset import MapSet
from vslam_fg.maps.topological import Cost

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, kw_only=True)
class SubGoal:
    """One goal of a route.

    Attributes:
        world_T_goal: (3,) goal pose in the world (map) frame.
        landmark_id: (N,) ids of the goal image's features.
        features_world_xy: (N, 2) their world positions, metres.
        key: the keyframe key, or None for a virtual goal.
        final: True for the last goal of a route (tight tolerance).
        spare_id: (M,) ids of the node image's other features (not servoed on; a pool for
            :func:`rescue_subgoals`).
        spare_world_xy: (M, 2) their world positions, metres.
    """

    world_T_goal: FloatArray
    landmark_id: IntArray
    features_world_xy: FloatArray
    key: int | None = None
    final: bool = False
    spare_id: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    spare_world_xy: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))

    def with_spares(self) -> SubGoal:
        """Return a copy serving on its features and its spare ones (no spares left)."""
        return SubGoal(
            world_T_goal=self.world_T_goal,
            landmark_id=np.concatenate([self.landmark_id, self.spare_id]),
            features_world_xy=np.concatenate([self.features_world_xy, self.spare_world_xy]),
            key=self.key,
            final=self.final,
        )

    def features_goal_xy(self) -> FloatArray:
        """Return the features in the goal frame, (N, 2) metres."""
        return transform_points(inverse(self.world_T_goal), self.features_world_xy)

    def without(self, ids: ArrayLike) -> SubGoal:
        """Return a copy without the given feature ids."""
        keep = ~np.isin(self.landmark_id, np.asarray(ids, np.int64))
        return SubGoal(
            world_T_goal=self.world_T_goal,
            landmark_id=self.landmark_id[keep],
            features_world_xy=self.features_world_xy[keep],
            key=self.key,
            final=self.final,
            spare_id=self.spare_id,
            spare_world_xy=self.spare_world_xy,
        )


@dataclass(frozen=True, kw_only=True)
class MinDepth:
    """Least depth along the optical axis per landmark id (the vertical field of view).

    Attributes:
        landmark_id: (N,) sorted ids.
        depth_m: (N,) their least depths, metres
            (:func:`vslam_fg.control.fov.vertical_min_depth`); ids not listed get 0.
    """

    landmark_id: IntArray
    depth_m: FloatArray

    def __call__(self, landmark_id: ArrayLike) -> FloatArray:
        """Return the least depths of the given ids, (K,) metres."""
        ids = np.asarray(landmark_id, np.int64).reshape(-1)
        out = np.zeros(ids.shape[0])
        if self.landmark_id.shape[0] == 0 or ids.shape[0] == 0:
            return out
        pos = np.clip(np.searchsorted(self.landmark_id, ids), 0, self.landmark_id.shape[0] - 1)
        hit = self.landmark_id[pos] == ids
        out[hit] = self.depth_m[pos[hit]]
        return out


def _with_features(sub: SubGoal, keep: IntArray) -> SubGoal:
    """Return ``sub`` restricted to its features at the indices ``keep`` (others spare)."""
    drop = np.ones(sub.landmark_id.shape[0], dtype=bool)
    drop[keep] = False
    return SubGoal(
        world_T_goal=sub.world_T_goal,
        landmark_id=sub.landmark_id[keep],
        features_world_xy=sub.features_world_xy[keep],
        key=sub.key,
        final=sub.final,
        spare_id=np.concatenate([sub.spare_id, sub.landmark_id[drop]]),
        spare_world_xy=np.concatenate([sub.spare_world_xy, sub.features_world_xy[drop]]),
    )


def restrict_to_view(
    sub: SubGoal, *, delta_rad: float, forward_m: float, max_features: int, min_features: int
) -> SubGoal:
    """Keep the goal features that can be held in view: ``|beta| <= delta_rad`` at the goal.

    A feature near the image border at the goal is outside the controller's usable half FOV
    ``Delta`` there, so no path could keep it in view to the end. The features are ranked by
    ``|beta|`` at the goal (most central first); those inside ``delta_rad`` are kept, at most
    ``max_features`` of them, and at least ``min_features`` (the most central) when fewer are.
    """
    beta, _ = feature_bearings(np.zeros(3), sub.features_goal_xy(), forward_m)
    order = np.argsort(np.abs(beta), kind="stable")
    n_in = int(np.sum(np.abs(beta) <= delta_rad))
    n = min(max(n_in, min(min_features, order.shape[0])), max_features)
    keep = np.sort(order[:n])
    return _with_features(sub, keep)


def _goal_candidates(
    sub: SubGoal,
    anchor_xyt: ArrayLike,
    anchor_ids: ArrayLike | None,
    *,
    limit_rad: float,
    forward_m: float,
    max_range_m: float | None = None,
    min_depth: MinDepth | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
    """Return what the leg tests share: the goal features in the goal frame (N, 2), the anchor
    in the world (3,) and in the goal frame (3,), the bearings at the goal (N,), and the
    features in view at the goal (``|beta| <= limit_rad``, at most ``max_range_m`` from the
    camera and at least their ``min_depth`` deep, when given) and seen at the anchor (N,)."""
    feats = sub.features_goal_xy()
    anchor_w = np.asarray(anchor_xyt, np.float64).reshape(3)
    anchor = between(sub.world_T_goal, anchor_w)
    beta_g, _ = feature_bearings(np.zeros(3), feats, forward_m)
    md = None if min_depth is None else min_depth(sub.landmark_id)
    ok = within_view_limits(np.zeros(3), feats, forward_m, limit_rad, max_range_m, md)
    if anchor_ids is not None:
        ok &= np.isin(sub.landmark_id, np.asarray(anchor_ids, np.int64))
    return feats, anchor_w, anchor, beta_g, ok


def _most_central(sub: SubGoal, idx: IntArray, beta_g: FloatArray, max_features: int) -> SubGoal:
    """Return ``sub`` restricted to at most ``max_features`` of the features ``idx``, the
    most central at the goal (smallest ``|beta_g|``) first; the others become spares."""
    order = idx[np.argsort(np.abs(beta_g[idx]), kind="stable")][:max_features]
    return _with_features(sub, np.sort(order))


def leg_features(
    sub: SubGoal,
    anchor_xyt: ArrayLike,
    anchor_ids: ArrayLike | None,
    *,
    limit_rad: float,
    forward_m: float,
    clearance_m: float,
    max_features: int,
    evidence: Evidence | None = None,
    max_range_m: float | None = None,
    min_depth: MinDepth | None = None,
) -> SubGoal:
    """Keep the goal features that one straight leg from ``anchor`` to the goal keeps in view.

    A feature is kept when it is seen from the anchor (``anchor_ids``, the anchor image's
    ids; None: no such check), when ``|beta| <= limit_rad`` at the goal pose, and when the
    straight segment anchor -> goal, driven at one constant heading (forwards or backwards,
    whichever keeps more features), keeps ``|beta| <= limit_rad`` at both ends and passes
    ``clearance_m`` from it (:func:`vslam_fg.control.planner.segment_directions`; both ends
    suffice on a straight line), and, with ``evidence``, when the map vouches that nothing
    hides it anywhere along the segment (:class:`vslam_fg.control.visibility.MapEvidence`).
    The rotation in place at the goal from the segment heading to the goal heading then keeps
    them in view too (both headings are feasible there).

    Args:
        sub: the goal (all its features).
        anchor_xyt: (3,) pose the leg starts from, world frame.
        anchor_ids: ids seen at the anchor, or None.
        limit_rad: bearing limit, radians.
        forward_m: camera offset ``d``, metres.
        clearance_m: least distance of the axle path from a feature, metres.
        max_features: most features kept (the most central at the goal).
        evidence: occlusion test along the segment (None: none).
        max_range_m: farthest distance of a kept feature from the camera at both ends of
            the segment and at the goal, metres (None: no limit; the camera's depth limit is
            implied, depth <= range). Along a segment at constant heading the camera moves
            on a line, so the distance is convex and the ends suffice; during a rotation in
            place it grows with the angle between the optical axis and the feature, which is
            monotone in the heading, so the ends suffice there too.
        min_depth: least depth per feature (the vertical field of view; None: none), at
            both ends and at the goal: the depth is linear along the segment and
            ``rho cos(beta)`` is smallest at the largest ``|beta|`` of a rotation, an end.

    Returns:
        The goal restricted to those features (possibly none).
    """
    feats, anchor_w, anchor, beta_g, ok = _goal_candidates(
        sub,
        anchor_xyt,
        anchor_ids,
        limit_rad=limit_rad,
        forward_m=forward_m,
        max_range_m=max_range_m,
        min_depth=min_depth,
    )
    md = None if min_depth is None else min_depth(sub.landmark_id)
    if evidence is not None and bool(np.any(ok)):
        idx = np.flatnonzero(ok)
        ok[idx] = evidence(sub.landmark_id[idx], anchor_w[:2], sub.world_T_goal[:2])
    seg_len = float(np.hypot(anchor[0], anchor[1]))
    if seg_len < 1e-3:
        ok &= within_view_limits(anchor, feats, forward_m, limit_rad, max_range_m, md)
    else:
        # clearance: distance of each feature from the axle segment anchor -> goal (origin)
        u = -anchor[:2] / seg_len
        t = np.clip((feats - anchor[:2]) @ u, 0.0, seg_len)
        near = anchor[None, :2] + t[:, None] * u[None, :]
        ok &= np.hypot(*(feats - near).T) >= clearance_m
        h = math.atan2(u[1], u[0])
        best = np.zeros_like(ok)
        for heading in (h, h + math.pi):  # forwards, backwards
            ends_ok = np.ones_like(ok)
            for xy in (anchor[:2], np.zeros(2)):
                pose = np.array([xy[0], xy[1], heading])
                ends_ok &= within_view_limits(pose, feats, forward_m, limit_rad, max_range_m, md)
            good = ok & ends_ok
            if int(good.sum()) > int(best.sum()):
                best = good
        ok = best
    return _most_central(sub, np.flatnonzero(ok), beta_g, max_features)


def acquirable_features(
    sub: SubGoal,
    anchor_xyt: ArrayLike,
    anchor_ids: ArrayLike | None,
    *,
    limit_rad: float,
    forward_m: float,
    clearance_m: float,
    max_features: int,
    evidence: Evidence | None = None,
) -> SubGoal:
    """Keep goal features in view at the goal that some heading at the anchor sees together.

    The largest set of features inside ``limit_rad`` at the goal, seen at the anchor
    (``anchor_ids``), beyond ``clearance_m`` from it, whose directions from the anchor fit in
    a window of ``2 limit_rad`` (so that a rotation in place acquires them all): then both
    ends of the leg are FOV-feasible and the multi-segment planner
    (:func:`vslam_fg.control.planner.plan_fov_path`) can search between them. With
    ``evidence``, only features the map vouches for at both ends are kept (the planned path
    between them is not known here).
    """
    feats, anchor_w, anchor, beta_g, ok = _goal_candidates(
        sub, anchor_xyt, anchor_ids, limit_rad=limit_rad, forward_m=forward_m
    )
    if evidence is not None and bool(np.any(ok)):
        idx = np.flatnonzero(ok)
        ids = sub.landmark_id[idx]
        ok[idx] = evidence(ids, anchor_w[:2], anchor_w[:2]) & evidence(
            ids, sub.world_T_goal[:2], sub.world_T_goal[:2]
        )
    rel = feats - anchor[None, :2]
    ok &= np.hypot(rel[:, 0], rel[:, 1]) > clearance_m + forward_m
    idx = np.flatnonzero(ok)
    keep = np.zeros(0, dtype=np.int64)
    if idx.shape[0]:
        ang = np.arctan2(rel[idx, 1], rel[idx, 0])
        # window centred on each feature's direction in turn (bearings relative to it)
        d = np.abs(wrap_angle(ang[None, :] - ang[:, None] - limit_rad)) <= limit_rad
        best = int(np.argmax(d.sum(axis=1)))
        keep = idx[d[best]]
    return _most_central(sub, keep, beta_g, max_features)


def turn_at_goal(
    sub: SubGoal,
    anchor_xyt: ArrayLike,
    pool: SubGoal,
    *,
    limit_rad: float,
    forward_m: float,
    clearance_m: float,
    min_features: int,
    max_features: int,
    evidence: Evidence,
    max_range_m: float | None = None,
    min_depth: MinDepth | None = None,
) -> tuple[SubGoal, SubGoal] | None:
    """Reach a goal whose features the leg cannot keep: drive to its position, then turn.

    When no set of the goal image's features stays in view (and unoccluded) along the
    straight leg anchor -> goal, the leg is split: first the goal *position* at a heading
    ``h`` (the leg's direction, or its reverse), servoed on the features of ``pool`` (the
    anchor's image) and of the goal image that one straight drive keeps in view and that
    the map vouches for all along it (:func:`leg_features`); then a rotation in place at the
    goal position to the goal heading, which acquires the goal features the map vouches for
    at the goal (in view there by construction). ``pool`` may hold every mapped landmark:
    the occlusion evidence and the bearings at both ends decide (the anchor image need not
    have seen them; the rotation in place at the anchor acquires them).

    Returns:
        ``(q, goal)``: the intermediate sub-goal ``q`` (``key`` None, not final) and the goal
        restricted to its vouched features in view; None when ``q`` has fewer than
        ``min_features`` or the goal fewer than two (a goal image with fewer than
        ``min_features`` usable features keeps the ones it has).
    """
    anchor = np.asarray(anchor_xyt, np.float64).reshape(3)
    goal_xy = sub.world_T_goal[:2]
    _, _, _, beta_g, inside = _goal_candidates(
        sub,
        anchor,
        None,
        limit_rad=limit_rad,
        forward_m=forward_m,
        max_range_m=max_range_m,
        min_depth=min_depth,
    )
    gi = np.flatnonzero(inside & evidence(sub.landmark_id, goal_xy, goal_xy))
    # the goal image may hold fewer than min_features usable ones: the turn keeps what it has
    if gi.shape[0] < min(min_features, 2):
        return None
    final = _most_central(sub, gi, beta_g, max_features)
    ids, first = np.unique(
        np.concatenate([pool.landmark_id, pool.spare_id, sub.landmark_id, sub.spare_id]),
        return_index=True,
    )
    xy = np.concatenate(
        [pool.features_world_xy, pool.spare_world_xy, sub.features_world_xy, sub.spare_world_xy]
    )[first]
    d = goal_xy - anchor[:2]
    h = math.atan2(d[1], d[0]) if float(np.hypot(*d)) > 1e-3 else float(anchor[2])
    best: SubGoal | None = None
    for heading in (h, h + math.pi):
        q = SubGoal(
            world_T_goal=np.array([goal_xy[0], goal_xy[1], float(wrap_angle(heading))]),
            landmark_id=ids,
            features_world_xy=xy,
            key=None,
            final=False,
        )
        leg = leg_features(
            q,
            anchor,
            None,
            limit_rad=limit_rad,
            forward_m=forward_m,
            clearance_m=clearance_m,
            max_features=max_features,
            evidence=evidence,
            max_range_m=max_range_m,
            min_depth=min_depth,
        )
        if best is None or leg.landmark_id.shape[0] > best.landmark_id.shape[0]:
            best = leg
    if best is None or best.landmark_id.shape[0] < min_features:
        return None
    return best, final


def select_legs(
    candidates: list[SubGoal],
    start_xyt: ArrayLike,
    start_ids: ArrayLike | None,
    *,
    limit_rad: float,
    forward_m: float,
    clearance_m: float,
    min_features: int,
    max_features: int,
    max_leg_m: float,
    evidence: Evidence | None = None,
    pool: SubGoal | None = None,
    max_range_m: float | None = None,
    min_depth: MinDepth | None = None,
) -> list[SubGoal]:
    """Choose the route nodes to servo through: each leg one straight, FOV-feasible segment.

    Greedy from the start: the next sub-goal is the farthest candidate (at most
    ``max_leg_m`` away, the next one always allowed) for which :func:`leg_features` keeps at
    least ``min_features`` features, i.e. features seen at both ends and in view at both
    ends of a straight drive. Its features are restricted to those. The image of the chosen
    node (all its features) is the anchor of the next leg. When no candidate qualifies, the
    next one is taken with the features in view at its pose (:func:`restrict_to_view`), and
    the controller's planner (or its fallback) has to cope.

    Args:
        candidates: the route's nodes in order, full feature sets; the last is the goal.
        start_xyt: (3,) the robot's (estimated) pose, world frame.
        start_ids: ids of the robot's last image (None: unknown).
        limit_rad: bearing limit, radians.
        forward_m: camera offset ``d``, metres.
        clearance_m: least distance of a leg from a feature, metres.
        min_features: least number of features per leg.
        max_features: most features per leg.
        max_leg_m: longest leg, metres (the route hugs the mapped path through doors).
        evidence: occlusion test along a leg (None: none), passed to :func:`leg_features`
            and :func:`acquirable_features`; with it, a node no straight leg reaches is
            split by :func:`turn_at_goal`.
        pool: features :func:`turn_at_goal` may servo on (e.g. every mapped landmark;
            None: the previous node's image).
        max_range_m: farthest distance of a leg's features from the camera
            (:func:`leg_features`; None: no limit).
        min_depth: least depth per feature (:func:`leg_features`; None: none).

    Returns:
        The sub-goals; the last one is the last candidate, marked ``final``.
    """
    if not candidates:
        raise ConfigError("select_legs needs at least one candidate")
    anchor = np.asarray(start_xyt, np.float64).reshape(3)
    ids: ArrayLike | None = start_ids
    out: list[SubGoal] = []
    i, n = 0, len(candidates)
    while i < n:
        chosen: tuple[int, SubGoal] | None = None
        for j in range(n - 1, i - 1, -1):
            c = candidates[j]
            dist = float(np.hypot(*(c.world_T_goal[:2] - anchor[:2])))
            if j > i and dist > max_leg_m:
                continue
            leg = leg_features(
                c,
                anchor,
                ids,
                limit_rad=limit_rad,
                forward_m=forward_m,
                clearance_m=clearance_m,
                max_features=max_features,
                evidence=evidence,
                max_range_m=max_range_m,
                min_depth=min_depth,
            )
            if leg.landmark_id.shape[0] >= min_features:
                chosen = (j, leg)
                break
        if chosen is None and evidence is not None:
            turn = turn_at_goal(
                candidates[i],
                anchor,
                pool if pool is not None else candidates[max(i - 1, 0)],
                limit_rad=limit_rad,
                forward_m=forward_m,
                clearance_m=clearance_m,
                min_features=min_features,
                max_features=max_features,
                evidence=evidence,
                max_range_m=max_range_m,
                min_depth=min_depth,
            )
            if turn is not None:
                log.info("route: node %d reached by a straight leg, then a turn in place", i)
                q, leg = turn
                out.append(q)
                chosen = (i, leg)
        if chosen is None:
            log.info("route: no FOV-feasible straight leg to node %d; planner leg", i)
            # features vouched for at both ends first, then any seen at the anchor
            for ev in (evidence, None) if evidence is not None else (None,):
                leg = acquirable_features(
                    candidates[i],
                    anchor,
                    ids,
                    limit_rad=limit_rad,
                    forward_m=forward_m,
                    clearance_m=clearance_m,
                    max_features=max_features,
                    evidence=ev,
                )
                if leg.landmark_id.shape[0] >= min_features:
                    break
            if leg.landmark_id.shape[0] < min_features:
                leg = restrict_to_view(
                    candidates[i],
                    delta_rad=limit_rad,
                    forward_m=forward_m,
                    max_features=max_features,
                    min_features=min_features,
                )
            chosen = (i, leg)
        j, leg = chosen
        out.append(
            SubGoal(
                world_T_goal=leg.world_T_goal,
                landmark_id=leg.landmark_id,
                features_world_xy=leg.features_world_xy,
                key=leg.key,
                final=j == n - 1,
                spare_id=leg.spare_id,
                spare_world_xy=leg.spare_world_xy,
            )
        )
        anchor = candidates[j].world_T_goal
        ids = candidates[j].landmark_id
        i = j + 1
    return out


def _plan_exists(
    sub: SubGoal,
    world_T_robot: FloatArray,
    params: HybridParams,
    min_depth: MinDepth | None = None,
) -> bool:
    """Tell whether the controller's planner finds an FOV-feasible plan to ``sub``."""
    start = between(sub.world_T_goal, world_T_robot)
    plan = plan_fov_path(
        start[:2],
        np.zeros(3),
        sub.features_goal_xy(),
        delta_rad=params.delta_rad,
        forward_m=params.forward_m,
        # the polish never changes whether a plan exists: skip it here
        params=dataclasses.replace(params.planner, polish_piece_m=0.0),
        max_range_m=params.max_range_m,
        min_depth_m=None if min_depth is None else min_depth(sub.landmark_id),
    )
    return plan is not None


def rescue_subgoals(
    sub: SubGoal,
    world_T_robot: ArrayLike,
    params: HybridParams,
    *,
    limit_rad: float,
    min_features: int,
    step_back_m: tuple[float, ...] = (0.3, 0.6, 1.0, 1.5, 2.0),
    evidence: Evidence | None = None,
    min_depth: MinDepth | None = None,
) -> list[SubGoal] | None:
    """Return sub-goals replacing ``sub`` when no FOV-feasible plan reaches it from the robot.

    Two remedies, tried in order; each is kept only when the controller's planner
    (:func:`vslam_fg.control.planner.plan_fov_path`) finds a plan for its first leg:

    1. re-select the goal's features: the largest subset (>= ``min_features``) that a
       rotation in place at the robot acquires (:func:`acquirable_features`), one sub-goal;
    2. a step back (Gamma-style): a virtual pose ``q`` at the goal heading, ``s`` metres
       behind the goal along its optical axis (``s`` in ``step_back_m``, nearest first),
       with the goal features (in view at the goal, ``|beta| <= limit_rad``) that the robot
       can acquire towards ``q``. Backing straight along the axis only shrinks ``|beta|`` of
       the features ahead, so the last leg ``q -> goal`` is one straight FOV-feasible drive
       with the same features; two sub-goals ``[q, goal]``.

    Args:
        sub: the sub-goal with no plan.
        world_T_robot: (3,) the robot's (estimated) pose, world frame.
        params: the controller parameters of that sub-goal (FOV, offset, planner).
        limit_rad: bearing limit for the kept features, radians.
        min_features: least number of features kept.
        step_back_m: step-back distances tried, metres.
        evidence: occlusion test for the kept features (None: none).
        min_depth: least depth per feature on the legs and plans (None: none).

    Returns:
        The replacement sub-goals (the last one is ``sub`` with fewer features, ``final`` as
        ``sub``; an inserted ``q`` has ``key`` None, ``final`` False), or None.
    """
    robot = np.asarray(world_T_robot, np.float64).reshape(3)
    clearance = params.planner.clearance_m
    sub = sub.with_spares()
    n_max = int(sub.landmark_id.shape[0])
    if n_max < min_features:
        return None

    def acquire(g: SubGoal) -> SubGoal:
        return acquirable_features(
            g,
            robot,
            None,
            limit_rad=limit_rad,
            forward_m=params.forward_m,
            clearance_m=clearance,
            max_features=n_max,
            evidence=evidence,
        )

    sel = acquire(sub)
    if sel.landmark_id.shape[0] >= min_features and _plan_exists(sel, robot, params, min_depth):
        return [sel]
    # goal features in view at the goal (then also at any q behind it on the axis)
    beta_g, _ = feature_bearings(np.zeros(3), sub.features_goal_xy(), params.forward_m)
    in_view = np.flatnonzero(np.abs(beta_g) <= limit_rad)
    for s in step_back_m:
        q_pose = compose(sub.world_T_goal, np.array([-float(s), 0.0, 0.0]))
        q = SubGoal(
            world_T_goal=q_pose,
            landmark_id=sub.landmark_id[in_view],
            features_world_xy=sub.features_world_xy[in_view],
            key=None,
            final=False,
        )
        # the features one straight drive robot -> q keeps in view, else those a rotation
        # in place at the robot acquires (then the planner searches robot -> q)
        straight = leg_features(
            q,
            robot,
            None,
            limit_rad=limit_rad,
            forward_m=params.forward_m,
            clearance_m=clearance,
            max_features=n_max,
            evidence=evidence,
            max_range_m=params.max_range_m,
            min_depth=min_depth,
        )
        for qa in (straight, acquire(q)):
            if qa.landmark_id.shape[0] < min_features or not _plan_exists(
                qa, robot, params, min_depth
            ):
                continue
            keep = np.flatnonzero(np.isin(sub.landmark_id, qa.landmark_id))
            return [qa, _with_features(sub, keep)]
    return None


def n_mapped(maps: MapSet, key: int) -> int:
    """Return how many landmarks of the feature map a keyframe sees."""
    return int(maps.features.contains(maps.topo.keyframe(key).landmark_id).sum())


def keyframe_subgoal(maps: MapSet, key: int, *, final: bool) -> SubGoal:
    """Build the sub-goal of a keyframe: its pose and the mapped features it sees.

    Raises:
        ConfigError: when none of the keyframe's features is in the feature map.
    """
    kf = maps.topo.keyframe(key)
    ids = kf.landmark_id[maps.features.contains(kf.landmark_id)]
    if ids.shape[0] == 0:
        raise ConfigError(f"keyframe {key} sees no mapped feature; it cannot be a servo goal")
    rows = maps.features.rows_of(ids)
    return SubGoal(
        world_T_goal=kf.pose_xyt.copy(),
        landmark_id=ids.astype(np.int64),
        features_world_xy=maps.features.xyz_m[rows, :2].copy(),
        key=int(key),
        final=final,
    )


def nearest_keyframe(
    maps: MapSet,
    world_T_robot: ArrayLike,
    *,
    heading_weight_m: float,
    linked_only: bool = False,
    min_mapped: int = 0,
) -> int:
    """Return the key of the keyframe closest to a pose.

    The distance is ``|dp| + heading_weight_m * |dtheta|`` (metres-equivalent). With
    ``linked_only``, keyframes without any arc (e.g. a goal image that shares too few
    landmarks with the map: no route starts there) are skipped, and so are keyframes that
    see fewer than ``min_mapped`` landmarks of the feature map (no servo goal); when no
    keyframe qualifies, all are considered.
    """
    keys = maps.topo.keys()
    if keys.shape[0] == 0:
        raise ConfigError("the topological map is empty")
    if linked_only or min_mapped > 0:
        ok = np.array(
            [
                (not linked_only or maps.topo.graph.degree(int(k)) > 0)
                and n_mapped(maps, int(k)) >= min_mapped
                for k in keys.tolist()
            ],
            dtype=bool,
        )
        if bool(np.any(ok)):
            keys = keys[ok]
    poses = np.stack([maps.topo.keyframe(int(k)).pose_xyt for k in keys.tolist()])
    rel = between(poses, np.asarray(world_T_robot, np.float64)[None, :])
    cost = np.hypot(rel[:, 0], rel[:, 1]) + heading_weight_m * np.abs(rel[:, 2])
    return int(keys[int(np.argmin(cost))])


def thin_route(poses_xyt: FloatArray, min_spacing_m: float) -> IntArray:
    """Return the indices of the route nodes kept at ``min_spacing_m`` (first and last kept).

    Args:
        poses_xyt: (M, 3) node poses along the route.
        min_spacing_m: least distance between consecutive kept nodes, metres.

    Returns:
        (K,) increasing indices into ``poses_xyt``.
    """
    m = poses_xyt.shape[0]
    if m <= 2:
        return np.arange(m, dtype=np.int64)
    keep = [0]
    for i in range(1, m - 1):
        if float(np.hypot(*(poses_xyt[i, :2] - poses_xyt[keep[-1], :2]))) >= min_spacing_m:
            keep.append(i)
    last = poses_xyt[m - 1, :2]
    if len(keep) > 1 and float(np.hypot(*(last - poses_xyt[keep[-1], :2]))) < 0.5 * min_spacing_m:
        keep.pop()  # too close to the goal: go straight to it
    keep.append(m - 1)
    return np.asarray(keep, dtype=np.int64)


def short_arc_route(maps: MapSet, start_key: int, goal_key: int, *, max_arc_m: float) -> list[int]:
    """Return the shortest route (distance) using only arcs at most ``max_arc_m`` long.

    The topological map joins keyframes that share landmarks, which can be metres apart with
    a wall between them; the keyframes of a driven path are decimetres apart. Routing over
    short arcs, plus the short links between keyframes a robot took one after the other
    (driven even when they share no landmark, e.g. around a turn), keeps the route on paths
    that were actually driven.

    Raises:
        vslam_fg.maps.topological.NoRouteError: when the short arcs join no route.
    """
    from vslam_fg.maps.topological import NoRouteError

    adj: dict[int, list[tuple[int, float]]] = {}

    def link(a: int, b: int, d: float) -> None:
        if d <= max_arc_m:
            adj.setdefault(a, []).append((b, d))
            adj.setdefault(b, []).append((a, d))

    for a, b, attrs in maps.topo.arcs():
        link(a, b, float(attrs["distance"]))
    # keyframes taken one after the other by a robot were driven between, even when they
    # share no landmark (a turn): join them too
    kfs = sorted(maps.topo.keyframes(), key=lambda k: (k.robot, k.t_ns))
    for k0, k1 in itertools.pairwise(kfs):
        if k0.robot == k1.robot:
            link(k0.key, k1.key, float(np.hypot(*(k1.pose_xyt[:2] - k0.pose_xyt[:2]))))
    dist = {start_key: 0.0}
    prev: dict[int, int] = {}
    heap = [(0.0, start_key)]
    while heap:
        dcur, u = heapq.heappop(heap)
        if u == goal_key:
            break
        if dcur > dist.get(u, math.inf):
            continue
        for v, w in adj.get(u, []):
            nd = dcur + w
            if nd < dist.get(v, math.inf):
                dist[v] = nd
                prev[v] = u
                heapq.heappush(heap, (nd, v))
    if goal_key not in dist:
        raise NoRouteError(
            f"no route of arcs <= {max_arc_m} m from keyframe {start_key} to {goal_key}"
        )
    path = [goal_key]
    while path[-1] != start_key:
        path.append(prev[path[-1]])
    return path[::-1]


def route_subgoals(
    maps: MapSet,
    start_key: int,
    goal_key: int,
    *,
    cost: Cost = "distance",
    min_spacing_m: float = 1.0,
    include_start: bool = False,
    max_arc_m: float | None = None,
) -> list[SubGoal]:
    """Turn a topological route ``start -> ... -> goal`` into sub-goals.

    Args:
        maps: the maps.
        start_key: the node the robot is at (or nearest to).
        goal_key: the goal node.
        cost: route cost (see :meth:`TopologicalMap.route`).
        min_spacing_m: route thinning distance, metres.
        include_start: keep the start node as the first sub-goal.
        max_arc_m: route over arcs at most this long (:func:`short_arc_route`) when they
            join the two nodes, else over all arcs; None: all arcs.

    Returns:
        The sub-goals in order; the last one is ``final``.

    Raises:
        vslam_fg.maps.topological.NoRouteError: when no route joins the two nodes.
    """
    path: list[int] | None = None
    if max_arc_m is not None:
        from vslam_fg.maps.topological import NoRouteError

        try:
            path = short_arc_route(maps, start_key, goal_key, max_arc_m=max_arc_m)
        except NoRouteError:
            log.info(
                "route %d -> %d: no route over short arcs, using all arcs", start_key, goal_key
            )
    if path is None:
        path = maps.topo.route(start_key, goal_key, cost=cost)
    poses = np.stack([maps.topo.keyframe(k).pose_xyt for k in path])
    idx = thin_route(poses, min_spacing_m).tolist()
    if not include_start and len(idx) > 1:
        idx = idx[1:]
    keys = [path[i] for i in idx]
    # nodes that see no mapped landmark cannot be servoed to: skip them (not the goal)
    keys = [k for k in keys[:-1] if n_mapped(maps, k) > 0] + keys[-1:]
    return [keyframe_subgoal(maps, k, final=(i == len(keys) - 1)) for i, k in enumerate(keys)]


@dataclass(frozen=True, kw_only=True)
class RouteParams:
    """Tolerances of route following.

    Attributes:
        final: controller parameters for the last sub-goal.
        intermediate: controller parameters for the other sub-goals (looser tolerances).
    """

    final: HybridParams = field(default_factory=HybridParams)
    intermediate: HybridParams = field(default_factory=HybridParams)


@dataclass(frozen=True, kw_only=True)
class RouteCommand:
    """One command of the route follower.

    Attributes:
        control: the hybrid controller's output for the current sub-goal.
        index: index of the sub-goal that produced it.
        advanced: True when the previous sub-goal was reached at this step.
        done: True when the route ended (final goal reached, or a leg timed out); a
            ``refused`` command is not final (the caller decides how long to wait).
        status: ``running``, ``reached``, ``timeout`` or ``refused``.
        rescued: True when, at this step, the current sub-goal had no FOV-feasible plan and
            was replaced by :func:`rescue_subgoals`.
    """

    control: ControlOutput
    index: int
    advanced: bool
    done: bool
    status: str
    rescued: bool = False


class RouteFollower:
    """Servo through a list of sub-goals (stateful shell over :class:`HybridController`).

    Args:
        subgoals: the sub-goals, in order (at least one).
        params: final and intermediate controller parameters.
        min_features: least number of features kept by :meth:`drop_features`.
        rescue_limit_rad: bearing limit of the features kept by :func:`rescue_subgoals`
            when a sub-goal has no FOV-feasible plan (None: no rescue, the controller's
            unfiltered nominal fallback runs).
        max_rescues: most successful rescues per route (a failed one is tried once per
            sub-goal); None: two per sub-goal plus two.
        evidence: occlusion test for the features a rescue keeps (None: none).
        min_depth: least depth per feature that the plans keep (the vertical field of view;
            None: none).
    """

    def __init__(
        self,
        subgoals: list[SubGoal],
        params: RouteParams,
        *,
        min_features: int = 4,
        rescue_limit_rad: float | None = None,
        max_rescues: int | None = None,
        evidence: Evidence | None = None,
        min_depth: MinDepth | None = None,
    ):
        if not subgoals:
            raise ConfigError("a route needs at least one sub-goal")
        self.subgoals = list(subgoals)
        self.params = params
        self.min_features = int(min_features)
        self.rescue_limit_rad = rescue_limit_rad
        self.evidence = evidence
        self.min_depth = min_depth
        self._depth_of: tuple[SubGoal, FloatArray] | None = None  # min depths of a sub-goal
        self.max_rescues = 2 * len(subgoals) + 2 if max_rescues is None else int(max_rescues)
        self.n_rescues = 0
        self.tight = [False] * len(self.subgoals)
        self._tried: HybridController | None = None
        self.index = 0
        self.n_switches = 0
        self.controller = HybridController(self._params_of(0))

    def _params_of(self, i: int) -> HybridParams:
        last = i == len(self.subgoals) - 1 or self.subgoals[i].final or self.tight[i]
        return self.params.final if last else self.params.intermediate

    def _rescue(self, world_T_robot_est: FloatArray) -> bool:
        """Replace the current sub-goal when its controller found no plan; tell if done."""
        st = self.controller.state
        if (
            self.rescue_limit_rad is None
            or self.n_rescues >= self.max_rescues
            or not st.planned
            or st.plan is not None
            or st.aligning
            or self._tried is self.controller
        ):
            return False
        self._tried = self.controller
        new = None
        # fewer features than min_features only when no set of min_features has a plan
        # (e.g. fewer are in view at the goal): a kept feature beats a lost one; features
        # the map does not vouch for (occlusion evidence) only when no vouched set has one
        tests = (self.evidence, None) if self.evidence is not None else (None,)
        for evidence, m in itertools.product(
            tests, range(self.min_features, min(self.min_features, 2) - 1, -1)
        ):
            new = rescue_subgoals(
                self.current,
                world_T_robot_est,
                self._params_of(self.index),
                limit_rad=self.rescue_limit_rad,
                min_features=m,
                evidence=evidence,
                min_depth=self.min_depth,
            )
            if new is not None:
                break
        if new is None:
            log.info(
                "route: no rescue for sub-goal %d (robot %s in its frame, %d features); "
                "nominal fallback",
                self.index,
                np.round(between(self.current.world_T_goal, world_T_robot_est), 3).tolist(),
                self.current.landmark_id.shape[0],
            )
            log.debug("features in the goal frame %s", self.current.features_goal_xy().tolist())
            return False
        log.info("route: sub-goal %d has no plan; replaced by %d sub-goals", self.index, len(new))
        self.n_rescues += 1
        i = self.index
        tight = self.tight[i] or self.current.final or i == len(self.subgoals) - 1
        self.subgoals[i : i + 1] = new
        # an inserted step-back pose is reached tightly: its straight last leg is exact
        self.tight[i : i + 1] = [True] * (len(new) - 1) + [tight]
        self.n_switches += self.controller.state.n_switches
        self.controller = HybridController(self._params_of(i))
        return True

    @property
    def current(self) -> SubGoal:
        """The sub-goal being servoed to."""
        return self.subgoals[self.index]

    def _depths(self, g: SubGoal) -> FloatArray | None:
        """Return the least depths of ``g``'s features, looked up once per sub-goal."""
        if self.min_depth is None:
            return None
        if self._depth_of is None or self._depth_of[0] is not g:
            self._depth_of = g, self.min_depth(g.landmark_id)
        return self._depth_of[1]

    def drop_features(self, ids: ArrayLike) -> int:
        """Drop features of the current sub-goal (e.g. found occluded), keeping ``min_features``.

        Returns:
            How many were dropped.
        """
        g = self.current
        drop = np.intersect1d(np.asarray(ids, np.int64), g.landmark_id)
        room = g.landmark_id.shape[0] - self.min_features
        if room <= 0 or drop.shape[0] == 0:
            return 0
        drop = drop[:room]
        self.subgoals[self.index] = g.without(drop)
        return int(drop.shape[0])

    def command(
        self, world_T_robot_est: ArrayLike, cov: ArrayLike | None, *, dt_s: float
    ) -> RouteCommand:
        """Return the command for the estimated pose (world frame) and its 3x3 covariance."""
        advanced = False
        rescued = False
        est = np.asarray(world_T_robot_est, np.float64).reshape(3)
        while True:
            g = self.current
            goal_T_robot = between(g.world_T_goal, est)
            out = self.controller.command(
                goal_T_robot, g.features_goal_xy(), cov, dt_s=dt_s, min_depth_m=self._depths(g)
            )
            if not out.done and self._rescue(est):
                rescued = True
                continue
            if out.status == "reached" and self.index < len(self.subgoals) - 1:
                self.n_switches += self.controller.state.n_switches
                self.index += 1
                advanced = True
                log.debug("route: sub-goal %d reached, next %d", self.index - 1, self.index)
                self.controller = HybridController(self._params_of(self.index))
                continue
            break
        done = out.done
        if done:
            self.n_switches += self.controller.state.n_switches
        return RouteCommand(
            control=out,
            index=self.index,
            advanced=advanced,
            done=done,
            status=out.status,
            rescued=rescued,
        )
