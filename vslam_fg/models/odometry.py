"""Turn odometry streams into body-frame increments with covariance.

Every estimator consumes :class:`OdometryStep` records, so the motion model and its noise
are written once, here, for the EKFs and the smoother alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vslam_fg.errors import ConfigError
from vslam_fg.models.noise import WheelNoise
from vslam_fg.models.unicycle import WheelParams, odometry_covariance

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, kw_only=True)
class VelocityNoise:
    """Noise of velocity odometry (commanded or measured v, omega), as standard deviations.

    The velocity errors are modelled as white noise of power spectral density
    ``q_v = ((v_std_frac * v)^2 + v_std_mps^2) * tau`` (and likewise for omega), with
    ``tau = max(correlation_time_s, dt)``: over one sample of length ``dt`` the arc gets the
    variance ``q_v * dt``. With ``correlation_time_s = 0`` the stds apply independently per
    sample (the error of an arc of n samples then shrinks as ``1/sqrt(n)``, which is far too
    optimistic for commanded velocities whose error is slowly varying); with
    ``correlation_time_s = T`` the stated stds are those of the mean velocity over ``T``
    seconds, whatever the sample rate.

    A known systematic scale error of the commands (a *calibration*: the ground travel is
    ``(1 + v_bias_frac)`` times the commanded one) is removed from the means by
    :func:`steps_from_velocity`; the stds apply to the corrected velocities.

    Attributes:
        v_std_frac: relative error of the forward speed.
        v_std_mps: absolute error of the forward speed, m/s.
        w_std_frac: relative error of the yaw rate.
        w_std_radps: absolute error of the yaw rate, rad/s.
        correlation_time_s: time over which the stds above hold (0: per sample), seconds.
        v_bias_frac: calibrated relative scale error of the forward speed (true =
            ``(1 + v_bias_frac) * v``), in (-0.5, 0.5).
        w_bias_frac: the same for the yaw rate.
    """

    v_std_frac: float = 0.1
    v_std_mps: float = 0.01
    w_std_frac: float = 0.1
    w_std_radps: float = 0.02
    correlation_time_s: float = 0.0
    v_bias_frac: float = 0.0
    w_bias_frac: float = 0.0

    def __post_init__(self) -> None:
        for name in ("v_std_frac", "v_std_mps", "w_std_frac", "w_std_radps"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val >= 0):
                raise ConfigError(f"{name} must be a finite standard deviation >= 0, got {val}")
        tau = self.correlation_time_s
        if not (math.isfinite(tau) and tau >= 0):
            raise ConfigError(f"correlation_time_s must be finite and >= 0, got {tau}")
        for name in ("v_bias_frac", "w_bias_frac"):
            val = getattr(self, name)
            if not (math.isfinite(val) and abs(val) < 0.5):
                raise ConfigError(f"{name} must be in (-0.5, 0.5), got {val}")


@dataclass(frozen=True, kw_only=True)
class OdometrySteps:
    """Body-frame increments between consecutive odometry times.

    Attributes:
        t0_ns: (N,) start of each step.
        t1_ns: (N,) end of each step.
        ds_m: (N,) arc length.
        dtheta_rad: (N,) heading change.
        cov: (N, 2, 2) covariance of (ds, dtheta).
    """

    t0_ns: IntArray
    t1_ns: IntArray
    ds_m: FloatArray
    dtheta_rad: FloatArray
    cov: FloatArray

    def __len__(self) -> int:
        return int(self.t1_ns.shape[0])


def steps_from_wheel_angles(
    t_ns: IntArray, angles_rl: FloatArray, params: WheelParams, noise: WheelNoise
) -> OdometrySteps:
    """Difference accumulated wheel angles (rad) into increments (eq. u1, u2 times dt).

    One step (two samples, a simulated robot's tick) takes a float path with the same
    formulas, in the same order.
    """
    if t_ns.shape[0] == 2 and angles_rl.shape == (2, 2):
        (r0, l0), (r1, l1) = angles_rl.tolist()
        dr, dl = r1 - r0, l1 - l0
        dt1 = float(int(t_ns[1]) - int(t_ns[0])) * 1e-9
        R, L = params.wheel_radius_m, params.axle_length_m
        return OdometrySteps(
            t0_ns=t_ns[:-1],
            t1_ns=t_ns[1:],
            ds_m=np.array([R * (dr + dl) / 2.0]),
            dtheta_rad=np.array([R * (dr - dl) / L]),
            cov=odometry_covariance(params, noise, dr, dl, dt1)[None],
        )
    d = np.diff(angles_rl, axis=0)
    dt = np.diff(t_ns).astype(np.float64) * 1e-9
    R, L = params.wheel_radius_m, params.axle_length_m
    ds = R * (d[:, 0] + d[:, 1]) / 2.0
    dth = R * (d[:, 0] - d[:, 1]) / L
    cov = (
        np.stack(
            [
                odometry_covariance(params, noise, float(d[i, 0]), float(d[i, 1]), float(dt[i]))
                for i in range(d.shape[0])
            ]
        )
        if d.shape[0]
        else np.zeros((0, 2, 2))
    )
    return OdometrySteps(t0_ns=t_ns[:-1], t1_ns=t_ns[1:], ds_m=ds, dtheta_rad=dth, cov=cov)


def steps_from_wheel_rates(
    t_ns: IntArray, rates_rl: FloatArray, params: WheelParams, noise: WheelNoise
) -> OdometrySteps:
    """Integrate wheel rates (rad/s, zero-order hold) into increments."""
    dt = np.diff(t_ns).astype(np.float64) * 1e-9
    angles = np.concatenate([np.zeros((1, 2)), np.cumsum(rates_rl[:-1] * dt[:, None], axis=0)])
    return steps_from_wheel_angles(t_ns, angles, params, noise)


def steps_from_velocity(t_ns: IntArray, v_w: FloatArray, noise: VelocityNoise) -> OdometrySteps:
    """Integrate (v, omega) samples (zero-order hold) into increments with covariance.

    ``ds = (1 + v_bias_frac) v dt``, ``dtheta = (1 + w_bias_frac) omega dt``, and
    ``var(ds) = ((v_std_frac v')^2 + v_std_mps^2) max(tau, dt) dt`` with ``v'`` the corrected
    speed and ``tau = correlation_time_s`` (likewise for ``dtheta``; see :class:`VelocityNoise`).

    Args:
        t_ns: (N,) sample times, integer nanoseconds.
        v_w: (N, 2) forward speed (m/s) and yaw rate (rad/s), held until the next sample.
        noise: the noise model (and calibrated scale).

    Returns:
        N - 1 increments.
    """
    dt = np.diff(t_ns).astype(np.float64) * 1e-9
    v = (1.0 + noise.v_bias_frac) * v_w[:-1, 0]
    w = (1.0 + noise.w_bias_frac) * v_w[:-1, 1]
    ds = v * dt
    dth = w * dt
    span = np.maximum(noise.correlation_time_s, dt) * dt
    var_s = ((noise.v_std_frac * v) ** 2 + noise.v_std_mps**2) * span
    var_t = ((noise.w_std_frac * w) ** 2 + noise.w_std_radps**2) * span
    cov = np.zeros((dt.shape[0], 2, 2))
    cov[:, 0, 0] = var_s
    cov[:, 1, 1] = var_t
    return OdometrySteps(t0_ns=t_ns[:-1], t1_ns=t_ns[1:], ds_m=ds, dtheta_rad=dth, cov=cov)
