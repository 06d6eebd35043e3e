"""Image-based exploration: back-and-forth zig-zag strokes along a route (Secs. II and VI).

The feature EKF of Sec. II (:mod:`vslam_fg.estimation.ekf_feature`) estimates each feature's
camera-frame position ``(p1, p3, h)`` from its pixels alone, so its depth only becomes
observable through parallax: the bearing of a feature at range ``r`` and bearing ``b`` changes
at ``v sin(b - a) / r`` when the camera translates at speed ``v`` in direction ``a`` (robot
frame). Driving straight at a feature (``b = a``) teaches the filter nothing about its depth;
and driving forward makes the features flow out of the image, so that the tracks end before
the filter has converged (Civera, Davison and Montiel, "Inverse depth parametrization for
monocular SLAM", IEEE T-RO 24(5), 2008: the depth accuracy is governed by the parallax angle
accumulated along one track). The paper explores with back-and-forth motions (Sec. VI); the
law here makes that concrete:

* **Strokes.** The route (waypoint to waypoint) is driven in forward strokes of ``stroke_m``,
  each followed by a backward stroke of ``back_m < stroke_m``, so that the net progress per
  cycle is about ``stroke_m - back_m``. Backing up moves the features towards the image
  centre: those that the forward stroke pushed to the border come back into view and their
  tracks (hence their filters) go on.
* **Zig-zag.** Forward stroke ``k`` is driven on the heading ``route + s_k zigzag`` with
  ``s_k = +-1`` alternating (:func:`stroke_heading`), which gives the features straight ahead
  a lateral baseline. With ``back_crossing`` (the default) the backward stroke is driven on
  the *next* stroke's heading ``route - s_k zigzag``: the robot keeps moving sideways while it
  backs up, so the backward stroke adds new viewpoints instead of retracing the forward one
  (the path is a chain of V's). On the office route's first stretch
  (``experiments/explore/run.py``, 3 seeds) this converges 15-33 % more features within
  0.3 m of the truth than the waypoint driver, at a similar median error; retracing instead
  converged about as many as the waypoint driver. Most of the gain is coverage (the zig-zag
  headings see ~20 % more landmarks); the good fraction per track is about the same. A stroke
  also ends when the robot is more than ``max_offset_m`` off the route line on the side it is
  heading to, so the zig-zag stays inside a corridor-sized band around the route.
* **Features in view.** The commanded heading is pulled towards the image centroid of the
  tracked features by a bounded yaw correction (``center_gain``, at most ``max_center_deg``),
  which keeps the features away from the image border; and a forward stroke ends early
  (after at least ``min_stroke_m``) when fewer than ``keep_frac`` of the features tracked at
  its start are still inside the image minus a ``border_px`` margin, or fewer than
  ``min_features`` features are (features leaving the view, or occluded by an obstacle that
  came between): the robot then reverses towards where they were seen
  (:func:`stroke_should_end`). An early stroke's backward stroke is shortened in proportion,
  so the net progress stays positive.
* **Waypoints.** Within ``approach_m`` (along the route) of a waypoint, and for the turn onto
  the next route segment, the robot uses the waypoint law
  (:func:`vslam_fg.control.driver.waypoint_command`) as
  :class:`~vslam_fg.control.driver.WaypointDriver` does; every other command is that same law
  steered at a carrot point ``lookahead_m`` ahead on the commanded heading (backwards: the law
  applied to the robot turned by pi, with the speed negated), so the velocity and acceleration
  limits of ``DriverParams`` hold throughout.

The law is image-based: it reads only the current image's tracked features (ids and pixels)
and the robot pose relative to the route for the coarse progress, never the world's walls or
the landmark positions. In simulation the images are the simulated camera's
(:class:`vslam_fg.sim.sensors.SimCamera`), handed to :meth:`ExploreDriver.command` as they
are taken, and the pose is the true one: the simulator drives the exploration as an operator
would, it is not closed on the estimate.

:func:`score_feature_ekf` measures what the law is for: it runs the Sec. II feature EKF
(:class:`~vslam_fg.estimation.ekf_feature.FeatureBank`) on a simulated drive's tracks and
odometry and scores the converged features against the groundtruth landmarks.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from enum import Enum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vslam_fg.control.driver import DriverParams, RouteProgress, waypoint_command
from vslam_fg.errors import ConfigError
from vslam_fg.estimation.base import PixelObservations
from vslam_fg.estimation.ekf_feature import FeatureBank, FeatureEkfParams, feature_to_world
from vslam_fg.geometry.camera import CameraMount, PinholeCamera, pixel_bearing_rad
from vslam_fg.geometry.se2 import wrap_angle
from vslam_fg.models.noise import WheelNoise
from vslam_fg.models.odometry import steps_from_wheel_angles
from vslam_fg.records import Landmarks, RobotData

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class ExploreParams:
    """Tunables of the exploration law (see the module docstring).

    Attributes:
        stroke_m: length of a forward stroke, metres.
        back_m: length of the backward stroke after a full forward stroke, metres
            (``< stroke_m``: net progress ``stroke_m - back_m`` per cycle).
        zigzag_deg: heading offset from the route direction, alternating sign per stroke.
        max_offset_m: a forward stroke ends when the robot is this far off the route line on
            the side it is heading to, metres.
        min_stroke_m: a forward stroke never ends on an image criterion before this, metres.
        keep_frac: a forward stroke ends when fewer than this fraction of the features inside
            the image (minus the border) at its start still are.
        min_features: ... or when fewer than this many features are inside.
        border_px: margin of the image inside which a feature counts as about to leave, px.
        center_gain: weight in [0, 1] of the features' centroid direction in the commanded
            heading (the image-based yaw correction).
        max_center_deg: bound of that correction, degrees.
        approach_m: within this distance (along the route) of a waypoint, drive straight to
            it with the waypoint law, metres.
        lookahead_m: distance of the carrot point on the commanded heading, metres.
        aligned_deg: a turn onto a new route segment ends when the heading is within this of
            the segment direction, degrees.
        back_crossing: drive the backward stroke on the next stroke's zig-zag heading (True)
            or retrace the forward stroke on its final heading (False).
    """

    stroke_m: float = 1.0
    back_m: float = 0.5
    zigzag_deg: float = 12.0
    max_offset_m: float = 0.3
    min_stroke_m: float = 0.5
    keep_frac: float = 0.3
    min_features: int = 6
    border_px: float = 60.0
    center_gain: float = 0.5
    max_center_deg: float = 10.0
    approach_m: float = 0.8
    lookahead_m: float = 1.0
    aligned_deg: float = 15.0
    back_crossing: bool = True

    def __post_init__(self) -> None:
        for f in fields(self):
            v = float(getattr(self, f.name))
            if not math.isfinite(v):
                raise ConfigError(f"{f.name} must be finite, got {v}")
        for name in ("stroke_m", "back_m", "max_offset_m", "approach_m", "lookahead_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.back_m < self.stroke_m:
            raise ConfigError(
                f"back_m ({self.back_m}) must be below stroke_m ({self.stroke_m}) for net progress"
            )
        if not 0 <= self.min_stroke_m <= self.stroke_m:
            raise ConfigError(f"min_stroke_m must be in [0, stroke_m], got {self.min_stroke_m}")
        for name in ("zigzag_deg", "max_center_deg", "aligned_deg"):
            if not 0 <= getattr(self, name) < 90:
                raise ConfigError(f"{name} must be in [0, 90), got {getattr(self, name)}")
        for name in ("keep_frac", "center_gain"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not isinstance(self.back_crossing, bool):
            raise ConfigError(f"back_crossing must be true or false, got {self.back_crossing!r}")
        if self.min_features < 0 or int(self.min_features) != self.min_features:
            raise ConfigError(f"min_features must be an integer >= 0, got {self.min_features}")
        if self.border_px < 0:
            raise ConfigError(f"border_px must be >= 0, got {self.border_px}")


# --------------------------------------------------------------------------- the law


def centroid_bearing_rad(camera: PinholeCamera, uv_px: ArrayLike) -> float | None:
    """Return the mean bearing of features in the robot frame (left positive), or None.

    The bearing of a pixel is :func:`vslam_fg.geometry.camera.pixel_bearing_rad`,
    ``-atan((u - cx) / fx)`` (eq. 1: image ``u`` grows to the right, robot ``y`` to the left);
    it depends only on the mount's rotation, which every :class:`CameraMount` shares.

    Args:
        camera: intrinsics.
        uv_px: (N, 2) pixels.

    Returns:
        The mean bearing in radians, None for no features.
    """
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    if uv.shape[0] == 0:
        return None
    return float(np.mean(pixel_bearing_rad(camera, CameraMount(), uv)))


def inner_mask(camera: PinholeCamera, uv_px: ArrayLike, border_px: float) -> NDArray[np.bool_]:
    """Tell which pixels lie inside the image minus a ``border_px`` margin, (N,)."""
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    return np.asarray(
        (uv[:, 0] >= border_px)
        & (uv[:, 0] < camera.width_px - border_px)
        & (uv[:, 1] >= border_px)
        & (uv[:, 1] < camera.height_px - border_px),
        dtype=np.bool_,
    )


def stroke_heading(
    route_dir_rad: float,
    sign: int,
    theta_rad: float,
    centroid_rad: float | None,
    params: ExploreParams,
) -> float:
    """Return the commanded heading of a forward stroke, world frame, radians.

    ``base = route + sign zigzag``; the image-based correction pulls it towards the world
    direction of the features' centroid, ``theta + centroid``:
    ``base + clip(center_gain wrap(theta + centroid - base), +-max_center)``.

    Args:
        route_dir_rad: direction of the current route segment.
        sign: +1 (left of the route) or -1 (right) for this stroke.
        theta_rad: current heading.
        centroid_rad: the tracked features' mean bearing (robot frame), None if none.
        params: exploration tunables.
    """
    base = route_dir_rad + sign * math.radians(params.zigzag_deg)
    if centroid_rad is None:
        return float(wrap_angle(base))
    pull = params.center_gain * float(wrap_angle(theta_rad + centroid_rad - base))
    lim = math.radians(params.max_center_deg)
    return float(wrap_angle(base + min(max(pull, -lim), lim)))


def stroke_should_end(
    traveled_m: float,
    n_start: int,
    n_kept: int,
    n_inner: int,
    params: ExploreParams,
) -> str | None:
    """Decide whether a forward stroke ends; return the reason, or None to go on.

    Args:
        traveled_m: signed distance driven since the stroke started, metres.
        n_start: features inside the image (minus the border) at the stroke's start.
        n_kept: how many of those are still inside now.
        n_inner: features inside now (old and new).
        params: exploration tunables.

    Returns:
        ``"length"``, ``"features_leaving"``, ``"few_features"`` or None.
    """
    if traveled_m >= params.stroke_m:
        return "length"
    if traveled_m < params.min_stroke_m:
        return None
    if n_start > 0 and n_kept < params.keep_frac * n_start:
        return "features_leaving"
    if n_start >= params.min_features and n_inner < params.min_features:
        return "few_features"
    return None


def reverse_command(
    pose_xyt: ArrayLike,
    heading_rad: float,
    params: DriverParams,
    lookahead_m: float,
    *,
    prev_v_w: tuple[float, float],
    dt_s: float | None,
) -> tuple[float, float]:
    """Back up on a held heading with the waypoint law, within the same limits.

    The waypoint law is applied to the robot turned by pi (a robot facing backwards), steered
    at a point ``lookahead_m`` behind on the heading; its speed is negated (its yaw rate is
    the same: the turned robot's heading is ``theta + pi``).

    Returns:
        (v_mps <= 0 once the ramp has passed 0, w_radps).
    """
    p = np.asarray(pose_xyt, dtype=np.float64)
    back = heading_rad + math.pi
    mirrored = np.array([p[0], p[1], float(wrap_angle(p[2] + math.pi))])
    carrot = p[:2] + lookahead_m * np.array([math.cos(back), math.sin(back)])
    v, w = waypoint_command(
        mirrored, carrot, params, prev_v_w=(-prev_v_w[0], prev_v_w[1]), dt_s=dt_s
    )
    return -v, w


def forward_command(
    pose_xyt: ArrayLike,
    heading_rad: float,
    params: DriverParams,
    lookahead_m: float,
    *,
    prev_v_w: tuple[float, float],
    dt_s: float | None,
) -> tuple[float, float]:
    """Drive forward on a heading: the waypoint law at a carrot ``lookahead_m`` ahead."""
    p = np.asarray(pose_xyt, dtype=np.float64)
    carrot = p[:2] + lookahead_m * np.array([math.cos(heading_rad), math.sin(heading_rad)])
    return waypoint_command(p, carrot, params, prev_v_w=prev_v_w, dt_s=dt_s)


def route_frame(
    seg_start_xy: FloatArray, target_xy: FloatArray, pose_xyt: FloatArray
) -> tuple[float, float, float]:
    """Return the route direction (rad), the distance left along it and the cross-track offset.

    Args:
        seg_start_xy: (2,) start of the segment (previous waypoint, or the start point).
        target_xy: (2,) the segment's end (the next waypoint).
        pose_xyt: (3,) ``world_T_robot``.

    Returns:
        (direction rad, distance to go along the segment m, offset m, left positive).
    """
    d = target_xy - seg_start_xy
    n = math.hypot(float(d[0]), float(d[1]))
    rel = target_xy - pose_xyt[:2]
    if n < 1e-9:
        return math.atan2(float(rel[1]), float(rel[0])), math.hypot(*rel.tolist()), 0.0
    ux, uy = float(d[0]) / n, float(d[1]) / n
    off = pose_xyt[:2] - seg_start_xy
    return (
        math.atan2(uy, ux),
        ux * float(rel[0]) + uy * float(rel[1]),
        ux * float(off[1]) - uy * float(off[0]),
    )


# --------------------------------------------------------------------------- the shell


class Phase(Enum):
    """What the exploration driver is doing."""

    TURN = "turn"
    FORWARD = "forward"
    BACKWARD = "backward"
    APPROACH = "approach"
    STOP = "stop"


def _ramp(target: float, prev: float, max_step: float) -> float:
    return min(max(target, prev - max_step), prev + max_step)


class ExploreDriver(RouteProgress):
    """Explore along a route in zig-zag back-and-forth strokes; a :class:`Driver`.

    Decides from each image's ``(track_id, uv_px)`` only (handed to :meth:`command` when an
    image is taken); the pose is used for the stroke lengths (signed arc length) and the
    route progress (distance to go and offset from the route line).

    Attributes:
        reached_t_ns: time at which each waypoint was reached.
        strokes: ``(t_ns, phase, reason)`` at each phase change (for reports and tests).
        n_images: images taken.

    Args:
        waypoints_xy_m: (K, 2) route, metres.
        params: velocity and acceleration limits, waypoint law gains.
        explore: exploration tunables.
        camera: intrinsics (image size, centre, focal length) of the images.
    """

    def __init__(
        self,
        waypoints_xy_m: Sequence[Sequence[float]] | FloatArray,
        params: DriverParams,
        explore: ExploreParams,
        camera: PinholeCamera,
    ) -> None:
        self.waypoints_xy_m = np.asarray(waypoints_xy_m, dtype=np.float64).reshape(-1, 2)
        self.params = params
        self.explore = explore
        self.camera = camera
        self.index = 0
        self.reached_t_ns: list[int] = []
        self.strokes: list[tuple[int, str, str]] = []
        self.n_images = 0
        self.phase = Phase.TURN
        self._prev = (0.0, 0.0)
        self._prev_t_ns: int | None = None
        self._prev_pose: FloatArray | None = None
        self._seg_start: FloatArray | None = None
        self._s_m = 0.0  # signed arc length driven
        self._stroke_s0 = 0.0
        self._back_len = 0.0
        self._hold_rad = 0.0
        self._sign = -1
        self._start_ids: IntArray | None = None
        self._ids = np.zeros(0, dtype=np.int64)
        self._uv = np.zeros((0, 2))
        self._centroid_rad: float | None = None  # of the last image's features

    def _set_phase(self, t_ns: int, phase: Phase, reason: str) -> None:
        self.phase = phase
        self.strokes.append((t_ns, phase.value, reason))

    def _take_image(self, image: PixelObservations | None) -> bool:
        if image is None:
            return False
        self._ids = np.asarray(image.track_id, dtype=np.int64).reshape(-1)
        self._uv = np.asarray(image.uv_px, dtype=np.float64).reshape(-1, 2)
        self._centroid_rad = centroid_bearing_rad(self.camera, self._uv)
        self.n_images += 1
        return True

    def _inner_ids(self) -> IntArray:
        return self._ids[inner_mask(self.camera, self._uv, self.explore.border_px)]

    def _start_forward(self, t_ns: int, reason: str) -> None:
        self._sign = -self._sign
        self._stroke_s0 = self._s_m
        self._start_ids = None  # taken at the next image
        self._set_phase(t_ns, Phase.FORWARD, reason)

    def command(
        self, t_ns: int, pose_xyt: FloatArray, image: PixelObservations | None = None
    ) -> tuple[float, float]:
        """Return the command ``(v_mps, w_radps)`` for the pose ``world_T_robot`` at ``t_ns``.

        Args:
            t_ns: time.
            pose_xyt: (3,) the robot's pose.
            image: the image taken at ``t_ns`` (None: no image at this tick).
        """
        pose = np.asarray(pose_xyt, dtype=np.float64)
        ex = self.explore
        dt_s = None if self._prev_t_ns is None else (t_ns - self._prev_t_ns) * 1e-9
        self._prev_t_ns = t_ns
        if self._prev_pose is not None:
            step = pose[:2] - self._prev_pose[:2]
            self._s_m += math.cos(pose[2]) * float(step[0]) + math.sin(pose[2]) * float(step[1])
        self._prev_pose = pose.copy()
        if self._seg_start is None:
            self._seg_start = pose[:2].copy()
        new_image = self._take_image(image)

        n = len(self.waypoints_xy_m)
        while self.index < n:
            wp = self.waypoints_xy_m[self.index]
            if math.hypot(float(wp[0] - pose[0]), float(wp[1] - pose[1])) > self.params.tolerance_m:
                break
            self.reached_t_ns.append(t_ns)
            self._seg_start = wp.copy()
            self.index += 1
            if self.index < n:
                self._set_phase(t_ns, Phase.TURN, "waypoint")
        if self.index >= n:
            if self.phase is not Phase.STOP:
                self._set_phase(t_ns, Phase.STOP, "route_done")
            step_s = 1.0 if dt_s is None else dt_s
            v = _ramp(0.0, self._prev[0], self.params.max_accel_mps2 * step_s)
            w = _ramp(0.0, self._prev[1], self.params.max_yaw_accel_radps2 * step_s)
            self._prev = (v, w)
            return v, w

        target = self.waypoints_xy_m[self.index]
        final = self.index == n - 1
        route_dir, to_go, offset = route_frame(self._seg_start, target, pose)
        if self.phase is Phase.TURN:
            err = abs(float(wrap_angle(route_dir - pose[2])))
            if to_go < ex.approach_m:
                self._set_phase(t_ns, Phase.APPROACH, "near_waypoint")
            elif err < math.radians(ex.aligned_deg):
                self._start_forward(t_ns, "aligned")
        if self.phase is Phase.FORWARD and to_go < ex.approach_m:
            self._set_phase(t_ns, Phase.APPROACH, "near_waypoint")
        if self.phase is Phase.FORWARD and new_image:
            inner = self._inner_ids()
            if self._start_ids is None:
                self._start_ids = inner
            reason = stroke_should_end(
                self._s_m - self._stroke_s0,
                int(self._start_ids.shape[0]),
                int(np.isin(self._start_ids, inner).sum()),
                int(inner.shape[0]),
                ex,
            )
            if reason is None and self._sign * offset > ex.max_offset_m:
                reason = "offset"
            if reason is not None:
                traveled = max(self._s_m - self._stroke_s0, 0.0)
                self._back_len = ex.back_m * min(1.0, traveled / ex.stroke_m)
                self._stroke_s0 = self._s_m
                self._hold_rad = (
                    float(wrap_angle(route_dir - self._sign * math.radians(ex.zigzag_deg)))
                    if ex.back_crossing
                    else float(pose[2])
                )
                self._set_phase(t_ns, Phase.BACKWARD, reason)
        if self.phase is Phase.BACKWARD and self._stroke_s0 - self._s_m >= self._back_len:
            self._start_forward(t_ns, "back_done")

        if self.phase is Phase.FORWARD:
            heading = stroke_heading(
                route_dir,
                self._sign,
                float(pose[2]),
                self._centroid_rad,
                ex,
            )
            v, w = forward_command(
                pose, heading, self.params, ex.lookahead_m, prev_v_w=self._prev, dt_s=dt_s
            )
        elif self.phase is Phase.BACKWARD:
            v, w = reverse_command(
                pose, self._hold_rad, self.params, ex.lookahead_m, prev_v_w=self._prev, dt_s=dt_s
            )
        elif self.phase is Phase.TURN:
            heading = route_dir
            v, w = forward_command(
                pose, heading, self.params, ex.lookahead_m, prev_v_w=self._prev, dt_s=dt_s
            )
        else:  # APPROACH
            v, w = waypoint_command(
                pose, target, self.params, prev_v_w=self._prev, dt_s=dt_s, final=final
            )
        self._prev = (v, w)
        return v, w


# --------------------------------------------------------------------------- scoring


@dataclass(frozen=True, kw_only=True)
class FeatureEkfScore:
    """How the Sec. II feature EKF fares on one drive's tracks.

    Attributes:
        n_tracks: inlier track ids in the feature stream.
        n_converged: distinct inlier landmarks whose filter converged (first time counted).
        n_good: converged ones within ``good_m`` of the true landmark.
        median_error_m: median world error of the converged features at convergence.
        p90_error_m: 90th percentile of that error.
        good_m: the tolerance of ``n_good``.
    """

    n_tracks: int
    n_converged: int
    n_good: int
    median_error_m: float
    p90_error_m: float
    good_m: float


def score_feature_ekf(
    robot: RobotData,
    landmarks: Landmarks,
    params: FeatureEkfParams,
    wheel_noise: WheelNoise,
    *,
    good_m: float = 0.3,
) -> FeatureEkfScore:
    """Run the Sec. II feature EKF bank on a drive's tracks; score converged features vs truth.

    The odometry arcs ``(ds, dtheta)`` (from the wheel angles, with the covariance of
    ``wheel_noise``) that end at or before an image are predicted before it corrects the
    bank. A converged feature (``FeatureBank.pop_converged``) is read out to the world with
    the *true* pose at its image (``feature_to_world``), so that the error is the feature
    filter's alone; each landmark is scored the first time it converges.

    Args:
        robot: simulated robot data (odometry ``wheel_angles``, features, groundtruth and
            track truth).
        landmarks: the true landmarks.
        params: feature EKF parameters.
        wheel_noise: slip model for the odometry covariance.
        good_m: tolerance of ``n_good``, metres.

    Returns:
        The score.
    """
    from vslam_fg.eval.metrics import interpolate_poses  # scipy: only when scoring

    gt, feats, truth = robot.groundtruth, robot.features, robot.track_truth
    cam = robot.calibration.camera
    if gt is None or feats is None or truth is None or cam is None:
        raise ValueError(f"{robot.name}: need groundtruth, features, track truth and a camera")
    if robot.odometry.kind != "wheel_angles":
        raise ValueError(f"{robot.name}: need wheel_angles odometry, got {robot.odometry.kind}")
    steps = steps_from_wheel_angles(
        robot.odometry.t_ns, robot.odometry.values, robot.calibration.wheels, wheel_noise
    )
    mount = robot.calibration.mount
    lm_of_track = {int(t): int(lm) for t, lm in truth.tolist()}
    lm_xyz = {int(i): p for i, p in zip(landmarks.id.tolist(), landmarks.xyz_m, strict=True)}
    bank = FeatureBank(params, cam)
    times, starts = np.unique(feats.t_ns, return_index=True)
    ends = np.append(starts[1:], feats.t_ns.shape[0])
    poses = interpolate_poses(gt, times)
    k = 0
    errors: dict[int, float] = {}
    for j, t in enumerate(times.tolist()):
        while k < len(steps) and steps.t1_ns[k] <= t:
            bank.predict(
                float(steps.ds_m[k]), float(steps.dtheta_rad[k]), steps.cov[k], mount.forward_m
            )
            k += 1
        a, b = int(starts[j]), int(ends[j])
        bank.observe(feats.track_id[a:b], feats.uv_px[a:b])
        popped = bank.pop_converged()
        if not popped:
            continue
        st = np.stack([s for _, s, _ in popped])
        cv = np.stack([c for _, _, c in popped])
        world, _, _ = feature_to_world(poses[j], mount, st, cv)
        for (tid, _, _), wp in zip(popped, world, strict=True):
            lm = lm_of_track.get(tid, -1)
            if lm < 0 or lm in errors or lm not in lm_xyz:
                continue
            errors[lm] = float(np.linalg.norm(wp - lm_xyz[lm]))
    err = np.array(list(errors.values()))
    seen = set(np.unique(feats.track_id).tolist())
    return FeatureEkfScore(
        n_tracks=sum(1 for t, lm in lm_of_track.items() if lm >= 0 and t in seen),
        n_converged=int(err.shape[0]),
        n_good=int(np.sum(err < good_m)),
        median_error_m=float(np.median(err)) if err.size else math.nan,
        p90_error_m=float(np.quantile(err, 0.9)) if err.size else math.nan,
        good_m=good_m,
    )
