"""The parameters, inputs and records of the team smoother (``estimation/team.py``).

This module owns what the team smoother is configured with and reports: the robot-to-robot
factor parameters (:class:`SightingParams`), the per-robot range model
(:class:`RangeModelParams`), :class:`TeamParams`, a robot of the team
(:class:`MemberSpec`), the unknown-start alignment hook (:data:`Aligner`), the record of a
sighting (:class:`SightingRecord`, counted by :func:`sighting_counts`), and the buffers the
smoother keeps for sightings and for an unknown-start robot before its alignment
(:class:`Sighting`, :class:`BufferedOdometry`, :class:`SightingMark`, :class:`PendingRobot`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np
from numpy.typing import NDArray

from vslam_fg.errors import ConfigError
from vslam_fg.estimation.base import (
    Observations,
)
from vslam_fg.estimation.isam2 import (
    Isam2Estimator,
    Isam2Params,
)
from vslam_fg.geometry.camera import CameraMount, PinholeCamera

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


#: ``aligner(team_xy (M, 2), robot_xy (M, 2)) -> (world_T_robotframe (3,), inliers (M,))``
#: or None: the SE(2) transform taking the robot's frame to the team's from M corresponding
#: points (row i of one is row i of the other), robust to wrong correspondences.
Aligner = Callable[[FloatArray, FloatArray], tuple[FloatArray, BoolArray] | None]


@dataclass(frozen=True, kw_only=True)
class SightingParams:
    """Robot-to-robot range-bearing factors.

    Attributes:
        range_std_m: standard deviation of a range to another robot, metres.
        bearing_std_rad: standard deviation of its bearing, radians.
        loss: robust loss: ``cauchy`` (wrong sightings get a vanishing weight), ``huber``
            (bounded influence) or ``none`` (Gaussian).
        loss_k: the loss's threshold, in standard deviations (whitened units; 2.3849 gives
            the Cauchy loss 95 % efficiency on Gaussian noise).
        outlier_chi2: a sighting whose Gaussian squared whitened residual at the final
            estimate exceeds this is reported as rejected by the robust loss (2 dof; 13.82
            is the 99.9 % quantile).
        max_range_m: sightings farther than this are not used, metres.
        gate_chi2: a sighting whose innovation against the current estimate (the two poses'
            marginals and the measurement noise; :func:`~vslam_fg.estimation.team_geometry.
            sighting_gate_d2`) exceeds this Mahalanobis distance squared never enters the
            graph (2 dof; 13.82 is the 99.9 % quantile; ``inf``: no gate, the robust loss
            alone). The loss bounds a wrong sighting's pull at convergence; the gate keeps
            it from moving the online estimate in the first place.
    """

    range_std_m: float = 0.15
    bearing_std_rad: float = 0.02
    loss: Literal["cauchy", "huber", "none"] = "cauchy"
    loss_k: float = 2.3849
    outlier_chi2: float = 13.82
    max_range_m: float = 10.0
    gate_chi2: float = 13.82

    def __post_init__(self) -> None:
        for name in ("range_std_m", "bearing_std_rad", "loss_k", "outlier_chi2", "max_range_m"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"sightings.{name} must be positive and finite, got {v}")
        if not float(self.gate_chi2) > 0:  # inf allowed: no gate
            raise ConfigError(
                f"sightings.gate_chi2 must be > 0 (inf: no gate), got {self.gate_chi2}"
            )
        if self.loss not in ("cauchy", "huber", "none"):
            raise ConfigError(f"sightings.loss must be cauchy, huber or none, got {self.loss!r}")

    def noise(self) -> gtsam.noiseModel.Base:
        """Return the (robust) noise model of one sighting (bearing, range)."""
        base = gtsam.noiseModel.Diagonal.Sigmas(np.array([self.bearing_std_rad, self.range_std_m]))
        if self.loss == "none":
            return base
        est = (
            gtsam.noiseModel.mEstimator.Cauchy.Create(self.loss_k)
            if self.loss == "cauchy"
            else gtsam.noiseModel.mEstimator.Huber.Create(self.loss_k)
        )
        return gtsam.noiseModel.Robust.Create(est, base)


@dataclass(frozen=True, kw_only=True)
class RangeModelParams:
    """A range-bearing sensor whose range error depends on the bearing, estimated per robot.

    Each robot of the team gets a calibration variable ``c = (c0, c1, c2)``: its bearing
    offset (rad), its range scale offset and the coefficient of the bearing squared
    (per rad^2). A landmark at range ``r`` and bearing ``beta`` from the robot is predicted
    at bearing ``beta + c0`` and range ``r * (1 + c1 + c2 * (b^2 - ref_bearing_rad^2))``,
    ``b`` the measured bearing (:func:`~vslam_fg.estimation.team_geometry.range_model_error`).

    Why: MR.CLAM's ranges come from the apparent size of a barcode in the image and read
    short towards the edges of the field of view, about like the depth ``r cos(b)`` (the
    residuals of single-robot SLAM show it without groundtruth). Alone, a robot's map
    absorbs this error, since it sees each landmark at its own spread of bearings; in a team
    graph the robots' maps disagree, and the shared landmarks pull every robot towards the
    others' errors. The shape ``c2`` is determined by the geometry (one landmark seen at
    several bearings); the common range scale is not (the odometry, commanded velocity,
    is itself biased), so ``c1`` has a tight prior: the ranges keep their nominal scale at
    ``ref_bearing_rad`` and robots may differ from it by about ``prior_std_scale``.

    Attributes:
        enabled: estimate the range model (replaces the plain range-bearing factor of every
            robot in the team graph; a single-robot estimator is not affected).
        ref_bearing_rad: the bearing at which the range scale is nominal, radians (about
            the RMS bearing of the sightings, so that the model leaves the mean scale alone:
            0.300 rad over MR.CLAM dataset 6's sightings, from the measurements only).
        prior_std_bearing_rad: prior std of a robot's bearing offset ``c0`` about 0, rad.
        prior_std_scale: prior std of its range scale offset ``c1`` about 0 (a fraction).
        prior_std_quadratic_per_rad2: prior std of ``c2`` about 0, per rad^2 (weak: the
            depth-like range of a camera has ``c2 = -0.5``).
    """

    enabled: bool = False
    ref_bearing_rad: float = 0.30
    prior_std_bearing_rad: float = 0.02
    prior_std_scale: float = 0.005
    prior_std_quadratic_per_rad2: float = 1.0

    def __post_init__(self) -> None:
        for name in ("prior_std_bearing_rad", "prior_std_scale", "prior_std_quadratic_per_rad2"):
            v = float(getattr(self, name))
            if not (v > 0 and math.isfinite(v)):
                raise ConfigError(f"range_model.{name} must be positive and finite, got {v}")
        if not (0 <= float(self.ref_bearing_rad) < math.pi and math.isfinite(self.ref_bearing_rad)):
            raise ConfigError(
                f"range_model.ref_bearing_rad must be in [0, pi), got {self.ref_bearing_rad}"
            )

    def prior_sigmas(self) -> FloatArray:
        """Return the (3,) prior stds of ``(c0, c1, c2)``."""
        return np.array(
            [self.prior_std_bearing_rad, self.prior_std_scale, self.prior_std_quadratic_per_rad2]
        )


@dataclass(frozen=True, kw_only=True)
class TeamParams:
    """Parameters of the team smoother.

    Attributes:
        isam2: the iSAM2 and graph parameters (shared by every robot's builder).
        sightings: the robot-to-robot factors.
        use_sightings: put robot-to-robot sightings in the graph (else they only help the
            unknown-start alignment).
        unknown_prior_std_xy_m: prior std of an aligned robot's first pose about the
            alignment, metres: well above an alignment's error, far weaker than the shared
            landmarks and sightings that place the robot, but not so weak that the robot's
            chain (tight sideways odometry) becomes ill-conditioned.
        unknown_prior_std_theta_rad: the same for heading, radians.
        align_every_keyframes: an unknown-start robot tries the alignment every this many of
            its keyframes.
        min_align_points: fewest correspondences before the aligner is asked.
        calibrate_sensors: give each robot a range-bearing sensor calibration variable (a
            bearing offset and a range offset, :func:`range_bearing_bias_factor`), estimated
            with the team: in one graph, a robot's constant sensor error shows against the
            others' observations of the same landmarks (alone, it is absorbed by its map).
        calibration_prior_std_rad: prior std of a robot's bearing offset about 0, radians.
        calibration_prior_std_m: prior std of its range offset about 0, metres.
        range_model: a per-robot range model (bearing offset, range scale, range error
            growing with the bearing) estimated with the team (:class:`RangeModelParams`);
            it and ``calibrate_sensors`` exclude each other.
    """

    isam2: Isam2Params = field(default_factory=Isam2Params)
    sightings: SightingParams = field(default_factory=SightingParams)
    use_sightings: bool = True
    unknown_prior_std_xy_m: float = 1.0
    unknown_prior_std_theta_rad: float = 0.5
    align_every_keyframes: int = 10
    min_align_points: int = 4
    calibrate_sensors: bool = False
    calibration_prior_std_rad: float = 0.02
    calibration_prior_std_m: float = 0.1
    range_model: RangeModelParams = field(default_factory=RangeModelParams)

    def __post_init__(self) -> None:
        if not (self.unknown_prior_std_xy_m > 0 and self.unknown_prior_std_theta_rad > 0):
            raise ConfigError("unknown_prior_std_xy_m and unknown_prior_std_theta_rad must be > 0")
        if self.align_every_keyframes < 1 or self.min_align_points < 2:
            raise ConfigError("align_every_keyframes must be >= 1 and min_align_points >= 2")
        if not (self.calibration_prior_std_rad > 0 and self.calibration_prior_std_m > 0):
            raise ConfigError("calibration prior stds must be > 0")
        if self.calibrate_sensors and self.range_model.enabled:
            raise ConfigError(
                "calibrate_sensors (range and bearing offsets) and range_model.enabled "
                "exclude each other: choose one sensor model"
            )


@dataclass(frozen=True, kw_only=True)
class MemberSpec:
    """One robot of the team.

    Attributes:
        name: robot name (for logs and records).
        camera: intrinsics (None for a robot without pixel features, e.g. MR.CLAM).
        mount: camera mount.
        start_xyt: (3,) known start pose ``world_T_robot``; None for an unknown start.
    """

    name: str
    camera: PinholeCamera | None
    mount: CameraMount
    start_xyt: FloatArray | None = None


@dataclass(frozen=True, kw_only=True)
class SightingRecord:
    """One robot-to-robot sighting as the team used it.

    Attributes:
        t_ns: time.
        observer: robot index that measured.
        target: robot index it measured.
        range_m: range, metres.
        bearing_rad: bearing in the observer's frame, radians.
        in_graph: whether it became a factor.
        chi2: Gaussian squared whitened residual at the final estimate (NaN if not a factor).
        rejected: reported as rejected by the robust loss (``chi2 > outlier_chi2``).
        gated: kept out of the graph by the gate (``gate_chi2``) when it arrived.
    """

    t_ns: int
    observer: int
    target: int
    range_m: float
    bearing_rad: float
    in_graph: bool
    chi2: float
    rejected: bool
    gated: bool = False


@dataclass(kw_only=True)
class Sighting:
    t_ns: int
    observer: int
    target: int
    range_m: float
    bearing_rad: float
    factor_index: int = -1  # position in the team graph, -1 while not a factor
    gated: bool = False  # refused by the gate against the estimate when it arrived


@dataclass(frozen=True, kw_only=True)
class BufferedOdometry:
    """A buffered odometry arc."""

    t0_ns: int
    t1_ns: int
    ds_m: float
    dtheta_rad: float
    cov: FloatArray


@dataclass(frozen=True, kw_only=True)
class SightingMark:
    """A buffered sighting time (the robot gets a keyframe there)."""

    t_ns: int


@dataclass(kw_only=True)
class PendingRobot:
    """An unknown-start robot before its alignment: a local smoother and its buffered events."""

    local: Isam2Estimator
    events: list[BufferedOdometry | Observations | SightingMark] = field(default_factory=list)
    kf_at_last_try: int = 0
    tries: int = 0


def sighting_counts(records: Sequence[SightingRecord]) -> dict[str, int]:
    """Count sightings: total, in the graph, rejected by the robust loss, and gated out."""
    return {
        "sightings": len(records),
        "in_graph": sum(1 for r in records if r.in_graph),
        "rejected_by_loss": sum(1 for r in records if r.rejected),
        "gated": sum(1 for r in records if r.gated),
    }


__all__ = [
    "Aligner",
    "BoolArray",
    "BufferedOdometry",
    "FloatArray",
    "IntArray",
    "MemberSpec",
    "PendingRobot",
    "RangeModelParams",
    "Sighting",
    "SightingMark",
    "SightingParams",
    "SightingRecord",
    "TeamParams",
    "sighting_counts",
]
