"""Score a tracker's output against the groundtruth of rendered images (arrays only).

The truth of each frame (:class:`TruthFrame`: the camera pose, the rendered depth map, and the
landmarks drawn with their projected centres, eq. 1) comes from the renderer; this module
does not import the simulator. :class:`TruthScorer` consumes the frames in order and counts:

* **Track points.** A track's first pixel is back-projected with its frame's depth map (eq. 1
  inverted at the known depth) to a world point; in every later frame its tracked pixel is
  compared with that point's projection (the *reprojection error*). A track born on an edge
  between two surfaces (a T-junction: not a point of the world) drifts away from its point
  and shows here.
* **Steps.** For every track that went through the geometric check (kept or rejected), the
  previous pixel is back-projected with the previous depth map and projected into the current
  frame: the step is a *mismatch* when the tracked pixel misses that by more than ``bad_px``.
  The rejections are scored against these labels (precision, recall).
* **Landmarks.** A track is *on* a landmark in a frame when it lies within ``assoc_px`` of the
  landmark's projected centre; a track that is on two different landmarks (in different
  frames) *joins two landmarks* (the mismatch an id-based front end would make). For tracks
  on a landmark, the pixel distance to the landmark's projection measures where the tracker
  puts the landmark, and its *motion error*, the tracked displacement since the first frame on
  the landmark minus the landmark's projected displacement, how well it recovers the
  landmark's known motion (free of the detector's offset at birth).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vslam_fg.geometry.camera import (
    CameraMount,
    PinholeCamera,
    camera_to_world,
    project,
    world_to_camera,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, kw_only=True)
class TruthFrame:
    """Groundtruth of one rendered frame.

    Attributes:
        pose_xyt: (3,) true ``world_T_robot``.
        depth_m: (H, W) depth of the surface at each pixel (camera z), metres.
        landmark_id: (L,) ids of the landmarks drawn.
        landmark_uv_px: (L, 2) their projected centres (eq. 1), pixels.
    """

    pose_xyt: FloatArray
    depth_m: FloatArray
    landmark_id: IntArray
    landmark_uv_px: FloatArray


@dataclass(frozen=True, kw_only=True)
class EvalParams:
    """Tolerances of the scoring.

    Attributes:
        assoc_px: a track is on a landmark within this distance of its centre, pixels.
        bad_px: a step (or a track point) is wrong beyond this error, pixels.
    """

    assoc_px: float = 1.5
    bad_px: float = 2.0


@dataclass(frozen=True, kw_only=True)
class TrackScore:
    """The scores of a run.

    Attributes:
        n_frames: frames scored.
        n_tracks: tracks seen.
        median_track_length: median number of frames a track was observed in.
        mean_track_length: their mean.
        observed_track_length: the median, over observations, of the length of the track
            an observation belongs to (the typical track an estimator sees; short tracks
            born and lost in fast turns weigh little).
        mean_tracked: mean number of tracks per frame.
        n_landmark_tracks: tracks that were on a landmark in some frame.
        n_joining: tracks on two different landmarks.
        joining_rate: ``n_joining / n_landmark_tracks``.
        joining_rate_all: ``n_joining / n_tracks``.
        landmark_err_median_px: median distance of the tracks on one landmark to that
            landmark's projection, over the frames where it is drawn, pixels.
        landmark_err_p95_px: its 95th percentile.
        landmark_bad_frac: share of those distances above ``bad_px`` (drift off the landmark).
        landmark_motion_err_median_px: median motion error of those tracks (see the module
            docstring), pixels.
        landmark_motion_err_p95_px: its 95th percentile.
        reproj_err_median_px: median reprojection error of track points (see module doc).
        reproj_bad_frac: share of track points with a reprojection error above ``bad_px``.
        n_steps: steps labelled (tracks through the geometric check with a known depth).
        n_bad_steps: mismatched steps.
        n_rejected: rejected steps.
        n_rejected_bad: rejected mismatched steps.
        precision: ``n_rejected_bad / n_rejected`` (NaN without rejections).
        recall: ``n_rejected_bad / n_bad_steps`` (NaN without mismatches).
        bad_kept_rate: mismatched steps kept, over all kept steps.
    """

    n_frames: int
    n_tracks: int
    median_track_length: float
    mean_track_length: float
    observed_track_length: float
    mean_tracked: float
    n_landmark_tracks: int
    n_joining: int
    joining_rate: float
    joining_rate_all: float
    landmark_err_median_px: float
    landmark_err_p95_px: float
    landmark_bad_frac: float
    landmark_motion_err_median_px: float
    landmark_motion_err_p95_px: float
    reproj_err_median_px: float
    reproj_bad_frac: float
    n_steps: int
    n_bad_steps: int
    n_rejected: int
    n_rejected_bad: int
    precision: float
    recall: float
    bad_kept_rate: float


def back_project_depth(
    camera: PinholeCamera,
    mount: CameraMount,
    world_T_robot: FloatArray,
    depth_m: FloatArray,
    uv_px: FloatArray,
) -> tuple[FloatArray, BoolArray]:
    """Back-project pixels to world points with a depth map (eq. 1 inverted at the depth).

    Args:
        camera: intrinsics.
        mount: camera mount.
        world_T_robot: (3,) pose.
        depth_m: (H, W) depth map (camera z), metres.
        uv_px: (N, 2) pixels; the depth is read at the nearest pixel.

    Returns:
        (world points (N, 3), ok (N,)): ok where the depth is finite.
    """
    h, w = depth_m.shape
    ui = np.clip(np.rint(uv_px[:, 0]).astype(np.int64), 0, w - 1)
    vi = np.clip(np.rint(uv_px[:, 1]).astype(np.int64), 0, h - 1)
    z = depth_m[vi, ui]
    ok = np.isfinite(z) & (z > 0)
    zs = np.where(ok, z, 1.0)
    cam = np.stack(
        [
            (uv_px[:, 0] - camera.cx_px) * zs / camera.fx_px,
            (uv_px[:, 1] - camera.cy_px) * zs / camera.fy_px,
            zs,
        ],
        axis=1,
    )
    return camera_to_world(world_T_robot, mount, cam), np.asarray(ok, dtype=np.bool_)


def _project_world(
    camera: PinholeCamera, mount: CameraMount, world_T_robot: FloatArray, xyz: FloatArray
) -> FloatArray:
    return project(camera, world_to_camera(world_T_robot, mount, xyz)).reshape(-1, 2)


def _nearest_landmark(
    uv: FloatArray, lm_id: IntArray, lm_uv: FloatArray, radius_px: float
) -> tuple[IntArray, FloatArray]:
    """Id (-1 if none within ``radius_px``) and distance of the nearest landmark centre."""
    if not lm_id.size or not uv.shape[0]:
        return np.full(uv.shape[0], -1, dtype=np.int64), np.full(uv.shape[0], np.inf)
    d = np.hypot(uv[:, None, 0] - lm_uv[None, :, 0], uv[:, None, 1] - lm_uv[None, :, 1])
    k = np.argmin(d, axis=1)
    dmin = d[np.arange(uv.shape[0]), k]
    return np.where(dmin <= radius_px, lm_id[k], -1), dmin


class TruthScorer:
    """Accumulate the scores of a tracker run frame by frame (see the module docstring).

    Args:
        camera: intrinsics.
        mount: camera mount.
        params: tolerances.
    """

    def __init__(
        self, camera: PinholeCamera, mount: CameraMount, params: EvalParams | None = None
    ) -> None:
        self.camera = camera
        self.mount = mount
        self.params = params if params is not None else EvalParams()
        self._prev_truth: TruthFrame | None = None
        self._prev_uv: dict[int, tuple[float, float]] = {}
        self._point: dict[int, FloatArray] = {}
        self._length: dict[int, int] = {}
        self._landmarks: dict[int, set[int]] = {}
        self._reproj: list[FloatArray] = []
        self._lm_err: list[FloatArray] = []
        self._lm_motion: list[FloatArray] = []
        self._lm_first: dict[int, tuple[float, float, float, float]] = {}
        self._steps: list[tuple[BoolArray, BoolArray]] = []
        self._n_frames = 0
        self._n_obs = 0

    def add(
        self,
        truth: TruthFrame,
        track_id: IntArray,
        uv_px: FloatArray,
        age: IntArray,
        rejected_id: IntArray,
        rejected_uv_px: FloatArray,
    ) -> None:
        """Score one frame: the tracks kept (ids, pixels, ages) and those rejected in it."""
        p = self.params
        cam, mount = self.camera, self.mount
        self._n_frames += 1
        self._n_obs += int(track_id.size)
        # steps through the geometric check: kept tracks with age > 0, and the rejected ones
        old = age > 0
        step_id = np.concatenate([track_id[old], rejected_id])
        step_uv = np.concatenate([uv_px[old], rejected_uv_px]).reshape(-1, 2)
        was_rejected = np.concatenate(
            [np.zeros(int(old.sum()), dtype=np.bool_), np.ones(rejected_id.size, dtype=np.bool_)]
        )
        prev = self._prev_truth
        if prev is not None and step_id.size:
            known = np.array([int(i) in self._prev_uv for i in step_id.tolist()], dtype=np.bool_)
            sid, suv, srej = step_id[known], step_uv[known], was_rejected[known]
            prev_uv = np.array([self._prev_uv[int(i)] for i in sid.tolist()]).reshape(-1, 2)
            xyz, ok = back_project_depth(cam, mount, prev.pose_xyt, prev.depth_m, prev_uv)
            expect = _project_world(cam, mount, truth.pose_xyt, xyz)
            err = np.hypot(*(suv - expect).T)
            ok &= np.isfinite(err)
            self._steps.append((err[ok] > p.bad_px, srej[ok]))
        # track points: back-project the new tracks, score the old ones
        new = ~old
        if new.any():
            xyz, ok = back_project_depth(cam, mount, truth.pose_xyt, truth.depth_m, uv_px[new])
            for tid, x, good in zip(track_id[new].tolist(), xyz, ok.tolist(), strict=True):
                if good:
                    self._point[int(tid)] = x
        have = np.array([int(i) in self._point for i in track_id.tolist()], dtype=np.bool_)
        sel = have & old
        if sel.any():
            xyz = np.stack([self._point[int(i)] for i in track_id[sel].tolist()])
            expect = _project_world(cam, mount, truth.pose_xyt, xyz)
            err = np.hypot(*(uv_px[sel] - expect).T)
            self._reproj.append(err[np.isfinite(err)])
        # landmarks
        on, _ = _nearest_landmark(uv_px, truth.landmark_id, truth.landmark_uv_px, p.assoc_px)
        for tid, lm in zip(track_id.tolist(), on.tolist(), strict=True):
            self._length[tid] = self._length.get(tid, 0) + 1
            if lm >= 0:
                self._landmarks.setdefault(tid, set()).add(lm)
        # landmark tracks: error to the landmark they are on (or were last on), if it is drawn
        lm_of = np.array(
            [
                next(iter(self._landmarks[t])) if len(self._landmarks.get(t, ())) == 1 else -1
                for t in track_id.tolist()
            ],
            dtype=np.int64,
        )
        if lm_of.size and truth.landmark_id.size:
            pos = {int(i): k for k, i in enumerate(truth.landmark_id.tolist())}
            k = np.array([pos.get(int(i), -1) for i in lm_of.tolist()], dtype=np.int64)
            ok = k >= 0
            if ok.any():
                lm_uv = truth.landmark_uv_px[k[ok]]
                self._lm_err.append(np.hypot(*(uv_px[ok] - lm_uv).T))
                motion = []
                for tid, u, lu in zip(track_id[ok].tolist(), uv_px[ok], lm_uv, strict=True):
                    first = self._lm_first.setdefault(tid, (u[0], u[1], lu[0], lu[1]))
                    du = (u[0] - first[0]) - (lu[0] - first[2])
                    dv = (u[1] - first[1]) - (lu[1] - first[3])
                    motion.append(math.hypot(du, dv))
                self._lm_motion.append(np.array(motion))
        self._prev_truth = truth
        self._prev_uv = {
            int(i): (float(u), float(v)) for i, (u, v) in zip(track_id.tolist(), uv_px, strict=True)
        }

    def result(self) -> TrackScore:
        """Return the scores so far."""
        lengths = np.array(list(self._length.values()), dtype=np.float64)
        n_tracks = int(lengths.size)
        n_lm = sum(1 for s in self._landmarks.values() if s)
        n_join = sum(1 for s in self._landmarks.values() if len(s) >= 2)
        reproj = np.concatenate(self._reproj) if self._reproj else np.zeros(0)
        lm_err = np.concatenate(self._lm_err) if self._lm_err else np.zeros(0)
        lm_mot = np.concatenate(self._lm_motion) if self._lm_motion else np.zeros(0)
        if self._steps:
            bad = np.concatenate([b for b, _ in self._steps])
            rej = np.concatenate([r for _, r in self._steps])
        else:
            bad = rej = np.zeros(0, dtype=np.bool_)
        n_rej = int(rej.sum())
        n_rb = int((rej & bad).sum())
        n_bad = int(bad.sum())
        n_kept = int((~rej).sum())

        def ratio(a: int, b: int) -> float:
            return a / b if b else math.nan

        return TrackScore(
            n_frames=self._n_frames,
            n_tracks=n_tracks,
            median_track_length=float(np.median(lengths)) if n_tracks else math.nan,
            mean_track_length=float(np.mean(lengths)) if n_tracks else math.nan,
            observed_track_length=float(np.median(np.repeat(lengths, lengths.astype(np.int64))))
            if n_tracks
            else math.nan,
            mean_tracked=self._n_obs / self._n_frames if self._n_frames else math.nan,
            n_landmark_tracks=n_lm,
            n_joining=n_join,
            joining_rate=ratio(n_join, n_lm),
            joining_rate_all=ratio(n_join, n_tracks),
            landmark_err_median_px=float(np.median(lm_err)) if lm_err.size else math.nan,
            landmark_err_p95_px=float(np.percentile(lm_err, 95)) if lm_err.size else math.nan,
            landmark_bad_frac=float(np.mean(lm_err > self.params.bad_px))
            if lm_err.size
            else math.nan,
            landmark_motion_err_median_px=float(np.median(lm_mot)) if lm_mot.size else math.nan,
            landmark_motion_err_p95_px=float(np.percentile(lm_mot, 95))
            if lm_mot.size
            else math.nan,
            reproj_err_median_px=float(np.median(reproj)) if reproj.size else math.nan,
            reproj_bad_frac=float(np.mean(reproj > self.params.bad_px))
            if reproj.size
            else math.nan,
            n_steps=int(bad.size),
            n_bad_steps=n_bad,
            n_rejected=n_rej,
            n_rejected_bad=n_rb,
            precision=ratio(n_rb, n_rej),
            recall=ratio(n_rb, n_bad),
            bad_kept_rate=ratio(int((~rej & bad).sum()), n_kept),
        )


@dataclass(frozen=True, kw_only=True)
class ReIdScore:
    """Re-identification against a map, scored with the renderer's landmark ids.

    Counts are over (frame, landmark) pairs of the mapped landmarks drawn in view.

    Attributes:
        frames: frames scored.
        frames_accepted: frames whose association was accepted.
        in_view: mapped landmarks drawn in view.
        detected: those with a keypoint on them (within the truth radius).
        detected_accepted: those detected in frames whose association was accepted.
        reidentified: those the accepted association gave to a keypoint on them.
        accepted: accepted associations.
        wrong: accepted associations whose keypoint is not on their landmark.
    """

    frames: int
    frames_accepted: int
    in_view: int
    detected: int
    detected_accepted: int
    reidentified: int
    accepted: int
    wrong: int

    @property
    def rate_detected(self) -> float:
        """Share of the detected mapped landmarks that were re-identified."""
        return self.reidentified / self.detected if self.detected else math.nan

    @property
    def rate_accepted(self) -> float:
        """Share of the detected mapped landmarks re-identified, in the accepted frames."""
        return self.reidentified / self.detected_accepted if self.detected_accepted else math.nan

    @property
    def rate_in_view(self) -> float:
        """Share of the mapped landmarks in view that were re-identified."""
        return self.reidentified / self.in_view if self.in_view else math.nan

    @property
    def precision(self) -> float:
        """Share of the accepted associations that are right."""
        return 1.0 - self.wrong / self.accepted if self.accepted else math.nan


class ReIdScorer:
    """Accumulate :class:`ReIdScore` over frames.

    Args:
        mapped_id: (K,) the map's landmark ids (true ids: the scored map's ids are the
            renderer's).
    """

    def __init__(self, mapped_id: IntArray) -> None:
        self.mapped = np.unique(np.asarray(mapped_id, dtype=np.int64))
        self._c = dict.fromkeys(
            (
                "frames",
                "frames_accepted",
                "in_view",
                "detected",
                "detected_accepted",
                "reidentified",
                "accepted",
                "wrong",
            ),
            0,
        )

    def add(
        self,
        truth_id: IntArray,
        visible_id: IntArray,
        keypoint_index: IntArray,
        landmark_id: IntArray,
    ) -> None:
        """Score one frame.

        Args:
            truth_id: (N,) landmark each keypoint lies on (-1: none).
            visible_id: (L,) landmarks drawn in the frame.
            keypoint_index: (A,) keypoints of the accepted associations.
            landmark_id: (A,) their landmarks.
        """
        vis = np.intersect1d(np.asarray(visible_id, np.int64), self.mapped)
        det = np.intersect1d(vis, truth_id)
        right = truth_id[keypoint_index] == landmark_id
        c = self._c
        c["frames"] += 1
        c["frames_accepted"] += int(keypoint_index.shape[0] > 0)
        c["in_view"] += int(vis.shape[0])
        c["detected"] += int(det.shape[0])
        c["detected_accepted"] += int(det.shape[0]) if keypoint_index.shape[0] else 0
        c["reidentified"] += int(np.intersect1d(vis, landmark_id[right]).shape[0])
        c["accepted"] += int(keypoint_index.shape[0])
        c["wrong"] += int((~right).sum())

    def result(self) -> ReIdScore:
        """Return the totals so far."""
        return ReIdScore(**self._c)
