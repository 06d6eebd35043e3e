"""Calibrate the camera mount ``robot_T_cam`` (and the wheels) from a drive past known landmarks.

The problem is one factor graph, solved in batch with Levenberg-Marquardt:

* one ``Pose2`` variable ``world_T_robot`` per image frame (unknown: the calibration never reads
  groundtruth poses);
* between consecutive frames, an odometry factor from the encoder readings: the wheel-angle
  increments ``(dr, dl)`` of the frame interval give one arc ``ds = R (dr + dl) / 2``,
  ``dtheta = R (dr - dl) / L`` (the unicycle model of ``models/unicycle.py``), with the
  covariance of ``models.unicycle.odometry_covariance`` mapped through
  ``models.unicycle.increment_jacobian``. With fixed wheels this is a native
  ``BetweenFactorPose2``; with ``estimate_wheels`` it is a ``gtsam.CustomFactor`` over
  ``(Pose2, Pose2, Point2 (R, L))`` with central-difference Jacobians on the manifold;
* per observation of a known landmark, a native ``gtsam.PlanarProjectionFactor3`` over
  ``(Pose2, Pose3 robot_T_cam, Cal3DS2)``: the landmark position is the surveyed one, the mount
  is the unknown, and the intrinsics are held at the camera's by a tight prior;
* weak priors on the mount (and the wheels) around their nominal values, wide enough
  (``mount_prior_*``, ``wheel_prior_std_frac``) not to bias a well-observed estimate, so that an
  unobservable direction shows up as a marginal standard deviation close to the prior's
  instead of a singular system.

Association: a feature track whose id equals the id of a landmark of the known-landmark file is
an observation of that landmark (surveyed landmarks carry their identity, e.g. a fiducial's
id, and the front end reports it as the track id); other tracks are ignored. Observations whose
residual exceeds ``outlier_gate_px`` after a first solve are dropped and the graph is solved
again (a mismatched track), and the Huber loss bounds the influence of the rest.

Start: the first pose is found from the first frames by inverting eq. (1) for the landmarks'
known heights (eq. (4), with the nominal mount), chaining those frames by dead reckoning and
aligning the back-projected points to the known landmarks in the plane; the later poses are
dead-reckoned from it.

Identifiability (what the drive must contain):

* ``height`` (z), pitch and roll: landmarks seen at several heights above and below the
  optical axis, over a range of depths (the robot's poses are planar, so the camera height and
  its tilt are observed directly by the vertical image coordinates).
* yaw: straight driving is enough (the robot moves along its own x axis, so a yaw of the
  camera shows up as the landmarks' image motion not converging to the image centre).
* ``forward`` (x) and lateral (y) offsets: turns. While driving straight, moving the camera
  along or across the robot only shifts the camera path, which the unknown poses absorb; a
  rotation of the robot sweeps an offset camera along an arc of that radius. The larger and the
  more varied the turns (left and right), the better.
* wheel radius: the distance driven against landmarks at known positions (straight driving is
  enough, over a baseline of metres).
* axle length: turns, for the heading change against the wheel-angle difference.

After the solve, :func:`check_identifiable` compares the marginal standard deviations with
:class:`ExtrinsicParams`' limits; the job refuses to write a parameter that the drive did not
determine.

The records model the mount as a forward camera with a horizontal optical axis
(``geometry.camera.CameraMount``: ``forward_m`` and ``height_m``). The solve estimates the full
``robot_T_cam`` (six degrees of freedom) so that a lateral offset, a yaw, a pitch or a roll
of the real camera is measured and reported rather than silently absorbed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gtsam
import numpy as np
from numpy.typing import NDArray

from vslam_fg.errors import ConfigError, DegenerateError
from vslam_fg.geometry.camera import (
    ROBOT_R_CAM_FORWARD,
    CameraMount,
    PinholeCamera,
    back_project_known_height,
    camera_to_robot,
)
from vslam_fg.geometry.se2 import compose, transform_points
from vslam_fg.models.noise import WheelNoise
from vslam_fg.models.unicycle import (
    WheelParams,
    increment,
    increment_jacobian,
    odometry_covariance,
)
from vslam_fg.records import FeatureStream, Landmarks, OdometryStream

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_X = "x"
MOUNT_KEY = int(gtsam.symbol("o", 0))
CALIB_KEY = int(gtsam.symbol("k", 0))
WHEELS_KEY = int(gtsam.symbol("w", 0))


def _pose_key(k: int) -> int:
    return int(gtsam.symbol(_X, k))


@dataclass(frozen=True, kw_only=True)
class ExtrinsicParams:
    """Tunables of the extrinsic (and wheel) calibration.

    Attributes:
        pixel_std_px: pixel noise of an observation, pixels.
        huber_k: Huber threshold of the projection factors, in standard deviations.
        outlier_gate_px: after the first solve, observations with a larger residual are dropped.
        wheel_noise: slip model of the odometry factors.
        frame_stride: use every k-th image frame (1: all).
        init_frames: frames used to find the start pose.
        min_init_row_px: eq. (4) is used for the start only where ``|v - cy|`` exceeds this.
        min_observations: fewer usable observations than this is refused.
        mount_prior_trans_std_m: weak prior on the mount's translation, metres.
        mount_prior_rot_std_rad: weak prior on the mount's rotation, radians.
        wheel_prior_std_frac: weak prior on the wheel radius and axle, relative.
        lateral_std_floor_m: floor of the lateral std of an odometry increment, metres.
        max_iterations: Levenberg-Marquardt iterations per solve.
        max_translation_std_m: a mount translation with a larger marginal std is unidentified.
        max_angle_std_rad: a mount angle with a larger marginal std is unidentified.
        max_wheel_std_frac: a wheel radius or axle with a larger relative std is unidentified.
    """

    pixel_std_px: float = 1.0
    huber_k: float = 2.0
    outlier_gate_px: float = 5.0
    wheel_noise: WheelNoise = field(default_factory=WheelNoise)
    frame_stride: int = 1
    init_frames: int = 30
    min_init_row_px: float = 15.0
    min_observations: int = 30
    mount_prior_trans_std_m: float = 0.5
    mount_prior_rot_std_rad: float = 0.5
    wheel_prior_std_frac: float = 0.2
    lateral_std_floor_m: float = 1e-4
    max_iterations: int = 100
    max_translation_std_m: float = 0.005
    max_angle_std_rad: float = math.radians(0.25)
    max_wheel_std_frac: float = 0.005

    def __post_init__(self) -> None:
        for name in (
            "pixel_std_px",
            "huber_k",
            "outlier_gate_px",
            "mount_prior_trans_std_m",
            "mount_prior_rot_std_rad",
            "wheel_prior_std_frac",
            "lateral_std_floor_m",
            "max_translation_std_m",
            "max_angle_std_rad",
            "max_wheel_std_frac",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be positive, got {v}")
        for name in ("frame_stride", "init_frames", "min_observations", "max_iterations"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")


@dataclass(frozen=True, kw_only=True)
class ExtrinsicResult:
    """The calibrated mount (and wheels), with marginal standard deviations.

    Angles are those of ``robot_R_cam ROBOT_R_CAM_FORWARD^T`` (the deviation from the nominal
    forward camera, in the robot frame) as yaw about z, pitch about y, roll about x.

    Attributes:
        robot_T_cam: (4, 4) estimate.
        translation_m: (3,) ``robot_t_cam`` (forward x, lateral y, height z), metres.
        translation_std_m: (3,) marginal stds in the robot frame, metres.
        ypr_rad: (3,) yaw, pitch, roll, radians.
        ypr_std_rad: (3,) marginal stds, radians.
        wheels: the estimated wheels (None: the wheels were held at the nominal ones).
        wheel_std: (2,) marginal stds of (radius, axle), metres (NaN when not estimated).
        start_pose_xyt: (3,) the estimated first pose.
        rms_px: reprojection RMS of the observations kept (of the 2-D residual's length, so
            about ``sqrt(2) pixel_std_px`` when the model fits), pixels.
        n_frames: pose variables.
        n_observations: observations kept.
        n_rejected: observations dropped by the gate.
        iterations: Levenberg-Marquardt iterations of the last solve.
    """

    robot_T_cam: FloatArray
    translation_m: FloatArray
    translation_std_m: FloatArray
    ypr_rad: FloatArray
    ypr_std_rad: FloatArray
    wheels: WheelParams | None
    wheel_std: FloatArray
    start_pose_xyt: FloatArray
    rms_px: float
    n_frames: int
    n_observations: int
    n_rejected: int
    iterations: int

    def mount(self) -> CameraMount:
        """Return the estimate as the records model it (forward offset and height only)."""
        return CameraMount(
            forward_m=float(self.translation_m[0]), height_m=float(self.translation_m[2])
        )


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True, kw_only=True)
class _Problem:
    t_ns: IntArray  # (F,) frame times
    d_rl: FloatArray  # (F-1, 2) wheel-angle increments between frames, rad
    dt_s: FloatArray  # (F-1,)
    frame: IntArray  # (M,) observation -> frame index
    xyz_m: FloatArray  # (M, 3) its landmark
    uv_px: FloatArray  # (M, 2)


def _wheel_angles(odometry: OdometryStream) -> FloatArray:
    if odometry.kind == "wheel_angles":
        return np.asarray(odometry.values, dtype=np.float64)
    if odometry.kind == "wheel_rates":
        dt = np.diff(odometry.t_ns).astype(np.float64) * 1e-9
        steps = odometry.values[:-1] * dt[:, None]
        return np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    raise DegenerateError(
        f"odometry of kind {odometry.kind!r}: the calibration needs encoder readings "
        "(wheel_angles or wheel_rates)"
    )


def _problem(
    odometry: OdometryStream, features: FeatureStream, landmarks: Landmarks, stride: int
) -> _Problem:
    angles = _wheel_angles(odometry)
    t_odo = odometry.t_ns
    known = np.isin(features.track_id, landmarks.id)
    inside = (features.t_ns >= t_odo[0]) & (features.t_ns <= t_odo[-1])
    keep = known & inside
    times = np.unique(features.t_ns[keep])[::stride]
    keep &= np.isin(features.t_ns, times)
    if times.shape[0] < 2:
        raise DegenerateError(
            f"{times.shape[0]} image frame(s) see a known landmark within the odometry: "
            "the track ids of the features must be the ids of the landmark file"
        )
    tq = (times - t_odo[0]).astype(np.float64)
    to = (t_odo - t_odo[0]).astype(np.float64)
    at = np.stack([np.interp(tq, to, angles[:, 0]), np.interp(tq, to, angles[:, 1])], axis=-1)
    order = np.argsort(landmarks.id)
    sorted_ids = landmarks.id[order]
    lm_idx = order[np.searchsorted(sorted_ids, features.track_id[keep])]
    return _Problem(
        t_ns=times,
        d_rl=np.diff(at, axis=0),
        dt_s=np.diff(times).astype(np.float64) * 1e-9,
        frame=np.searchsorted(times, features.t_ns[keep]).astype(np.int64),
        xyz_m=np.asarray(landmarks.xyz_m[lm_idx], dtype=np.float64),
        uv_px=np.asarray(features.uv_px[keep], dtype=np.float64),
    )


def _increments(
    d_rl: FloatArray, dt_s: FloatArray, wheels: WheelParams, noise: WheelNoise, floor_m: float
) -> tuple[FloatArray, FloatArray]:
    """Pose increments (F-1, 3) and their covariances (F-1, 3, 3) between frames."""
    R, L = wheels.wheel_radius_m, wheels.axle_length_m
    ds = R * (d_rl[:, 0] + d_rl[:, 1]) / 2.0
    dth = R * (d_rl[:, 0] - d_rl[:, 1]) / L
    inc = increment(ds, dth)
    cov = np.empty((d_rl.shape[0], 3, 3))
    for i in range(d_rl.shape[0]):
        c2 = odometry_covariance(wheels, noise, float(d_rl[i, 0]), float(d_rl[i, 1]), dt_s[i])
        J = increment_jacobian(float(ds[i]), float(dth[i]))
        cov[i] = J @ c2 @ J.T + np.diag([floor_m**2, floor_m**2, (floor_m / 10.0) ** 2])
    return inc, cov


def _align_2d(src: FloatArray, dst: FloatArray) -> FloatArray:
    """Return the planar pose ``T`` (3,) minimising ``sum |T(src) - dst|^2`` (Kabsch)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    c = float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    s = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    th = math.atan2(s, c)
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    t = md - R @ ms
    return np.array([t[0], t[1], th])


def start_pose(
    camera: PinholeCamera,
    mount: CameraMount,
    rel_xyt: FloatArray,
    frame: IntArray,
    xyz_m: FloatArray,
    uv_px: FloatArray,
    params: ExtrinsicParams,
) -> FloatArray:
    """Find the first pose from the first frames' observations of known landmarks.

    Each observation is inverted with eq. (4) for its landmark's known height (nominal mount),
    moved into the first frame's robot frame by dead reckoning (``rel_xyt``: (F, 3) first-frame
    poses of the frames) and the points are aligned to the landmarks in the plane, twice
    (the second time without the points farther than three median residuals).

    Returns:
        (3,) ``world_T_robot`` of the first frame.

    Raises:
        DegenerateError: fewer than three usable observations.
    """
    use = (frame < params.init_frames) & (
        np.abs(uv_px[:, 1] - camera.cy_px) >= params.min_init_row_px
    )
    h = xyz_m[use, 2] - mount.height_m
    cam_p = back_project_known_height(camera, uv_px[use], h)
    ok = np.all(np.isfinite(cam_p), axis=-1) & (cam_p[:, 2] <= camera.max_depth_m)
    if int(ok.sum()) < 3:
        raise DegenerateError(
            f"{int(ok.sum())} usable observations of known landmarks in the first "
            f"{params.init_frames} frames: cannot place the start (need 3, off the horizon)"
        )
    robot_xy = camera_to_robot(mount, cam_p[ok])[:, :2]
    src = transform_points(rel_xyt[frame[use][ok]], robot_xy)
    dst = xyz_m[use][ok, :2]
    T = _align_2d(src, dst)
    res = np.linalg.norm(transform_points(T, src) - dst, axis=-1)
    good = res <= 3.0 * max(float(np.median(res)), 1e-3)
    if int(good.sum()) >= 3:
        T = _align_2d(src[good], dst[good])
    return T


# --------------------------------------------------------------------------- factors


def _wheel_factor(
    k0: int, k1: int, d_rl: FloatArray, noise_model: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """Odometry factor over (Pose2, Pose2, Point2 (R, L)), central differences on the manifold."""
    dr, dl = float(d_rl[0]), float(d_rl[1])

    def err(a: gtsam.Pose2, b: gtsam.Pose2, w: FloatArray) -> FloatArray:
        R, L = float(w[0]), float(w[1])
        p = increment(R * (dr + dl) / 2.0, R * (dr - dl) / L)
        meas = gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))
        return np.asarray(gtsam.Pose2.Logmap(meas.between(a.between(b))), dtype=np.float64)

    def fn(
        this: gtsam.CustomFactor, values: gtsam.Values, H: list[FloatArray] | None
    ) -> FloatArray:
        keys = this.keys()
        a = values.atPose2(keys[0])
        b = values.atPose2(keys[1])
        w = np.asarray(values.atPoint2(keys[2]), dtype=np.float64)
        e = err(a, b, w)
        if H is not None:
            eps = 1e-6
            Ha = np.empty((3, 3))
            Hb = np.empty((3, 3))
            Hw = np.empty((3, 2))
            for j in range(3):
                d = np.zeros(3)
                d[j] = eps
                Ha[:, j] = (err(a.retract(d), b, w) - err(a.retract(-d), b, w)) / (2 * eps)
                Hb[:, j] = (err(a, b.retract(d), w) - err(a, b.retract(-d), w)) / (2 * eps)
            for j in range(2):
                d2 = np.zeros(2)
                d2[j] = eps
                Hw[:, j] = (err(a, b, w + d2) - err(a, b, w - d2)) / (2 * eps)
            H[0] = Ha
            H[1] = Hb
            H[2] = Hw
        return e

    return gtsam.CustomFactor(noise_model, [_pose_key(k0), _pose_key(k1), WHEELS_KEY], fn)


@dataclass(kw_only=True)
class _Graph:
    graph: gtsam.NonlinearFactorGraph
    projections: list[gtsam.PlanarProjectionFactor3]  # one per row of ``rows``
    rows: IntArray


def _build(
    prob: _Problem,
    rows: IntArray,
    camera: PinholeCamera,
    mount0: gtsam.Pose3,
    wheels: WheelParams,
    estimate_wheels: bool,
    params: ExtrinsicParams,
) -> _Graph:
    g = gtsam.NonlinearFactorGraph()
    K = gtsam.Cal3DS2(camera.fx_px, camera.fy_px, 0.0, camera.cx_px, camera.cy_px, 0.0, 0.0)
    g.add(gtsam.PriorFactorCal3DS2(CALIB_KEY, K, gtsam.noiseModel.Isotropic.Sigma(9, 1e-6)))
    rs, ts = params.mount_prior_rot_std_rad, params.mount_prior_trans_std_m
    g.add(
        gtsam.PriorFactorPose3(
            MOUNT_KEY, mount0, gtsam.noiseModel.Diagonal.Sigmas(np.array([rs] * 3 + [ts] * 3))
        )
    )
    _inc, cov = _increments(
        prob.d_rl, prob.dt_s, wheels, params.wheel_noise, params.lateral_std_floor_m
    )
    if estimate_wheels:
        w0 = np.array([wheels.wheel_radius_m, wheels.axle_length_m])
        g.add(
            gtsam.PriorFactorPoint2(
                WHEELS_KEY, w0, gtsam.noiseModel.Diagonal.Sigmas(params.wheel_prior_std_frac * w0)
            )
        )
        for i in range(prob.d_rl.shape[0]):
            g.add(
                _wheel_factor(i, i + 1, prob.d_rl[i], gtsam.noiseModel.Gaussian.Covariance(cov[i]))
            )
    else:
        for i in range(prob.d_rl.shape[0]):
            g.add(
                gtsam.BetweenFactorPose2(
                    _pose_key(i),
                    _pose_key(i + 1),
                    gtsam.Pose2(*_inc[i]),
                    gtsam.noiseModel.Gaussian.Covariance(cov[i]),
                )
            )
    pix = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(params.huber_k),
        gtsam.noiseModel.Isotropic.Sigma(2, params.pixel_std_px),
    )
    factors: list[gtsam.PlanarProjectionFactor3] = []
    for r in rows:
        f = gtsam.PlanarProjectionFactor3(
            _pose_key(int(prob.frame[r])), MOUNT_KEY, CALIB_KEY, prob.xyz_m[r], prob.uv_px[r], pix
        )
        factors.append(f)
        g.add(f)
    return _Graph(graph=g, projections=factors, rows=rows)


def _depths(values: gtsam.Values, prob: _Problem, n_frames: int) -> FloatArray:
    """Depth of every observation's landmark in its camera at ``values``, (M,) metres."""
    bTc = values.atPose3(MOUNT_KEY)
    out = np.empty(prob.frame.shape[0])
    poses = [values.atPose2(_pose_key(k)) for k in range(n_frames)]
    for r in range(prob.frame.shape[0]):
        p = poses[int(prob.frame[r])]
        wTc = gtsam.Pose3(gtsam.Rot3.Yaw(p.theta()), np.array([p.x(), p.y(), 0.0])).compose(bTc)
        out[r] = wTc.transformTo(prob.xyz_m[r])[2]
    return out


def _solve(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, iters: int
) -> tuple[gtsam.Values, int]:
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(iters)
    lm.setRelativeErrorTol(1e-10)
    lm.setAbsoluteErrorTol(1e-10)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm)
    try:
        result = opt.optimize()
    except RuntimeError as exc:
        raise DegenerateError(f"the calibration graph could not be solved: {exc}") from None
    return result, int(opt.iterations())


def _residuals(g: _Graph, values: gtsam.Values) -> FloatArray:
    return np.array(
        [np.linalg.norm(f.unwhitenedError(values)) for f in g.projections], dtype=np.float64
    )


def calibrate_extrinsic(
    *,
    camera: PinholeCamera,
    mount: CameraMount,
    wheels: WheelParams,
    odometry: OdometryStream,
    features: FeatureStream,
    landmarks: Landmarks,
    estimate_wheels: bool = False,
    params: ExtrinsicParams | None = None,
) -> ExtrinsicResult:
    """Estimate ``robot_T_cam`` (and the wheels) from a drive past known landmarks.

    See the module docstring for the graph, the association and what the drive must contain.

    Args:
        camera: intrinsics (calibrated beforehand, held fixed).
        mount: nominal mount: the starting point, and the centre of the weak prior.
        wheels: nominal wheels (held fixed unless ``estimate_wheels``).
        odometry: encoder readings (``wheel_angles`` or ``wheel_rates``).
        features: tracks; those whose id is a landmark id are observations of it.
        landmarks: the known (surveyed) landmarks, world frame.
        estimate_wheels: also estimate the wheel radius and the axle length.
        params: tunables.

    Returns:
        The estimate with its marginal standard deviations.

    Raises:
        DegenerateError: too few observations, no start, or an unsolvable graph.
    """
    p = params if params is not None else ExtrinsicParams()
    prob = _problem(odometry, features, landmarks, p.frame_stride)
    n_frames = int(prob.t_ns.shape[0])
    inc, _cov = _increments(prob.d_rl, prob.dt_s, wheels, p.wheel_noise, p.lateral_std_floor_m)
    rel = np.zeros((n_frames, 3))
    for i in range(n_frames - 1):
        rel[i + 1] = compose(rel[i], inc[i])
    start = start_pose(camera, mount, rel, prob.frame, prob.xyz_m, prob.uv_px, p)
    init_xyt = compose(np.broadcast_to(start, rel.shape), rel)

    mount0 = gtsam.Pose3(mount.robot_T_cam())
    values = gtsam.Values()
    for k in range(n_frames):
        values.insert(_pose_key(k), gtsam.Pose2(*init_xyt[k]))
    values.insert(MOUNT_KEY, mount0)
    values.insert(
        CALIB_KEY,
        gtsam.Cal3DS2(camera.fx_px, camera.fy_px, 0.0, camera.cx_px, camera.cy_px, 0.0, 0.0),
    )
    if estimate_wheels:
        values.insert(WHEELS_KEY, np.array([wheels.wheel_radius_m, wheels.axle_length_m]))

    rows = np.flatnonzero(_depths(values, prob, n_frames) >= camera.min_depth_m)
    if rows.shape[0] < p.min_observations:
        raise DegenerateError(
            f"{rows.shape[0]} observations of known landmarks in front of the camera "
            f"(need {p.min_observations})"
        )
    g = _build(prob, rows, camera, mount0, wheels, estimate_wheels, p)
    values, _it = _solve(g.graph, values, p.max_iterations)
    res = _residuals(g, values)
    inlier = res <= p.outlier_gate_px
    kept = rows[inlier]
    depth = _depths(values, prob, n_frames)
    kept = kept[depth[kept] >= camera.min_depth_m]
    if kept.shape[0] < p.min_observations:
        raise DegenerateError(
            f"{kept.shape[0]} observations within {p.outlier_gate_px} px after the first solve "
            f"(need {p.min_observations}): wrong landmark file, ids or camera?"
        )
    g = _build(prob, kept, camera, mount0, wheels, estimate_wheels, p)
    values, iterations = _solve(g.graph, values, p.max_iterations)
    res = _residuals(g, values)

    try:
        marg = gtsam.Marginals(g.graph, values)
        cov_o = np.asarray(marg.marginalCovariance(MOUNT_KEY))
        cov_w = np.asarray(marg.marginalCovariance(WHEELS_KEY)) if estimate_wheels else None
    except RuntimeError as exc:
        raise DegenerateError(f"the calibration is not determined by this drive: {exc}") from None

    bTc = values.atPose3(MOUNT_KEY)
    R = np.asarray(bTc.rotation().matrix())
    # right perturbation T Exp([w, v]): robot-frame rotation R w, translation R v
    B = np.zeros((6, 6))
    B[:3, :3] = R
    B[3:, 3:] = R
    cov_r = B @ cov_o @ B.T
    dev = gtsam.Rot3(R @ ROBOT_R_CAM_FORWARD.T)
    ypr = np.asarray(dev.ypr(), dtype=np.float64)
    std_rot = np.sqrt(np.diag(cov_r)[:3])  # about robot x, y, z
    est_wheels: WheelParams | None = None
    wheel_std = np.full(2, np.nan)
    if estimate_wheels and cov_w is not None:
        w = np.asarray(values.atPoint2(WHEELS_KEY), dtype=np.float64)
        est_wheels = WheelParams(
            wheel_radius_m=float(w[0]),
            axle_length_m=float(w[1]),
            ticks_per_rev=wheels.ticks_per_rev,
        )
        wheel_std = np.sqrt(np.diag(cov_w))
    p0 = values.atPose2(_pose_key(0))
    return ExtrinsicResult(
        robot_T_cam=np.asarray(bTc.matrix(), dtype=np.float64),
        translation_m=np.asarray(bTc.translation(), dtype=np.float64),
        translation_std_m=np.sqrt(np.diag(cov_r)[3:]),
        ypr_rad=ypr,
        ypr_std_rad=np.array([std_rot[2], std_rot[1], std_rot[0]]),
        wheels=est_wheels,
        wheel_std=wheel_std,
        start_pose_xyt=np.array([p0.x(), p0.y(), p0.theta()]),
        rms_px=float(np.sqrt(np.mean(res**2))),
        n_frames=n_frames,
        n_observations=int(kept.shape[0]),
        n_rejected=int(rows.shape[0] - kept.shape[0]),
        iterations=iterations,
    )


def check_identifiable(result: ExtrinsicResult, params: ExtrinsicParams) -> list[str]:
    """Name the estimated parameters whose marginal std exceeds the limits of ``params``.

    Returns:
        One short phrase per unidentified parameter (empty: all determined), e.g.
        ``"forward_m (std 0.031 m > 0.005 m: the drive needs turns)"``.
    """
    out: list[str] = []
    hints = ("the drive needs turns", "the drive needs turns", "landmarks at several heights")
    for name, s, hint in zip(
        ("forward_m", "lateral_m", "height_m"), result.translation_std_m, hints, strict=True
    ):
        if not s <= params.max_translation_std_m:
            out.append(f"{name} (std {s:.3g} m > {params.max_translation_std_m:g} m: {hint})")
    lim = params.max_angle_std_rad
    for name, s in zip(("yaw", "pitch", "roll"), result.ypr_std_rad, strict=True):
        if not s <= lim:
            out.append(
                f"{name} (std {math.degrees(s):.3g} deg > {math.degrees(lim):.3g} deg: "
                "landmarks at several heights and depths)"
            )
    if result.wheels is not None:
        w = result.wheels
        frac = params.max_wheel_std_frac
        for name, s, v, hint in (
            ("wheel_radius_m", result.wheel_std[0], w.wheel_radius_m, "a longer drive"),
            ("axle_length_m", result.wheel_std[1], w.axle_length_m, "the drive needs turns"),
        ):
            if not s <= frac * v:
                out.append(f"{name} (std {s:.3g} m > {frac:.1%} of {v:.4g} m: {hint})")
    return out
