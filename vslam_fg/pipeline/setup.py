"""Build estimators and their inputs from a dataset and a replay configuration.

The replay configuration (TOML; built-ins ``default`` and ``mrclam`` ship in
``vslam_fg/pipeline/configs/``) holds the odometry noise model and the parameters of every
back end, so that every estimator of a comparison runs on the same inputs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vslam_fg.config import from_table, parse_toml, resolve_toml
from vslam_fg.errors import ConfigError
from vslam_fg.estimation.base import Estimator, Observations
from vslam_fg.models.noise import WheelNoise
from vslam_fg.models.odometry import (
    OdometrySteps,
    VelocityNoise,
    steps_from_velocity,
    steps_from_wheel_angles,
    steps_from_wheel_rates,
)
from vslam_fg.pipeline.events import ImageFrame, group_pixel_observations, group_range_bearing
from vslam_fg.records import Landmarks, RobotCalibration, RobotData

FloatArray = NDArray[np.float64]

ESTIMATORS = ("isam2", "ekf", "lms", "batch", "dead_reckoning")


def _isam2_default() -> Any:
    from vslam_fg.estimation.isam2 import Isam2Params

    return Isam2Params()


def _ekf_default() -> Any:
    from vslam_fg.estimation.ekf_localization import EkfParams

    return EkfParams()


def _tracker_default() -> Any:
    from vslam_fg.perception.tracker import TrackerParams

    return TrackerParams()


def _range_model_default() -> Any:
    from vslam_fg.estimation.team_types import RangeModelParams

    return RangeModelParams()


def _lms_default() -> Any:
    from vslam_fg.estimation.lms import LmsParams

    return LmsParams()


@dataclass(frozen=True, kw_only=True)
class ReplayConfig:
    """Everything a replay needs besides the data.

    Attributes:
        wheel_noise: noise model of wheel odometry (angles or rates).
        velocity_noise: noise model of velocity odometry (v, omega).
        known_landmarks: localisation mode: give iSAM2, batch and the EKF the dataset's
            landmark groundtruth as a known map (LMS always needs it).
        known_start: start every estimator at the first groundtruth pose (else the origin).
        isam2: iSAM2 parameters (``Isam2Params``); batch builds the same graph.
        ekf: EKF parameters (``EkfParams``).
        lms: least-squares localisation parameters (``LmsParams``).
        range_model: the per-robot range model a team graph estimates (``RangeModelParams``,
            TOML ``[range_model]``; team replays only, the single-robot back ends ignore it).
        tracker: the images front end's tracker (``TrackerParams``; TOML ``[tracker]`` with
            ``[tracker.detect]``, ``[tracker.flow]``, ``[tracker.reject]``,
            ``[tracker.descriptor]``).
        batch_max_iterations: LM iteration cap of the batch reference.
        batch_init: where the batch reference's LM starts: ``dead_reckoning`` (odometry alone,
            landmarks triangulated at those poses: independent of iSAM2's answer) or
            ``isam2`` (iSAM2's estimate).
        batch_graph: whose estimate gates and triangulates while the batch graph is built:
            ``isam2`` (the same graph as iSAM2) or ``dead_reckoning`` (fully independent
            association, gated against the odometry's drift).
    """

    wheel_noise: WheelNoise = field(default_factory=WheelNoise)
    velocity_noise: VelocityNoise = field(default_factory=VelocityNoise)
    known_landmarks: bool = False
    known_start: bool = True
    isam2: Any = field(default_factory=_isam2_default)
    ekf: Any = field(default_factory=_ekf_default)
    lms: Any = field(default_factory=_lms_default)
    range_model: Any = field(default_factory=_range_model_default)
    tracker: Any = field(default_factory=_tracker_default)
    batch_max_iterations: int = 100
    batch_init: Literal["isam2", "dead_reckoning"] = "dead_reckoning"
    batch_graph: Literal["isam2", "dead_reckoning"] = "isam2"


def load_replay_config(name_or_path: str | Path | None) -> ReplayConfig:
    """Load a replay configuration: a built-in (``default``, ``mrclam``, ``kitti``) or a TOML."""
    from vslam_fg.estimation.ekf_localization import EkfParams
    from vslam_fg.estimation.isam2 import Isam2Params
    from vslam_fg.estimation.lms import LmsParams
    from vslam_fg.estimation.team_types import RangeModelParams
    from vslam_fg.perception.tracker import TrackerParams

    if name_or_path is None:
        name_or_path = "default"
    text, origin = resolve_toml(name_or_path, "vslam_fg.pipeline", "configs")
    table = parse_toml(text, origin)
    sub = {
        "isam2": Isam2Params,
        "ekf": EkfParams,
        "lms": LmsParams,
        "tracker": TrackerParams,
        "range_model": RangeModelParams,
    }
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        if key in sub:
            kwargs[key] = from_table(sub[key], value, f"{origin}: {key}")
        elif key == "wheel_noise":
            kwargs[key] = from_table(WheelNoise, value, f"{origin}: {key}")
        elif key == "velocity_noise":
            kwargs[key] = from_table(VelocityNoise, value, f"{origin}: {key}")
        else:
            kwargs[key] = value
    names = {f.name for f in dataclasses.fields(ReplayConfig)}
    unknown = sorted(set(kwargs) - names)
    if unknown:
        raise ConfigError(f"{origin}: unknown key(s) {unknown}; expected some of {sorted(names)}")
    try:
        return ReplayConfig(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{origin}: {exc}") from exc


def odometry_steps(robot: RobotData, config: ReplayConfig) -> OdometrySteps:
    """Turn a robot's odometry stream into arcs with covariance (one model for every back end)."""
    od = robot.odometry
    wheels = robot.calibration.wheels
    if od.kind == "wheel_angles":
        return steps_from_wheel_angles(od.t_ns, od.values, wheels, config.wheel_noise)
    if od.kind == "wheel_rates":
        return steps_from_wheel_rates(od.t_ns, od.values, wheels, config.wheel_noise)
    return steps_from_velocity(od.t_ns, od.values, config.velocity_noise)


def observations(robot: RobotData) -> list[Observations]:
    """All observation records of a robot (pixels and range-bearing), sorted by time."""
    out: list[Observations] = []
    if robot.features is not None:
        out.extend(group_pixel_observations(robot.features))
    if robot.range_bearing is not None:
        out.extend(group_range_bearing(robot.range_bearing))
    out.sort(key=lambda o: o.t_ns)
    return out


def image_frames(robot: RobotData, root: str | Path) -> list[ImageFrame]:
    """The image frames of a robot (time and file only), sorted by time, for the images path.

    Args:
        robot: the robot (its ``images`` index).
        root: the folder its ``relpath`` values are relative to (the robot's folder of a
            vslam_fg dataset; the sequence folder of KITTI).

    Raises:
        ConfigError: the robot has no image index.
    """
    if robot.images is None:
        raise ConfigError(
            f"robot {robot.name}: no images (images.csv) to track; give --frontend features, "
            "or simulate with --images-every 1"
        )
    base = Path(root)
    frames = [
        ImageFrame(t_ns=int(t), path=base / rel)
        for t, rel in zip(robot.images.t_ns.tolist(), robot.images.relpath, strict=True)
    ]
    frames.sort(key=lambda f: f.t_ns)
    return frames


def start_pose(robot: RobotData, config: ReplayConfig) -> FloatArray:
    """The start pose given to every estimator: the first groundtruth pose, or the origin."""
    if config.known_start and robot.groundtruth is not None:
        t0 = robot.odometry.t_ns[0]
        gt = robot.groundtruth
        k = int(np.clip(np.searchsorted(gt.t_ns, t0), 0, gt.t_ns.shape[0] - 1))
        return np.asarray(gt.pose_xyt[k], dtype=np.float64)
    return np.zeros(3)


def make_estimator(
    name: str,
    robot: RobotData,
    config: ReplayConfig,
    landmarks: Landmarks | None,
    *,
    robot_index: int | None = None,
) -> Estimator:
    """Build the back end ``name`` for one recorded robot (start pose and time from its data).

    See :func:`build_estimator`; the start is :func:`start_pose` and the robot's first
    odometry time.
    """
    return build_estimator(
        name,
        robot.calibration,
        config,
        landmarks,
        start_xyt=start_pose(robot, config),
        t0_ns=int(robot.odometry.t_ns[0]),
        robot_index=robot_index,
    )


def build_estimator(
    name: str,
    calibration: RobotCalibration,
    config: ReplayConfig,
    landmarks: Landmarks | None,
    *,
    start_xyt: ArrayLike,
    t0_ns: int,
    robot_index: int | None = None,
) -> Estimator:
    """Build the back end ``name``: the one estimator factory of replays, benches and drives.

    Args:
        name: one of :data:`ESTIMATORS`.
        calibration: the robot's camera, mount and wheels.
        config: the configuration (noise models, back-end parameters, localisation mode).
        landmarks: the known landmarks: the dataset's groundtruth in a replay's localisation
            mode (and always for ``lms``), or the robot's own saved map in navigation;
            given to iSAM2, batch and the EKF only when ``config.known_landmarks``.
        start_xyt: (3,) the start pose given to the estimator.
        t0_ns: the start time.
        robot_index: robot index for multi-robot keys (None: plain keys).
    """
    calib = calibration
    start = np.asarray(start_xyt, dtype=np.float64).reshape(3)
    t0 = int(t0_ns)
    known = landmarks if config.known_landmarks else None
    if name == "isam2":
        from vslam_fg.estimation.isam2 import Isam2Estimator

        return Isam2Estimator(
            camera=calib.camera,
            mount=calib.mount,
            params=config.isam2,
            start_xyt=start,
            known_landmarks=known,
            robot=robot_index,
        )
    if name == "batch":
        from vslam_fg.estimation.batch import BatchEstimator, BatchParams

        return BatchEstimator(
            camera=calib.camera,
            mount=calib.mount,
            params=BatchParams(
                online=config.isam2,
                max_iterations=config.batch_max_iterations,
                init=config.batch_init,
                graph=config.batch_graph,
            ),
            start_xyt=start,
            known_landmarks=known,
            robot=robot_index,
        )
    if name == "ekf":
        from vslam_fg.estimation.ekf_localization import EkfSlam

        return EkfSlam(
            config.ekf,
            initial_pose_xyt=start,
            camera=calib.camera,
            mount=calib.mount,
            known_landmarks=known,
            t0_ns=t0,
        )
    if name == "lms":
        from vslam_fg.estimation.lms import LmsEstimator

        if landmarks is None:
            raise ConfigError("the lms estimator needs known landmarks (landmarks.csv or a map)")
        return LmsEstimator(
            config.lms,
            camera=calib.camera,
            mount=calib.mount,
            known_landmarks=landmarks,
            initial_pose_xyt=start,
            t0_ns=t0,
        )
    if name == "dead_reckoning":
        from vslam_fg.estimation.dead_reckoning import DeadReckoning

        return DeadReckoning(start_xyt=start, t0_ns=t0)
    raise ConfigError(f"unknown estimator {name!r}; expected some of {', '.join(ESTIMATORS)}")


def parse_estimators(spec: str) -> list[str]:
    """Parse ``isam2,ekf,lms`` into a list, rejecting unknown names."""
    names = [s.strip() for s in spec.split(",") if s.strip()]
    bad = [n for n in names if n not in ESTIMATORS]
    if bad or not names:
        raise ConfigError(
            f"unknown estimator(s) {bad or spec!r}; "
            f"expected a comma list of {', '.join(ESTIMATORS)}"
        )
    return names


def truncate(robot: RobotData, seconds: float) -> RobotData:
    """Keep the first ``seconds`` of every stream of a robot (for quick runs and tests)."""
    t_end = int(robot.odometry.t_ns[0]) + int(seconds * 1e9)

    def cut(t: NDArray[np.int64]) -> NDArray[np.bool_]:
        return np.asarray(t <= t_end, dtype=np.bool_)

    od = robot.odometry
    k = cut(od.t_ns)
    new_od = dataclasses.replace(od, t_ns=od.t_ns[k], values=od.values[k])
    feats = robot.features
    if feats is not None:
        k = cut(feats.t_ns)
        feats = dataclasses.replace(
            feats, t_ns=feats.t_ns[k], track_id=feats.track_id[k], uv_px=feats.uv_px[k]
        )
    rb = robot.range_bearing
    if rb is not None:
        k = cut(rb.t_ns)
        rb = dataclasses.replace(
            rb,
            t_ns=rb.t_ns[k],
            landmark_id=rb.landmark_id[k],
            range_m=rb.range_m[k],
            bearing_rad=rb.bearing_rad[k],
        )
    gt = robot.groundtruth
    if gt is not None:
        k = cut(gt.t_ns)
        gt = dataclasses.replace(gt, t_ns=gt.t_ns[k], pose_xyt=gt.pose_xyt[k])
    im = robot.images
    if im is not None:
        k = cut(im.t_ns)
        im = dataclasses.replace(
            im,
            t_ns=im.t_ns[k],
            relpath=tuple(r for r, keep in zip(im.relpath, k, strict=True) if keep),
        )
    return dataclasses.replace(
        robot, odometry=new_od, features=feats, range_bearing=rb, groundtruth=gt, images=im
    )
