"""Build the two maps (metric feature map and topological image map) from a finished run.

Keyframe nodes are the smoother's keyframe pose variables (same gtsam keys as in the graph,
from :class:`vslam_fg.estimation.keys.KeyScheme`), at the smoothed poses; their features are
the pixel observations of the dataset at the keyframe times; landmarks enter the feature map
only when their covariance says they have converged (``FeatureMapParams.max_std_m``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from vslam_fg.errors import ConfigError
from vslam_fg.estimation.base import Estimator, LandmarkEstimates
from vslam_fg.eval.metrics import interpolate_poses
from vslam_fg.maps import MapParams, MapSet, should_insert
from vslam_fg.perception.images import read_gray
from vslam_fg.perception.thumbnail import keyframe_thumbnail
from vslam_fg.pipeline.replay import RunRecord
from vslam_fg.records import Dataset, RobotData, Trajectory
from vslam_fg.sim.scenario import Scenario

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def build_maps(
    robot: RobotData,
    keyframes: Trajectory,
    keyframe_keys: list[int],
    landmarks: LandmarkEstimates,
    *,
    robot_index: int = 0,
    params: MapParams | None = None,
    robot_dir: Path | None = None,
    appearance_of: dict[int, NDArray[np.uint8]] | None = None,
) -> tuple[MapSet, dict[str, Any]]:
    """Fill a :class:`MapSet` from a run's keyframes and landmark estimates.

    Args:
        robot: the robot's data (its pixel observations give each keyframe's features).
        keyframes: smoothed keyframe poses, (N,) times and (N, 3) poses.
        keyframe_keys: the N pose-variable keys of those keyframes.
        landmarks: landmark estimates with covariances.
        robot_index: robot id stored in the nodes.
        params: map parameters (budgets, policy); defaults if None.
        robot_dir: the robot's folder in the dataset; when the robot has images, each
            keyframe's thumbnail is made from the image nearest its time (within half the
            image period).
        appearance_of: each landmark's appearance by id (the images front end's ORB
            descriptors, :attr:`~vslam_fg.pipeline.frontend.ImageFrontEnd.descriptors`); it
            replaces the image patch where given and of the map's appearance size.

    Returns:
        The maps, and a report (inserted and rejected counts).
    """
    maps = MapSet(params, origin=robot_index)
    feats = robot.features
    images = robot.images if robot_dir is not None else None
    tol_ns = 0
    if images is not None and images.t_ns.shape[0] > 1:
        tol_ns = int(np.median(np.diff(images.t_ns)) // 2)
    est_ids = {int(i) for i in np.asarray(landmarks.id).tolist()}
    # pass 1: choose keyframes and the images nearest them
    chosen: list[tuple[int, Any, Any, Any, Any]] = []
    patches: dict[int, Any] = {}
    last_pose: Any = None
    last_ids: Any = None
    if feats is not None:
        for k, (t, pose) in enumerate(
            zip(keyframes.t_ns.tolist(), keyframes.pose_xyt, strict=True)
        ):
            a = int(np.searchsorted(feats.t_ns, t, side="left"))
            b = int(np.searchsorted(feats.t_ns, t, side="right"))
            ids = feats.track_id[a:b]
            sel = np.array([int(i) in est_ids for i in ids.tolist()], dtype=bool)
            ids = ids[sel]
            uv = feats.uv_px[a:b][sel]
            if not should_insert(
                maps.params.policy,
                last_pose_xyt=last_pose,
                pose_xyt=pose,
                last_landmark_ids=last_ids,
                landmark_ids=ids,
            ):
                continue
            image_path = None
            if images is not None and robot_dir is not None and images.t_ns.shape[0]:
                j = int(np.argmin(np.abs(images.t_ns - int(t))))
                if abs(int(images.t_ns[j]) - int(t)) <= tol_ns:
                    image_path = robot_dir / images.relpath[j]
            chosen.append((k, t, pose, (ids, uv), image_path))
            last_pose, last_ids = pose, ids
    # read the chosen images (OpenCV decodes outside the interpreter lock: two threads), then
    # cut each landmark's first appearance patch in keyframe order
    topo = maps.params.topo

    def read_and_thumbnail(path: Path) -> tuple[NDArray[np.uint8], bytes]:
        image = read_gray(path)
        return image, keyframe_thumbnail(image, topo)

    paths = list(dict.fromkeys(c[4] for c in chosen if c[4] is not None))
    with ThreadPoolExecutor(max_workers=2) as pool:
        read = dict(zip(paths, pool.map(read_and_thumbnail, paths), strict=True))
    for i, (k, t, pose, (ids, uv), image_path) in enumerate(chosen):
        if image_path is None:
            continue
        image, thumb = read[image_path]
        chosen[i] = (k, t, pose, (ids, uv), thumb)
        for lid, p in zip(ids.tolist(), uv, strict=True):
            if int(lid) not in patches:
                patch = appearance_patch(image, p)
                if patch is not None:
                    patches[int(lid)] = patch
    read.clear()  # the images; the thumbnails stay in ``chosen``
    size = maps.params.feature.appearance_bytes
    appearance = np.zeros((landmarks.id.shape[0], size), dtype=np.uint8)
    n_app = 0
    for r, lid in enumerate(np.asarray(landmarks.id).tolist()):
        patch = patches.get(int(lid))
        if appearance_of is not None and int(lid) in appearance_of:
            patch = appearance_of[int(lid)]
        if patch is not None and patch.shape[0] == size:
            appearance[r] = patch
            n_app += 1
    fit = _fit_budget(maps, landmarks.id, [c[3][0] for c in chosen], feats)
    lm = maps.add_landmarks(
        landmark_id=landmarks.id[fit],
        xyz_m=landmarks.xyz_m[fit],
        cov=landmarks.cov[fit],
        appearance=appearance[fit],
    )
    n_over_budget = int((~fit).sum())
    known = {int(i) for i in np.asarray(lm.inserted).tolist()}
    n_kf = 0
    n_thumbs = 0
    for k, t, pose, (ids, uv), thumb in chosen:
        keep = np.array([int(i) in known for i in ids.tolist()], dtype=bool)
        res = maps.add_keyframe(
            key=int(keyframe_keys[k]),
            robot=robot_index,
            t_ns=int(t),
            pose_xyt=pose,
            landmark_id=ids[keep],
            uv_px=uv[keep],
            thumbnail_jpeg=thumb,
        )
        if res.inserted:
            n_kf += 1
            n_thumbs += int(thumb is not None)
    report = {
        "landmarks_inserted": int(lm.inserted.shape[0]),
        "landmarks_rejected": int(lm.rejected.shape[0]) + n_over_budget,
        "landmarks_over_budget": n_over_budget,
        "keyframes_inserted": n_kf,
        "keyframes_offered": int(keyframes.t_ns.shape[0]),
        "thumbnails": n_thumbs,
        "appearances": n_app,
    }
    return maps, report


#: each keyframe's most observed landmarks kept first when the feature map is over budget
KEYFRAME_COVER = 24


def _fit_budget(maps: MapSet, ids: Any, keyframe_ids: list[Any], feats: Any) -> NDArray[np.bool_]:
    """Choose the landmarks that fit the feature map's budget, keeping every keyframe usable.

    Under the budget every landmark is kept. Over it, the landmarks are ranked by: among the
    ``KEYFRAME_COVER`` most observed landmarks of some keyframe, then the number of keyframes
    that see them, then their observation count (ids break ties), and the best that fit are
    kept. Ranking at insertion time, before the keyframes exist, would otherwise see no
    observers and thin by id order (the oldest tracks first), emptying the first keyframes.

    Returns:
        (K,) True for the landmarks to insert.
    """
    lid = np.asarray(ids, np.int64).reshape(-1)
    cap = maps.params.budget.feature_bytes_max // maps.features.row_nbytes
    keep = np.ones(lid.shape[0], dtype=bool)
    if lid.shape[0] <= cap:
        return keep
    n_obs = np.zeros(lid.shape[0], np.int64)
    if feats is not None and feats.track_id.shape[0]:
        u, c = np.unique(feats.track_id, return_counts=True)
        pos = np.clip(np.searchsorted(u, lid), 0, max(u.shape[0] - 1, 0))
        n_obs = np.where(u[pos] == lid, c[pos], 0)
    order = np.argsort(lid)
    row = {int(i): int(r) for i, r in zip(lid[order].tolist(), order.tolist(), strict=True)}
    n_kf = np.zeros(lid.shape[0], np.int64)
    cover = np.zeros(lid.shape[0], dtype=bool)
    for kf_ids in keyframe_ids:
        rows = np.array([row[int(i)] for i in kf_ids.tolist() if int(i) in row], np.int64)
        if not rows.shape[0]:
            continue
        n_kf[rows] += 1
        best = rows[np.lexsort((lid[rows], -n_obs[rows]))[:KEYFRAME_COVER]]
        cover[best] = True
    rank = np.lexsort((lid, -n_obs, -n_kf, ~cover))
    keep[:] = False
    keep[rank[:cap]] = True
    return keep


def appearance_patch(image: Any, uv_px: Any, *, half_px: int = 6) -> Any:
    """Cut a landmark's compact appearance: a 6x6 grey patch without its 4 corners (32 bytes).

    The ``2 half_px`` square around the pixel is averaged down to 6x6 (block means), and the
    corner cells are dropped, leaving a roughly round 32-byte patch; None near the image edge.
    """
    h, w = image.shape[:2]
    u, v = round(float(uv_px[0])), round(float(uv_px[1]))
    if not (half_px <= u < w - half_px and half_px <= v < h - half_px):
        return None
    block = image[v - half_px : v + half_px, u - half_px : u + half_px].astype(np.float64)
    cell = (2 * half_px) // 6
    small = block[: 6 * cell, : 6 * cell].reshape(6, cell, 6, cell).mean(axis=(1, 3))
    mask = np.ones((6, 6), dtype=bool)
    mask[[0, 0, 5, 5], [0, 5, 0, 5]] = False
    return np.clip(np.rint(small[mask]), 0, 255).astype(np.uint8)


def drop_outlier_landmarks(maps: MapSet, estimator: Estimator) -> IntArray:
    """Remove from the maps the landmarks the estimator judged outliers; return their ids.

    The estimator decides (iSAM2 and batch: ``outlier_landmarks()``, a chi-square test on each
    landmark's smoothed reprojection residuals); an estimator without that test removes none.
    """
    fn = getattr(estimator, "outlier_landmarks", None)
    if fn is None:
        return np.zeros(0, np.int64)
    bad = np.asarray(fn(), dtype=np.int64).reshape(-1)
    bad = bad[maps.features.contains(bad)] if bad.shape[0] else bad
    if bad.shape[0]:
        maps.remove_landmarks(bad)
    return bad


def outlier_report(removed: IntArray, robot: RobotData, maps: MapSet) -> dict[str, Any]:
    """Score the estimator's outlier decisions against the simulator's track truth.

    Groundtruth is used here for the report only: how many of the landmarks the estimator
    removed were mismatched tracks (track truth -1), and how many mismatched tracks stayed in
    the map. Empty when the robot has no track truth (real data).
    """
    if robot.track_truth is None:
        return {"removed_outlier_landmarks": int(removed.shape[0])}
    truth = robot.track_truth
    bad_ids = truth[truth[:, 1] < 0, 0]
    kept = maps.features.ids
    return {
        "removed_outlier_landmarks": int(removed.shape[0]),
        "removed_that_were_mismatched": int(np.isin(removed, bad_ids).sum()),
        "removed_that_were_good": int((~np.isin(removed, bad_ids)).sum()),
        "mismatched_left_in_map": int(np.isin(kept, bad_ids).sum()),
        "mismatched_tracks": int(bad_ids.shape[0]),
    }


def keyframe_truth(maps: MapSet, groundtruth: Trajectory) -> dict[int, FloatArray]:
    """Return each keyframe's groundtruth pose at its time (for scoring and figures only).

    Args:
        maps: the maps (keyframe times).
        groundtruth: the mapping drive's groundtruth.

    Returns:
        ``{key: (3,) world_T_robot}``.
    """
    kfs = list(maps.topo.keyframes())
    if not kfs:
        return {}
    poses = interpolate_poses(groundtruth, np.array([kf.t_ns for kf in kfs], dtype=np.int64))
    return {kf.key: poses[i].copy() for i, kf in enumerate(kfs)}


@dataclass(frozen=True, kw_only=True)
class MappingRun:
    """A mapping drive and the maps built from it.

    Attributes:
        dataset: the simulated recording (replayable; groundtruth only for scoring).
        record: the iSAM2 replay of it.
        maps: the maps (outliers removed by the estimator).
        report: counts (inserted, rejected, removed outliers and their score).
    """

    dataset: Dataset
    record: RunRecord
    maps: MapSet
    report: dict[str, Any]


def map_from_run(
    robot: RobotData,
    record: RunRecord,
    estimator: Estimator,
    *,
    robot_index: int | None = None,
    robot_dir: Path | None = None,
    params: MapParams | None = None,
    appearance_of: dict[int, NDArray[np.uint8]] | None = None,
) -> tuple[MapSet, dict[str, Any]]:
    """Build the maps from a smoother's finished run, and drop the estimator's outliers.

    Args:
        robot: the robot's data (its pixel observations give each keyframe's features).
        record: the smoother's run (its smoothed trajectory gives the keyframe poses).
        estimator: the smoother (landmarks with covariances, outlier decisions).
        robot_index: multi-robot key index (None: plain keys).
        robot_dir: the robot's dataset folder, for thumbnails (None: no thumbnails).
        params: map parameters.
        appearance_of: landmark appearances by id (see :func:`build_maps`).
    """
    from vslam_fg.estimation.keys import KeyScheme

    if record.smoothed is None:
        raise ConfigError(f"{record.estimator} keeps no smoothed trajectory: no map from it")
    lm_fn = getattr(estimator, "landmarks", None)
    try:
        lms = lm_fn(with_cov=True) if lm_fn is not None else record.landmarks
    except TypeError:
        lms = record.landmarks
    keys = KeyScheme(robot=robot_index)
    kf_keys = [int(keys.pose(k)) for k in range(record.smoothed.t_ns.shape[0])]
    maps, report = build_maps(
        robot,
        record.smoothed,
        kf_keys,
        lms,
        robot_index=robot_index if robot_index is not None else 0,
        params=params,
        robot_dir=robot_dir,
        appearance_of=appearance_of,
    )
    removed = drop_outlier_landmarks(maps, estimator)
    report.update(outlier_report(removed, robot, maps))
    return maps, report


def explore_and_map(
    scenario: Scenario,
    *,
    seed: int,
    robot_index: int = 0,
    max_seconds: float | None = None,
    progress: Callable[[float], None] | None = None,
    driver: Literal["explore", "waypoint"] | None = None,
) -> MappingRun:
    """Explore: simulate the scenario's route, replay it through iSAM2, build the maps.

    The same as ``vslam-fg simulate [--driver D]`` + ``vslam-fg replay --map-out``. The route
    is driven by ``driver``: ``"explore"``, the image-based back-and-forth exploration of
    :mod:`vslam_fg.control.explore` (parallax for the feature estimates, features kept in
    view), or ``"waypoint"``, the plain waypoint follower; None: the scenario's own setting.
    The simulator drives the route on the true pose (a scripted operator); the estimate is
    not in that loop. The map keeps what the estimator accepts (:func:`map_from_run`).
    """
    from vslam_fg.pipeline.replay import run_estimator
    from vslam_fg.pipeline.setup import (
        ReplayConfig,
        make_estimator,
        observations,
        odometry_steps,
        truncate,
    )
    from vslam_fg.sim.simulator import simulate

    ds = simulate(scenario, seed=seed, driver=driver)
    rd = ds.robots[scenario.robots[robot_index].name]
    if max_seconds is not None:
        rd = truncate(rd, max_seconds)
    config = ReplayConfig()
    est = make_estimator("isam2", rd, config, ds.landmarks)
    rec = run_estimator(
        est, rd.name, odometry_steps(rd, config), observations(rd), progress=progress
    )
    maps, report = map_from_run(rd, rec, est, robot_index=None)
    report["driver"] = driver or scenario.robots[robot_index].driver_kind
    report["exploration_s"] = float(rd.odometry.t_ns[-1] - rd.odometry.t_ns[0]) * 1e-9
    return MappingRun(dataset=ds, record=rec, maps=maps, report=report)
