"""The simulated robot: a true pose moved by slipping wheels, read by quantised encoders.

:class:`SimRobot` is the one place where simulated time and motion advance. The offline
simulator (:func:`vslam_fg.sim.simulator.drive`), the closed-loop navigation source
(:class:`vslam_fg.pipeline.sources.SimSource`) and the Koala emulator all step it, so they share
one motion model. One step of ``dt = 1 / odometry_rate_hz``:

1. the commanded ``(v, w)`` becomes wheel rates through ``unicycle_to_wheels``; the
   encoders read that commanded rotation (``dphi = w_wheel dt``);
2. the ground moves with the slipped increments of
   :func:`vslam_fg.models.unicycle.slip_wheel_increments`, integrated exactly as one arc
   (:func:`vslam_fg.models.unicycle.integrate`);
3. the accumulated encoder angles are quantised to whole ticks
   (:func:`vslam_fg.models.unicycle.quantise`), as a counter reads them.

:func:`encoder_step` is the same step as a pure function of scalars, written with
:mod:`math` (it runs once per tick, where numpy's per-call overhead would dominate); a test
checks it against the batched model functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vslam_fg.geometry.se2 import wrap_angle
from vslam_fg.models.noise import WheelNoise
from vslam_fg.models.unicycle import WheelParams

FloatArray = NDArray[np.float64]


def encoder_step(
    rng: np.random.Generator,
    wheels: WheelParams,
    noise: WheelNoise,
    pose_xyt: ArrayLike,
    v_mps: float,
    w_radps: float,
    dt_s: float,
) -> tuple[FloatArray, tuple[float, float], tuple[float, float]]:
    """Advance the true pose by one encoder period under wheel slip.

    Args:
        rng: random source of the slip (two draws of size 2 per step, as
            :func:`vslam_fg.models.unicycle.slip_wheel_increments`).
        wheels: wheel geometry.
        noise: slip model.
        pose_xyt: (3,) true ``world_T_robot`` at the start of the step.
        v_mps: commanded forward speed (held over the step).
        w_radps: commanded yaw rate (held over the step).
        dt_s: step length, seconds.

    Returns:
        (pose_next (3,), (dphi_r, dphi_l) encoder increments in rad, (u1, u2) ground
        speed m/s and yaw rate rad/s over the step).
    """
    R, L = wheels.wheel_radius_m, wheels.axle_length_m
    dphi_r = (v_mps + w_radps * L / 2.0) / R * dt_s
    dphi_l = (v_mps - w_radps * L / 2.0) / R * dt_s
    scale_r = scale_l = 1.0 + noise.scale_bias_frac
    if noise.slip_std_frac:
        e = rng.normal(0.0, noise.slip_std_frac, size=2)
        scale_r += float(e[0])
        scale_l += float(e[1])
    gr, gl = scale_r * dphi_r, scale_l * dphi_l
    n_std = noise.slip_std_rad_per_sqrt_s * math.sqrt(max(dt_s, 0.0))
    if n_std:
        n = rng.normal(0.0, n_std, size=2)
        gr += float(n[0])
        gl += float(n[1])
    ds = R * (gr + gl) / 2.0
    dth = R * (gr - gl) / L
    if abs(dth) < 1e-6:
        sinc = 1.0 - dth * dth / 6.0
        cosc = dth / 2.0 - dth**3 / 24.0
    else:
        sinc = math.sin(dth) / dth
        cosc = 2.0 * math.sin(dth / 2.0) ** 2 / dth
    dx, dy = ds * sinc, ds * cosc
    x, y, th = np.asarray(pose_xyt, dtype=np.float64).reshape(3).tolist()
    c, s = math.cos(th), math.sin(th)
    nxt = np.array([x + c * dx - s * dy, y + s * dx + c * dy, float(wrap_angle(th + dth))])
    return nxt, (dphi_r, dphi_l), (ds / dt_s, dth / dt_s)


@dataclass(frozen=True, kw_only=True)
class EncoderReading:
    """What the robot's encoders give after one step.

    Attributes:
        t0_ns: start of the step.
        t1_ns: end of the step.
        angles0_rl: (2,) quantised (right, left) wheel angles at ``t0_ns``, rad.
        angles1_rl: (2,) quantised wheel angles at ``t1_ns``, rad.
    """

    t0_ns: int
    t1_ns: int
    angles0_rl: FloatArray
    angles1_rl: FloatArray


class SimRobot:
    """The true robot: pose, slipping wheels and quantised encoders (module docstring).

    Args:
        wheels: wheel geometry and encoder resolution.
        wheel_noise: slip model.
        odometry_rate_hz: encoder rate, Hz (the step length).
        start_xyt: (3,) true start pose ``world_T_robot``.
        rng: slip random source.
        t0_ns: start time.

    Attributes:
        pose_xyt: (3,) true pose now (groundtruth: for scoring and logging only).
        t_ns: time now.
        angles_rl: (2,) unquantised accumulated (right, left) encoder angles, rad.
        ground_v_w: true (speed m/s, yaw rate rad/s) over the last step.
        path_length_m: true distance driven.
    """

    def __init__(
        self,
        *,
        wheels: WheelParams,
        wheel_noise: WheelNoise,
        odometry_rate_hz: float,
        start_xyt: ArrayLike,
        rng: np.random.Generator,
        t0_ns: int = 0,
    ) -> None:
        self.wheels = wheels
        self.wheel_noise = wheel_noise
        self.dt_ns = round(1e9 / odometry_rate_hz)
        self.pose_xyt = np.asarray(start_xyt, np.float64).reshape(3).copy()
        self.rng = rng
        self.t_ns = int(t0_ns)
        self.angles_rl = np.zeros(2)
        self.ground_v_w = (0.0, 0.0)
        self.path_length_m = 0.0

    @property
    def dt_s(self) -> float:
        """Odometry period, seconds."""
        return self.dt_ns * 1e-9

    def encoders(self) -> FloatArray:
        """Return the quantised (right, left) wheel angles now, rad (what a counter reads).

        The same numbers as :func:`vslam_fg.models.unicycle.quantise`, on two floats.
        """
        r, lft = float(self.angles_rl[0]), float(self.angles_rl[1])
        if self.wheels.ticks_per_rev:
            q = self.wheels.rad_per_tick
            r, lft = math.floor(r / q) * q, math.floor(lft / q) * q
        return np.array([r, lft])

    def step(self, v_mps: float, w_radps: float) -> EncoderReading:
        """Move for one odometry period under the command; return the encoder reading."""
        q0 = self.encoders()
        pose, (dr, dl), ground = encoder_step(
            self.rng, self.wheels, self.wheel_noise, self.pose_xyt, v_mps, w_radps, self.dt_s
        )
        self.angles_rl = np.array([float(self.angles_rl[0]) + dr, float(self.angles_rl[1]) + dl])
        self.path_length_m += math.hypot(
            float(pose[0] - self.pose_xyt[0]), float(pose[1] - self.pose_xyt[1])
        )
        self.pose_xyt = pose
        self.ground_v_w = ground
        t0 = self.t_ns
        self.t_ns = t0 + self.dt_ns
        return EncoderReading(t0_ns=t0, t1_ns=self.t_ns, angles0_rl=q0, angles1_rl=self.encoders())


def camera_due(t_ns: int, dt_ns: int, rate_hz: float) -> bool:
    """Tell whether a camera at ``rate_hz`` takes an image at the tick ending at ``t_ns``.

    An image is taken at the first odometry tick at or after each ``j / rate_hz``: where
    ``floor(t rate)`` increments (and at ``t = 0``).
    """
    if t_ns == 0:
        return True
    now = math.floor(t_ns * 1e-9 * rate_hz + 1e-9)
    before = math.floor((t_ns - dt_ns) * 1e-9 * rate_hz + 1e-9)
    return now > before
