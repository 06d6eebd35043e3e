"""Merge several robots' maps into one global feature map and one topological map.

Each input is one robot's :class:`~vslam_fg.maps.mapset.MapSet` (its ``origin`` is the robot
id), mapped in that robot's frame ``robotframe``, with ``world_T_robotframe`` known (the
paper's case: identity when every robot maps in the common frame, or a given start) or
unknown (``None``: found by :func:`vslam_fg.multirobot.align.align_maps` against the robots
already placed, from the landmarks they share by id).

The merge:

1. moves every robot's landmarks (``xyz`` and covariance, plus the frame's uncertainty for
   aligned robots) and keyframe poses into the world frame;
2. groups the landmark estimates by id; within a group, two estimates are *compatible* when
   the squared Mahalanobis distance of their difference under ``Σi + Σj + 2·floor²·I`` is at
   most ``gate_chi2`` (3 dof). The seed is the estimate compatible with the most others
   (ties: the smallest covariance trace, the most observations, the lowest robot id); the
   estimates compatible with the seed are fused (information-weighted mean and covariance,
   observation counts summed, appearance of the most observed). Every estimate left over is
   a *rejected association*: it becomes a landmark of its own under a new id (the next ids
   above every input id), and the keyframes of its robot are re-pointed to that id;
3. builds the topological map from every robot's keyframes: cross-robot arcs appear where
   keyframes of different robots share at least ``min_shared`` landmark ids.

The result does not depend on the order of the inputs: the inputs are sorted by robot id,
every sum runs in that order, new ids are given in id order, and every entity is stamped
with one version (``1 +`` the highest input version) and the merged map's origin. So every
permutation gives the same bytes from :func:`vslam_fg.maps.storage.encode_maps`.
(Incremental pairwise merges, ``merge(merge(a, b), c)``, are not bit-identical to one merge
of all three: the stored float32 values round differently. Merge all robots in one call.)
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vslam_fg.errors import ConfigError, DegenerateError
from vslam_fg.geometry.se2 import compose, rotation_matrix
from vslam_fg.maps.codec import KeyframeRecord, Payload
from vslam_fg.maps.delta import collect
from vslam_fg.maps.delta import merge as merge_records
from vslam_fg.maps.feature_map import LandmarkRows, Tombstones, cov_to_triu, triu_to_cov
from vslam_fg.maps.mapset import MapSet
from vslam_fg.maps.params import MapBudget, MapParams
from vslam_fg.maps.storage import load_maps, save_maps
from vslam_fg.maps.topological import Keyframe
from vslam_fg.multirobot.align import Alignment, AlignParams, align_points

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, kw_only=True)
class MergeParams:
    """Parameters of the map merge.

    Attributes:
        gate_chi2: two estimates of one landmark id are the same landmark when the squared
            Mahalanobis distance of their difference is at most this (3 dof; 16.27 is the
            99.9 % quantile).
        floor_std_m: isotropic standard deviation added to each estimate for the gate only,
            metres (unmodelled error of a robot's frame; float32 covariances near zero).
        align: the unknown-start alignment.
        propagate_frame_cov: add the aligned frame's covariance to the landmarks it moves.
        origin: robot id stamped on the merged map (None: the lowest input robot id).
    """

    gate_chi2: float = 16.27
    floor_std_m: float = 0.03
    align: AlignParams = field(default_factory=AlignParams)
    propagate_frame_cov: bool = True
    origin: int | None = None

    def __post_init__(self) -> None:
        if not self.gate_chi2 > 0:
            raise ConfigError(f"gate_chi2 must be > 0, got {self.gate_chi2}")
        if not self.floor_std_m >= 0:
            raise ConfigError(f"floor_std_m must be >= 0, got {self.floor_std_m}")
        if self.origin is not None and not 0 <= self.origin < 2**16:
            raise ConfigError(f"origin must be in [0, 65535], got {self.origin}")


@dataclass(frozen=True, kw_only=True)
class RejectedAssociation:
    """A landmark id two robots used for landmarks that the geometry says differ.

    Attributes:
        landmark_id: the id in the robot's own map.
        robot: the robot whose estimate was split off.
        new_id: the id its estimate got in the merged map.
        kept_robot: the robot whose estimate (the seed) kept ``landmark_id``.
        mahalanobis2: squared Mahalanobis distance to the seed (3 dof).
    """

    landmark_id: int
    robot: int
    new_id: int
    kept_robot: int
    mahalanobis2: float


@dataclass(frozen=True, kw_only=True)
class MergeResult:
    """Outcome of :func:`merge_maps`.

    Attributes:
        maps: the merged maps, in the world frame.
        world_T_robotframe: robot id -> (3,) the frame used for each merged robot.
        alignments: robot id -> the alignment tried, for each robot of unknown start.
        rejected: the rejected associations, sorted by (landmark id, robot).
        unaligned: robots of unknown start that no alignment could place (left out).
        robots: the robot ids merged, sorted.
        fused: landmarks of the merged map fused from more than one robot.
        cross_arcs: arcs joining keyframes of different robots.
        elapsed_s: wall time of the merge, seconds.
    """

    maps: MapSet
    world_T_robotframe: dict[int, FloatArray]
    alignments: dict[int, Alignment]
    rejected: tuple[RejectedAssociation, ...]
    unaligned: tuple[int, ...]
    robots: tuple[int, ...]
    fused: int
    cross_arcs: int
    elapsed_s: float


# --------------------------------------------------------------------------- pure functions
def transform_landmarks(
    xyz_m: ArrayLike,
    cov: ArrayLike,
    new_T_old: ArrayLike,
    frame_cov: ArrayLike | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Move landmarks from frame ``old`` to frame ``new`` (SE(2) on x, y; z unchanged).

    Args:
        xyz_m: (K, 3) positions in ``old``, metres.
        cov: (K, 3, 3) covariances in ``old``, m².
        new_T_old: (3,) the planar transform.
        frame_cov: (3, 3) covariance of ``new_T_old`` (x, y, theta), added to first order.

    Returns:
        xyz_m (K, 3) and cov (K, 3, 3) in ``new``.
    """
    p = np.asarray(xyz_m, np.float64).reshape(-1, 3)
    c = np.asarray(cov, np.float64).reshape(-1, 3, 3)
    t = np.asarray(new_T_old, np.float64)
    r3 = np.eye(3)
    r3[:2, :2] = rotation_matrix(t[2])
    out = p @ r3.T
    out[:, :2] += t[:2]
    c_out = r3 @ c @ r3.T
    if frame_cov is not None:
        fc = np.asarray(frame_cov, np.float64)
        rp = p[:, :2] @ r3[:2, :2].T
        g = np.zeros((p.shape[0], 3, 3))
        g[:, 0, 0] = 1.0
        g[:, 1, 1] = 1.0
        g[:, 0, 2] = -rp[:, 1]
        g[:, 1, 2] = rp[:, 0]
        c_out = c_out + g @ fc @ np.swapaxes(g, 1, 2)
    return out, np.asarray(0.5 * (c_out + np.swapaxes(c_out, 1, 2)), np.float64)


def fuse_estimates(xyz_m: ArrayLike, cov: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Fuse independent estimates of one point: the information-weighted mean.

    Args:
        xyz_m: (n, 3) positions, metres.
        cov: (n, 3, 3) covariances, m².

    Returns:
        The fused (3,) position and (3, 3) covariance.
    """
    x = np.asarray(xyz_m, np.float64).reshape(-1, 3)
    c = np.asarray(cov, np.float64).reshape(-1, 3, 3)
    info = np.linalg.inv(c + 1e-12 * np.eye(3))
    total = info.sum(axis=0)
    fused_cov = np.linalg.inv(total)
    mean = fused_cov @ np.einsum("nij,nj->i", info, x)
    return mean, 0.5 * (fused_cov + fused_cov.T)


def gate_matrix(xyz_m: FloatArray, cov: FloatArray, floor_std_m: float) -> FloatArray:
    """Return the (n, n) squared Mahalanobis distances between estimates of one landmark."""
    d = xyz_m[:, None, :] - xyz_m[None, :, :]
    s = cov[:, None] + cov[None, :] + 2.0 * floor_std_m**2 * np.eye(3)
    sol = np.linalg.solve(s, d[..., None])[..., 0]
    return np.asarray(np.einsum("ijk,ijk->ij", d, sol), np.float64)


@dataclass(frozen=True, kw_only=True)
class _Source:
    """One robot's content in the world frame (after the transform)."""

    robot: int
    maps: MapSet
    frame: FloatArray
    ids: IntArray
    xyz: FloatArray
    cov: FloatArray
    obs: IntArray
    app: NDArray[np.uint8]


def _placed(robot: int, maps: MapSet, w_T_r: FloatArray, frame_cov: FloatArray | None) -> _Source:
    fm = maps.features
    order = np.argsort(fm.ids, kind="stable")
    xyz, cov = transform_landmarks(fm.xyz_m[order], fm.cov[order], w_T_r, frame_cov)
    return _Source(
        robot=robot,
        maps=maps,
        frame=np.asarray(w_T_r, np.float64).reshape(3),
        ids=fm.ids[order],
        xyz=xyz,
        cov=cov,
        obs=fm.obs_count[order],
        app=fm.appearance[order],
    )


def _reference(placed: list[_Source]) -> tuple[IntArray, FloatArray, FloatArray]:
    """Fused (ungated) landmark cloud of the placed robots, for aligning the others."""
    ids = np.concatenate([s.ids for s in placed])
    xyz = np.concatenate([s.xyz for s in placed])
    cov = np.concatenate([s.cov for s in placed])
    order = np.argsort(ids, kind="stable")
    ids, xyz, cov = ids[order], xyz[order], cov[order]
    uid, start, count = np.unique(ids, return_index=True, return_counts=True)
    out_x = xyz[start].copy()
    out_c = cov[start].copy()
    for k in np.flatnonzero(count > 1).tolist():
        sl = slice(int(start[k]), int(start[k] + count[k]))
        out_x[k], out_c[k] = fuse_estimates(xyz[sl], cov[sl])
    return uid, out_x, out_c


def _rank_key(
    n_compat: IntArray, cov: FloatArray, obs: IntArray, robot: IntArray
) -> NDArray[np.intp]:
    """Order estimates best first: most compatible, smallest trace, most observed, lowest id."""
    return np.lexsort((robot, -obs, np.trace(cov, axis1=1, axis2=2), -n_compat))


# --------------------------------------------------------------------------- the merge
def merge_maps(
    maps: Sequence[MapSet],
    *,
    world_T_robotframe: Sequence[ArrayLike | None] | None = None,
    params: MergeParams | None = None,
    rng: np.random.Generator | None = None,
) -> MergeResult:
    """Merge several robots' maps into one (see the module docstring).

    Args:
        maps: one map per robot; their ``origin`` (robot ids) must differ, and so must the
            keyframe keys across robots (build them with ``KeyScheme(robot=...)``, or
            :func:`relabel_maps` first).
        world_T_robotframe: per map, in the same order, the (3,) pose of the robot's map
            frame in the world, or None for an unknown start. Default: every robot maps in
            the world frame (all identity). When no map has a known frame, the lowest robot
            id defines the world frame.
        params: gates and the alignment.
        rng: draws the alignment's RANSAC sets (needed only for unknown starts).

    Returns:
        The merged maps, the frames used, the alignments, the rejected associations and the
        robots that could not be placed.

    Raises:
        ConfigError: on repeated robot ids, keyframe keys used by two robots, or different
            appearance sizes.
    """
    t0 = time.perf_counter()
    p = params or MergeParams()
    if not maps:
        raise ConfigError("merge needs at least one map")
    frames: list[ArrayLike | None] = (
        [np.zeros(3)] * len(maps) if world_T_robotframe is None else list(world_T_robotframe)
    )
    if len(frames) != len(maps):
        raise ConfigError(f"{len(frames)} frames for {len(maps)} maps")
    robots = [m.origin for m in maps]
    if len(set(robots)) != len(robots):
        raise ConfigError(
            f"robot ids (map origins) repeat: {sorted(robots)}; relabel the maps first"
        )
    order = sorted(range(len(maps)), key=lambda i: robots[i])
    srcs = [maps[i] for i in order]
    known: dict[int, FloatArray | None] = {
        robots[i]: None if frames[i] is None else np.asarray(frames[i], np.float64).reshape(3)
        for i in order
    }
    app_b = {m.params.feature.appearance_bytes for m in srcs}
    if len(app_b) != 1:
        raise ConfigError(f"maps with different appearance sizes cannot merge: {sorted(app_b)}")
    _check_keys(srcs)
    if all(v is None for v in known.values()):
        known[srcs[0].origin] = np.zeros(3)
    # place the known robots, then align the unknown ones against them until none moves
    placed: list[_Source] = []
    w_T: dict[int, FloatArray] = {}
    for m in srcs:
        f = known[m.origin]
        if f is not None:
            placed.append(_placed(m.origin, m, f, None))
            w_T[m.origin] = f
    alignments: dict[int, Alignment] = {}
    waiting = [m for m in srcs if known[m.origin] is None]
    while waiting:
        if rng is None:
            raise ValueError("unknown starts need rng (the alignment's RANSAC draws)")
        ref_ids, ref_xyz, ref_cov = _reference(placed)
        progress = False
        for m in list(waiting):
            fm = m.features
            shared = np.intersect1d(ref_ids, fm.ids)
            pairs = np.stack([np.searchsorted(ref_ids, shared), fm.rows_of(shared)], axis=1).astype(
                np.int64
            )
            al = align_points(
                ref_xyz,
                fm.xyz_m,
                rng=rng,
                a_cov=ref_cov,
                b_cov=fm.cov,
                params=p.align,
                pairs=pairs,
                ids=np.stack([shared, shared], axis=1),
            )
            alignments[m.origin] = al
            if al.ok:
                w_T[m.origin] = al.a_T_b
                placed.append(
                    _placed(m.origin, m, al.a_T_b, al.cov if p.propagate_frame_cov else None)
                )
                waiting.remove(m)
                progress = True
                log.info(
                    "robot %d aligned: %d inliers, %d rejected, rms %.3f m",
                    m.origin,
                    al.inliers.shape[0],
                    al.rejected.shape[0],
                    al.rms_m,
                )
                break  # re-fuse the reference with the new robot before the next one
        if not progress:
            break
    unaligned = tuple(m.origin for m in waiting)
    for r in unaligned:
        log.warning("robot %d left out of the merge: %s", r, alignments[r].reason)
    placed.sort(key=lambda s: s.robot)
    merged, rejected, n_fused = _fuse(placed, p, srcs)
    robot_of = {kf.key: kf.robot for kf in merged.topo.keyframes()}
    cross = sum(1 for u, v in merged.topo.graph.edges if robot_of[u] != robot_of[v])
    res = MergeResult(
        maps=merged,
        world_T_robotframe=w_T,
        alignments=alignments,
        rejected=rejected,
        unaligned=unaligned,
        robots=tuple(s.robot for s in placed),
        fused=n_fused,
        cross_arcs=cross,
        elapsed_s=time.perf_counter() - t0,
    )
    log.info(
        "merged %d robots: %d landmarks (%d fused, %d rejected associations), %d keyframes, "
        "%d cross-robot arcs",
        len(placed),
        len(merged.features),
        n_fused,
        len(rejected),
        len(merged.topo),
        cross,
    )
    return res


def _check_keys(srcs: list[MapSet]) -> None:
    owner: dict[int, int] = {}
    for m in srcs:
        for k in m.topo.keys().tolist():
            if k in owner:
                raise ConfigError(
                    f"keyframe key {k} is in the maps of robots {owner[k]} and {m.origin}; "
                    "build keys with KeyScheme(robot=...) or relabel the maps first"
                )
            owner[k] = m.origin


def _fuse(
    placed: list[_Source], p: MergeParams, srcs: list[MapSet]
) -> tuple[MapSet, tuple[RejectedAssociation, ...], int]:
    app_b = srcs[0].params.feature.appearance_bytes
    ids = np.concatenate([np.zeros(0, np.int64)] + [s.ids for s in placed])
    xyz = np.concatenate([np.zeros((0, 3))] + [s.xyz for s in placed])
    cov = np.concatenate([np.zeros((0, 3, 3))] + [s.cov for s in placed])
    obs = np.concatenate([np.zeros(0, np.int64)] + [s.obs for s in placed])
    app = np.concatenate([np.zeros((0, app_b), np.uint8)] + [s.app for s in placed])
    robot = np.concatenate(
        [np.zeros(0, np.int64)] + [np.full(s.ids.shape[0], s.robot, np.int64) for s in placed]
    )
    order = np.lexsort((robot, ids))  # by id, then robot: the canonical order of every sum
    ids, obs, robot = ids[order], obs[order], robot[order]
    xyz, cov, app = xyz[order], cov[order], app[order]
    uid, start, count = np.unique(ids, return_index=True, return_counts=True)
    next_id = max([int(ids.max()) if ids.shape[0] else -1, *_kf_max_ids(placed)]) + 1
    out_id: list[int] = []
    out_x: list[FloatArray] = []
    out_c: list[FloatArray] = []
    out_o: list[int] = []
    out_a: list[NDArray[np.uint8]] = []
    rejected: list[RejectedAssociation] = []
    remap: dict[int, dict[int, int]] = {s.robot: {} for s in placed}
    n_fused = 0
    floor = 2.0 * p.floor_std_m**2 * np.eye(3)
    for k in np.flatnonzero(count > 1).tolist():
        left = np.arange(int(start[k]), int(start[k] + count[k]))
        lid = int(uid[k])
        first = -1
        while left.shape[0]:
            compat = gate_matrix(xyz[left], cov[left], p.floor_std_m) <= p.gate_chi2
            rank = _rank_key(compat.sum(axis=1), cov[left], obs[left], robot[left])
            members = left[compat[int(rank[0])]]
            if first < 0:
                first, new = int(left[rank[0]]), lid
            else:
                new, next_id = next_id, next_id + 1
                for mi in members.tolist():
                    d = xyz[mi] - xyz[first]
                    d2 = float(d @ np.linalg.solve(cov[mi] + cov[first] + floor, d))
                    remap[int(robot[mi])][lid] = new
                    rejected.append(
                        RejectedAssociation(
                            landmark_id=lid,
                            robot=int(robot[mi]),
                            new_id=new,
                            kept_robot=int(robot[first]),
                            mahalanobis2=d2,
                        )
                    )
            if members.shape[0] > 1:
                x, c = fuse_estimates(xyz[members], cov[members])
                n_fused += 1
            else:
                x, c = xyz[members[0]], cov[members[0]]
            tr = np.trace(cov[members], axis1=1, axis2=2)
            best = members[np.lexsort((robot[members], tr, -obs[members]))[0]]
            out_id.append(new)
            out_x.append(x)
            out_c.append(c)
            out_o.append(int(obs[members].sum()))
            out_a.append(app[best])
            left = left[~compat[int(rank[0])]]
    s_idx = start[count == 1]
    all_id = np.concatenate([ids[s_idx], np.array(out_id, np.int64)])
    all_x = np.concatenate([xyz[s_idx], np.array(out_x).reshape(-1, 3)])
    all_c = np.concatenate([cov[s_idx], np.array(out_c).reshape(-1, 3, 3)])
    all_o = np.concatenate([obs[s_idx], np.array(out_o, np.int64)])
    all_a = np.concatenate([app[s_idx], np.array(out_a, np.uint8).reshape(-1, app_b)])
    srt = np.argsort(all_id, kind="stable")
    version = max(m.version for m in srcs) + 1
    origin = p.origin if p.origin is not None else min(m.origin for m in srcs)
    out = MapSet(_merged_params(srcs), origin=origin)
    out.features.upsert_rows(
        LandmarkRows(
            id=all_id[srt],
            xyz_m=all_x[srt].astype(np.float32),
            cov_triu=cov_to_triu(all_c[srt]).astype(np.float32),
            obs_count=np.minimum(all_o[srt], 2**32 - 1).astype(np.uint32),
            appearance=all_a[srt],
            version=np.full(srt.shape[0], version, np.int64),
            origin=np.full(srt.shape[0], origin, np.uint16),
        )
    )
    kfs: list[Keyframe] = []
    for s in placed:
        table = remap[s.robot]
        for kf in s.maps.topo.keyframes():
            lm = kf.landmark_id
            if table:
                lm = np.array([table.get(i, i) for i in lm.tolist()], np.int64)
            kfs.append(
                Keyframe(
                    key=kf.key,
                    robot=kf.robot,
                    t_ns=kf.t_ns,
                    pose_xyt=compose(s.frame, kf.pose_xyt),
                    thumbnail_jpeg=kf.thumbnail_jpeg,
                    uv_px=kf.uv_px,
                    landmark_id=lm,
                )
            )
    out.topo.upsert_many(sorted(kfs, key=lambda kf: kf.key), version, origin)
    out.witness(version)
    return out, tuple(sorted(rejected, key=lambda r: (r.landmark_id, r.robot))), n_fused


def _kf_max_ids(placed: list[_Source]) -> list[int]:
    out = []
    for s in placed:
        lm = s.maps.topo.observed_landmarks()
        if lm.shape[0]:
            out.append(int(lm.max()))
    return out


def _merged_params(srcs: list[MapSet]) -> MapParams:
    base = srcs[0].params
    return replace(
        base,
        budget=MapBudget(
            feature_bytes_max=sum(m.params.budget.feature_bytes_max for m in srcs),
            topo_bytes_max=sum(m.params.budget.topo_bytes_max for m in srcs),
        ),
    )


# --------------------------------------------------------------------------- frames and labels
def _with_payload(maps: MapSet, payload: Payload, origin: int) -> MapSet:
    out = MapSet(maps.params, origin=origin)
    merge_records(out, payload)
    out.witness(maps.version)
    return out


def rebase_maps(
    maps: MapSet, new_T_old: ArrayLike, *, frame_cov: ArrayLike | None = None
) -> MapSet:
    """Return a copy of ``maps`` with every landmark and keyframe moved into frame ``new``.

    Stamps, tombstones and the version are kept, so the copy shares deltas like the original.

    Args:
        maps: maps in frame ``old``.
        new_T_old: (3,) the planar transform ``(x_m, y_m, theta_rad)``.
        frame_cov: (3, 3) covariance of ``new_T_old`` to add to the landmarks (optional).
    """
    t = np.asarray(new_T_old, np.float64).reshape(3)
    pl = collect(maps)
    lm = pl.landmarks
    xyz, cov = transform_landmarks(
        lm.xyz_m.astype(np.float64), _triu_cov(lm.cov_triu), t, frame_cov
    )
    rows = replace(lm, xyz_m=xyz.astype(np.float32), cov_triu=cov_to_triu(cov).astype(np.float32))
    kfs = [replace(r, kf=_kf_with(r.kf, pose_xyt=compose(t, r.kf.pose_xyt))) for r in pl.keyframes]
    return _with_payload(maps, replace(pl, landmarks=rows, keyframes=kfs), maps.origin)


def _triu_cov(triu: NDArray[np.float32]) -> FloatArray:
    return triu_to_cov(triu.astype(np.float64))


def _kf_with(kf: Keyframe, **changes: object) -> Keyframe:
    fields = {
        "key": kf.key,
        "robot": kf.robot,
        "t_ns": kf.t_ns,
        "pose_xyt": kf.pose_xyt,
        "thumbnail_jpeg": kf.thumbnail_jpeg,
        "uv_px": kf.uv_px,
        "landmark_id": kf.landmark_id,
    }
    fields.update(changes)
    return Keyframe(**fields)  # type: ignore[arg-type]


def pose_key_index(key: int) -> int:
    """Return the keyframe index ``k`` of a pose key ``X(k)``, ``x<robot>(k)`` or plain ``k``.

    Raises:
        ConfigError: for a key of another variable type.
    """
    import gtsam

    lab = gtsam.LabeledSymbol(key)
    if lab.chr() == ord("x") and ord("a") <= lab.label() <= ord("z"):
        return int(lab.index())
    sym = gtsam.Symbol(key)
    if sym.chr() == ord("x"):
        return int(sym.index())
    if sym.chr() == 0 and 0 <= key < 2**48:
        return int(key)
    raise ConfigError(f"keyframe key {key} is not a pose key")


def relabel_maps(maps: MapSet, robot: int) -> MapSet:
    """Return a copy of ``maps`` as robot ``robot``: its origin, keyframe robots and keys.

    Keyframe keys become ``KeyScheme(robot=robot).pose(k)`` for the keyframe index ``k`` of
    the old key (:func:`pose_key_index`); every stamp's origin becomes ``robot``. Use it to
    merge maps that two single-robot runs saved with the same robot id and plain keys.
    """
    from vslam_fg.estimation.keys import KeyScheme

    if not 0 <= robot < 26:
        raise ConfigError(f"robot must be in [0, 25] for robot-labelled keys, got {robot}")
    ks = KeyScheme(robot=robot)
    pl = collect(maps)

    def stamp(t: Tombstones) -> Tombstones:
        return replace(t, origin=np.full(t.id.shape[0], robot, np.uint16))

    kfs = [
        KeyframeRecord(
            kf=_kf_with(r.kf, key=ks.pose(pose_key_index(r.kf.key)), robot=robot),
            version=r.version,
            origin=robot,
        )
        for r in pl.keyframes
    ]
    kt = pl.keyframe_tombs
    kt = replace(
        stamp(kt),
        id=np.array([ks.pose(pose_key_index(int(k))) for k in kt.id.tolist()], np.int64),
    )
    order = np.argsort(kt.id, kind="stable")
    kt = Tombstones(id=kt.id[order], version=kt.version[order], origin=kt.origin[order])
    lm = replace(pl.landmarks, origin=np.full(pl.landmarks.id.shape[0], robot, np.uint16))
    new = Payload(
        landmarks=lm,
        landmark_tombs=stamp(pl.landmark_tombs),
        keyframes=kfs,
        keyframe_tombs=kt,
    )
    return _with_payload(maps, new, robot)


def merge_files(
    inputs: Sequence[Path | str],
    out: Path | str,
    *,
    unknown_starts: bool = False,
    rng: np.random.Generator | None = None,
    params: MergeParams | None = None,
    max_bytes: int = 64 << 20,
) -> MergeResult:
    """Load saved maps, merge them, and save the result atomically (``vslam-fg map merge``).

    Maps whose robot ids (origins) repeat, as two single-robot runs give, are relabelled as
    robots 0, 1, ... in the order given (:func:`relabel_maps`); the result then depends on
    that order only through the robot ids.

    Args:
        inputs: two or more map files (``.vsfgmap``).
        out: the merged map file.
        unknown_starts: align the maps from their shared landmarks (the first robot's frame
            is the world) instead of taking every map to be in the world frame.
        rng: the alignment's random draws (default: seeded with 0).
        params: the merge parameters.
        max_bytes: file size limit for reading and writing.

    Returns:
        The merge result (its ``maps`` are what was saved).

    Raises:
        FormatError: an input cannot be read.
        DegenerateError: with unknown starts, a map shares too few landmarks to be placed.
        ConfigError: the maps cannot be merged or the output cannot be written.
    """
    if len(inputs) < 2:
        raise ConfigError("map merge needs at least two maps")
    loaded = [load_maps(Path(p), max_bytes=max_bytes) for p in inputs]
    if len({m.origin for m in loaded}) != len(loaded):
        log.info("robot ids repeat across the inputs: relabelling them 0..%d", len(loaded) - 1)
        loaded = [relabel_maps(m, i) for i, m in enumerate(loaded)]
    res = merge_team(
        loaded,
        [str(p) for p in inputs],
        unknown_starts=unknown_starts,
        rng=rng,
        params=params,
    )
    save_maps(out, res.maps, max_bytes=max_bytes)
    return res


def merge_team(
    loaded: Sequence[MapSet],
    names: Sequence[str],
    *,
    unknown_starts: bool = False,
    rng: np.random.Generator | None = None,
    params: MergeParams | None = None,
) -> MergeResult:
    """Merge robots' maps (distinct robot ids) in the world frame, or aligned from landmarks.

    Args:
        loaded: the maps, one per robot.
        names: what to call each map in an error (a file name, a robot).
        unknown_starts: align the maps from their shared landmarks (the lowest robot id's
            frame is the world) instead of taking every map to be in the world frame.
        rng: the alignment's random draws (default: seeded with 0).
        params: the merge parameters.

    Raises:
        DegenerateError: with unknown starts, a map shares too few landmarks to be placed.
        ConfigError: the maps cannot be merged.
    """
    frames: list[ArrayLike | None] = [None if unknown_starts else np.zeros(3)] * len(loaded)
    if unknown_starts:
        first = min(range(len(loaded)), key=lambda i: loaded[i].origin)
        frames[first] = np.zeros(3)
    res = merge_maps(
        loaded,
        world_T_robotframe=frames,
        params=params,
        rng=rng if rng is not None else np.random.default_rng(0),
    )
    if res.unaligned:
        which = ", ".join(
            f"{names[[m.origin for m in loaded].index(r)]} ({res.alignments[r].reason})"
            for r in res.unaligned
        )
        raise DegenerateError(f"cannot place {which}")
    return res
