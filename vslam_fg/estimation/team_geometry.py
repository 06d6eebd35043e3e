"""The measurement model and geometry of the team smoother (``estimation/team.py``).

This module owns the range-bearing factor of a sensor with a constant offset, estimated with
the team (:func:`range_bearing_bias_error`, its residual and Jacobians, and
:func:`range_bearing_bias_factor`, the GTSAM ``CustomFactor``), the factor of a sensor whose
range error grows with the bearing (:func:`range_model_error`, :func:`range_model_factor`;
:class:`~vslam_fg.estimation.team_types.RangeModelParams`), and the plane geometry the
unknown-start alignment uses: a pose interpolated between keyframes (:func:`interp_pose`) and
the point a sighting lands on (:func:`sighting_end_point`); and the gate of a sighting
against the current estimate (:func:`sighting_residual`, :func:`sighting_gate_d2`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np

from vslam_fg.estimation.graph_types import RangeBearingFactory
from vslam_fg.estimation.team_types import FloatArray, IntArray, TeamParams
from vslam_fg.geometry.se2 import wrap_angle


def range_bearing_bias_error(
    pose_xyt: FloatArray, point_xy: FloatArray, bias: FloatArray, bearing_rad: float, range_m: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Residual of a range-bearing measurement by a sensor with a constant offset, and Jacobians.

    The predicted measurement is ``(bearing(x, l) + bias[0], range(x, l) + bias[1])`` with
    ``d = R(theta)^T (l - t)`` the landmark in the robot frame; the residual is the
    prediction minus the measurement (bearing wrapped).

    Args:
        pose_xyt: (3,) ``world_T_robot``.
        point_xy: (2,) landmark, world frame.
        bias: (2,) bearing offset (rad) and range offset (m) of the robot's sensor.
        bearing_rad: measured bearing.
        range_m: measured range.

    Returns:
        The (2,) residual and its Jacobians: (2, 3) in the Pose2 tangent (body-frame
        ``(vx, vy, omega)``, gtsam's convention), (2, 2) in the point, (2, 2) in the bias.
    """
    c, s = math.cos(float(pose_xyt[2])), math.sin(float(pose_xyt[2]))
    wx, wy = float(point_xy[0] - pose_xyt[0]), float(point_xy[1] - pose_xyt[1])
    dx, dy = c * wx + s * wy, -s * wx + c * wy
    r2 = dx * dx + dy * dy
    r = math.sqrt(r2)
    e = np.array(
        [
            float(wrap_angle(math.atan2(dy, dx) + float(bias[0]) - bearing_rad)),
            r + float(bias[1]) - range_m,
        ]
    )
    h_pose = np.array([[dy / r2, -dx / r2, -1.0], [-dx / r, -dy / r, 0.0]])
    rt = np.array([[c, s], [-s, c]])  # R^T
    h_point = np.array([[-dy / r2, dx / r2], [dx / r, dy / r]]) @ rt
    return e, h_pose, h_point, np.eye(2)


#: ``(pose_xyt, point_xy, calibration) -> (error, d/dpose, d/dpoint, d/dcalibration)``
CalibratedError = Callable[
    [FloatArray, FloatArray, FloatArray], tuple[FloatArray, FloatArray, FloatArray, FloatArray]
]


def _calibrated_factor(
    keys: list[int], noise: gtsam.noiseModel.Base, error_of: CalibratedError
) -> gtsam.CustomFactor:
    """A ``CustomFactor`` on (Pose2, Point2, calibration Vector) from an error with Jacobians."""

    def error(
        this: gtsam.CustomFactor, values: gtsam.Values, jac: list[FloatArray] | None
    ) -> FloatArray:
        k = this.keys()
        pose = values.atPose2(k[0])
        e, hp, hl, hc = error_of(
            np.array([pose.x(), pose.y(), pose.theta()]),
            np.asarray(values.atPoint2(k[1]), np.float64),
            np.asarray(values.atVector(k[2]), np.float64),
        )
        if jac is not None:
            jac[0], jac[1], jac[2] = hp, hl, hc
        return e

    return gtsam.CustomFactor(noise, keys, error)


def range_bearing_bias_factor(
    pose_key: int,
    point_key: int,
    bias_key: int,
    bearing_rad: float,
    range_m: float,
    noise: gtsam.noiseModel.Base,
) -> gtsam.CustomFactor:
    """Return a range-bearing factor on (Pose2, Point2, robot calibration Vector2).

    See :func:`range_bearing_bias_error`. A Python ``CustomFactor``: about 100x slower to
    linearise than a native factor, which only the final smoothing of a long run feels.
    """
    b, r = float(bearing_rad), float(range_m)
    return _calibrated_factor(
        [pose_key, point_key, bias_key],
        noise,
        lambda x, lm, c: range_bearing_bias_error(x, lm, c, b, r),
    )


def range_model_error(
    pose_xyt: FloatArray,
    point_xy: FloatArray,
    calib: FloatArray,
    bearing_rad: float,
    range_m: float,
    ref_bearing_rad: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Residual of a range-bearing measurement whose range error depends on the bearing.

    The predicted measurement of landmark ``l`` from pose ``x`` is

    ``(bearing(x, l) + c0, range(x, l) * (1 + c1 + c2 * (b^2 - b_ref^2)))``

    with ``c = calib`` the robot's calibration (bearing offset rad, range scale offset,
    quadratic coefficient per rad^2), ``b = bearing_rad`` the *measured* bearing (a known
    regressor of the factor, so the model term adds no pose Jacobian) and
    ``b_ref = ref_bearing_rad`` the bearing at which the range scale is ``1 + c1``. The
    residual is the prediction minus the measurement (bearing wrapped).

    Args:
        pose_xyt: (3,) ``world_T_robot``.
        point_xy: (2,) landmark, world frame.
        calib: (3,) the robot's calibration ``(c0, c1, c2)``.
        bearing_rad: measured bearing, radians.
        range_m: measured range, metres.
        ref_bearing_rad: the model's reference bearing, radians.

    Returns:
        The (2,) residual and its Jacobians: (2, 3) in the Pose2 tangent (body-frame
        ``(vx, vy, omega)``, gtsam's convention), (2, 2) in the point, (2, 3) in ``calib``.
    """
    c, s = math.cos(float(pose_xyt[2])), math.sin(float(pose_xyt[2]))
    wx, wy = float(point_xy[0] - pose_xyt[0]), float(point_xy[1] - pose_xyt[1])
    dx, dy = c * wx + s * wy, -s * wx + c * wy
    r2 = dx * dx + dy * dy
    r = math.sqrt(r2)
    q = bearing_rad * bearing_rad - ref_bearing_rad * ref_bearing_rad
    f = 1.0 + float(calib[1]) + float(calib[2]) * q
    e = np.array(
        [
            float(wrap_angle(math.atan2(dy, dx) + float(calib[0]) - bearing_rad)),
            r * f - range_m,
        ]
    )
    h_pose = np.array([[dy / r2, -dx / r2, -1.0], [-f * dx / r, -f * dy / r, 0.0]])
    rt = np.array([[c, s], [-s, c]])  # R^T
    h_point = np.array([[-dy / r2, dx / r2], [f * dx / r, f * dy / r]]) @ rt
    h_calib = np.array([[1.0, 0.0, 0.0], [0.0, r, r * q]])
    return e, h_pose, h_point, h_calib


def range_model_factor(
    pose_key: int,
    point_key: int,
    calib_key: int,
    bearing_rad: float,
    range_m: float,
    ref_bearing_rad: float,
    noise: gtsam.noiseModel.Base,
) -> gtsam.CustomFactor:
    """Return a range-bearing factor on (Pose2, Point2, robot range model Vector3).

    See :func:`range_model_error`. A Python ``CustomFactor`` (about 100x slower to
    linearise than a native factor): a five-robot MR.CLAM team takes about 1.5x longer.
    """
    b, r, ref = float(bearing_rad), float(range_m), float(ref_bearing_rad)
    return _calibrated_factor(
        [pose_key, point_key, calib_key],
        noise,
        lambda x, lm, c: range_model_error(x, lm, c, b, r, ref),
    )


@dataclass(frozen=True)
class SensorCalibration:
    """A robot's sensor-calibration variable in a team graph: its prior and its factors.

    Attributes:
        key: the calibration variable's key.
        prior: its prior factor.
        initial: its initial value.
        factory: builds the robot's range-bearing factors through it.
    """

    key: int
    prior: gtsam.NonlinearFactor
    initial: FloatArray
    factory: RangeBearingFactory


def sensor_calibration(params: TeamParams, key: int) -> SensorCalibration | None:
    """Return the calibration variable ``params`` asks for at ``key``, or None.

    ``params.range_model.enabled``: (3,) bearing offset, range scale, quadratic coefficient
    (:func:`range_model_factor`); ``params.calibrate_sensors``: (2,) bearing and range offsets
    (:func:`range_bearing_bias_factor`); neither: None (plain range-bearing factors).
    """
    rm = params.range_model
    if rm.enabled:
        ref = float(rm.ref_bearing_rad)
        return SensorCalibration(
            key=key,
            prior=gtsam.PriorFactorVector(
                key, np.zeros(3), gtsam.noiseModel.Diagonal.Sigmas(rm.prior_sigmas())
            ),
            initial=np.zeros(3),
            factory=lambda xk, lk, b, r, noise: range_model_factor(xk, lk, key, b, r, ref, noise),
        )
    if params.calibrate_sensors:
        sig = np.array([params.calibration_prior_std_rad, params.calibration_prior_std_m])
        return SensorCalibration(
            key=key,
            prior=gtsam.PriorFactorVector(key, np.zeros(2), gtsam.noiseModel.Diagonal.Sigmas(sig)),
            initial=np.zeros(2),
            factory=lambda xk, lk, b, r, noise: range_bearing_bias_factor(xk, lk, key, b, r, noise),
        )
    return None


def interp_pose(t_kf: IntArray, poses: FloatArray, t_ns: int) -> FloatArray:
    """Interpolate keyframe poses (K, 3) at ``t_ns`` (linear in x, y; shortest arc in theta)."""
    if t_kf.shape[0] == 1 or t_ns <= t_kf[0]:
        return np.array(poses[0], dtype=np.float64)
    if t_ns >= t_kf[-1]:
        return np.array(poses[-1], dtype=np.float64)
    i = int(np.searchsorted(t_kf, t_ns))
    a, b = poses[i - 1], poses[i]
    f = (t_ns - int(t_kf[i - 1])) / max(1, int(t_kf[i]) - int(t_kf[i - 1]))
    th = float(a[2]) + f * float(wrap_angle(float(b[2]) - float(a[2])))
    return np.array([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), wrap_angle(th)])


def sighting_end_point(pose_xyt: FloatArray, range_m: float, bearing_rad: float) -> FloatArray:
    """Return the (2,) point at ``range_m`` and ``bearing_rad`` from a pose."""
    a = float(pose_xyt[2]) + bearing_rad
    return np.array([pose_xyt[0] + range_m * math.cos(a), pose_xyt[1] + range_m * math.sin(a)])


__all__ = [
    "interp_pose",
    "range_bearing_bias_error",
    "range_bearing_bias_factor",
    "range_model_error",
    "range_model_factor",
    "sighting_end_point",
]


def sighting_residual(
    a_xyt: FloatArray, c_xyt: FloatArray, bearing_rad: float, range_m: float
) -> FloatArray:
    """Return ``(bearing, range)`` measured minus predicted for robot ``a`` seeing robot ``c``.

    The bearing difference is wrapped to ``(-pi, pi]``; units rad and metres.
    """
    dx, dy = float(c_xyt[0] - a_xyt[0]), float(c_xyt[1] - a_xyt[1])
    brg = math.atan2(dy, dx) - float(a_xyt[2])
    return np.array(
        [float(wrap_angle(bearing_rad - brg)), range_m - math.hypot(dx, dy)], np.float64
    )


def sighting_gate_d2(
    a: gtsam.Pose2,
    c: gtsam.Pose2,
    cov_a: FloatArray,
    cov_c: FloatArray,
    bearing_rad: float,
    range_m: float,
    meas_cov: FloatArray,
) -> float:
    """Mahalanobis distance squared of a sighting against the current estimate (2 dof).

    The innovation ``e = z - h(a, c)`` of robot ``a`` seeing robot ``c`` at
    ``(bearing_rad, range_m)``, against ``S = Ha Pa Ha^T + Hc Pc Hc^T + R``: ``Pa``, ``Pc``
    are the poses' marginal covariances in their body frames (GTSAM's, the tangent of
    ``Pose2.retract``), ``R`` is ``meas_cov`` (bearing, range). The cross-covariance of the
    two poses is left out (the two marginals are what iSAM2 gives cheaply), so ``S`` is an
    approximation; the Jacobians are central differences on the retraction.
    """
    xa = np.array([a.x(), a.y(), a.theta()])
    xc = np.array([c.x(), c.y(), c.theta()])
    e = sighting_residual(xa, xc, bearing_rad, range_m)

    def jac(pose: gtsam.Pose2, other: FloatArray, first: bool) -> FloatArray:
        h = 1e-6
        out = np.zeros((2, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = h
            p, m = pose.retract(d), pose.retract(-d)
            xp = np.array([p.x(), p.y(), p.theta()])
            xm = np.array([m.x(), m.y(), m.theta()])
            if first:
                rp = sighting_residual(xp, other, bearing_rad, range_m)
                rm = sighting_residual(xm, other, bearing_rad, range_m)
            else:
                rp = sighting_residual(other, xp, bearing_rad, range_m)
                rm = sighting_residual(other, xm, bearing_rad, range_m)
            diff = rp - rm
            diff[0] = float(wrap_angle(diff[0]))
            out[:, k] = -diff / (2 * h)  # d h / d delta (the residual is z - h)
        return out

    ha, hc = jac(a, xc, True), jac(c, xa, False)
    s = ha @ cov_a @ ha.T + hc @ cov_c @ hc.T + meas_cov
    return float(e @ np.linalg.solve(s, e))
