"""Run a scenario: drive each robot along its route while its camera takes images.

One loop per robot, one odometry period per tick (:func:`drive`): the driver reacts to the
true pose (and, for the exploration driver, to the image just taken), the
:class:`~vslam_fg.sim.robot.SimRobot` moves under wheel slip, and at the camera rate the
:class:`~vslam_fg.sim.sensors.SimCamera` images the world from the true pose. The same robot
and camera serve closed-loop navigation (:mod:`vslam_fg.sim.source`), so every simulated
drive, scripted or servoed, has the same sensors.

One ``numpy.random.Generator`` seeded by the scenario seed is spawned into independent
streams (per robot: motion, camera), so changing the feature model does not change the
trajectory of a waypoint drive.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

import vslam_fg
from vslam_fg.control.driver import Driver, WaypointDriver
from vslam_fg.control.explore import ExploreDriver, ExploreParams
from vslam_fg.errors import ConfigError
from vslam_fg.estimation.base import PixelObservations
from vslam_fg.records import (
    Dataset,
    FeatureStream,
    ImageIndex,
    Landmarks,
    OdometryStream,
    RobotCalibration,
    RobotData,
    Trajectory,
)
from vslam_fg.sim.robot import SimRobot, camera_due
from vslam_fg.sim.scenario import RobotConfig, Scenario, load_scenario, with_driver
from vslam_fg.sim.sensors import SimCamera, SimFrame

if TYPE_CHECKING:
    from vslam_fg.sim.render_images import StreamingRenderer

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
Progress = Callable[[float], None]
DriveWatch = Callable[[IntArray, FloatArray, list[int], bool], None]
"""Called during :func:`drive` with ``(t_ns, pose_xyt, frame_t_ns, final)``: the
groundtruth so far (views, valid during the call), the times of the camera frames taken so
far, and whether the drive has ended."""

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class Motion:
    """The true motion of one robot, its encoders and its camera's images.

    Attributes:
        t_ns: (K+1,) encoder / groundtruth times.
        pose_xyt: (K+1, 3) true ``world_T_robot``.
        wheel_angles_rad: (K+1, 2) accumulated (right, left) encoder angles, quantised.
        ground_v_w: (K, 2) true speed (m/s) and yaw rate (rad/s) over each period.
        command_v_w: (K, 2) commanded speed and yaw rate over each period.
        frames: the camera's images, in time order (at odometry ticks).
        completed: True when the driver finished before the time limit.
    """

    t_ns: IntArray
    pose_xyt: FloatArray
    wheel_angles_rad: FloatArray
    ground_v_w: FloatArray
    command_v_w: FloatArray
    frames: list[SimFrame]
    completed: bool


def make_robot(robot: RobotConfig, rng: np.random.Generator) -> SimRobot:
    """Return a :class:`SimRobot` for a scenario robot at its start pose."""
    return SimRobot(
        wheels=robot.wheels,
        wheel_noise=robot.wheel_noise,
        odometry_rate_hz=robot.odometry_rate_hz,
        start_xyt=robot.start_pose_xyt,
        rng=rng,
    )


def make_camera(scenario: Scenario, robot: RobotConfig, rng: np.random.Generator) -> SimCamera:
    """Return the simulated camera of a scenario robot (its pixel noise and outliers)."""
    return SimCamera(
        scenario.world, robot.camera, robot.mount, scenario.features, robot.pixel_noise, rng
    )


def drive(
    robot: RobotConfig,
    driver: Driver,
    rng: np.random.Generator,
    *,
    max_duration_s: float,
    camera: SimCamera | None = None,
    progress: Callable[[], float] | None = None,
    report: Progress | None = None,
    watch: DriveWatch | None = None,
    watch_every: int = 500,
) -> Motion:
    """Drive one robot in closed loop on its true pose until the driver is done.

    Args:
        robot: robot configuration (wheels, slip, odometry and camera rates, start pose).
        driver: gives ``(v, w)`` from the true pose and the image of the tick (if any).
        rng: slip random source.
        max_duration_s: stop after this much simulated time even if not done.
        camera: takes an image at the first tick at or after each ``j / camera_rate_hz``
            (None: no images).
        progress: returns the driver's completion in [0, 1] (for ``report``).
        report: called with that completion from time to time.
        watch: called every ``watch_every`` ticks with the groundtruth so far and the frame
            times, and once at the end (e.g. :class:`vslam_fg.sim.render.StreamingRenderer`).
        watch_every: ticks between the watch's calls.

    Returns:
        The motion record.
    """
    sim = make_robot(robot, rng)
    dt_ns = sim.dt_ns
    max_steps = math.ceil(max_duration_s * 1e9 / dt_ns)
    poses = np.empty((max_steps + 1, 3))
    angles = np.empty((max_steps + 1, 2))
    ground = np.empty((max_steps, 2))
    cmd = np.empty((max_steps, 2))
    poses[0] = sim.pose_xyt
    angles[0] = sim.encoders()
    frames: list[SimFrame] = []
    rate = robot.camera_rate_hz
    k = 0
    while k < max_steps and not driver.done:
        image = None
        if camera is not None and camera_due(sim.t_ns, dt_ns, rate):
            frame = camera.observe(sim.t_ns, sim.pose_xyt)
            frames.append(frame)
            image = PixelObservations(t_ns=frame.t_ns, track_id=frame.track_id, uv_px=frame.uv_px)
        v, w = driver.command(sim.t_ns, sim.pose_xyt, image)
        reading = sim.step(v, w)
        k += 1
        poses[k] = sim.pose_xyt
        angles[k] = reading.angles1_rl
        ground[k - 1] = sim.ground_v_w
        cmd[k - 1] = (v, w)
        if report is not None and progress is not None and k % 500 == 0:
            report(progress())
        if watch is not None and k % watch_every == 0:
            watch(
                np.arange(k + 1, dtype=np.int64) * dt_ns,
                poses[: k + 1],
                [f.t_ns for f in frames],
                False,
            )
    if camera is not None and camera_due(sim.t_ns, dt_ns, rate):
        frames.append(camera.observe(sim.t_ns, sim.pose_xyt))
    if watch is not None:
        watch(
            np.arange(k + 1, dtype=np.int64) * dt_ns, poses[: k + 1], [f.t_ns for f in frames], True
        )
    completed = driver.done
    if not completed:
        log.warning(
            "%s: stopped at the time limit (%.1f s) before the end of the route",
            robot.name,
            max_duration_s,
        )
    return Motion(
        t_ns=np.arange(k + 1, dtype=np.int64) * dt_ns,
        pose_xyt=poses[: k + 1].copy(),
        wheel_angles_rad=angles[: k + 1].copy(),
        ground_v_w=ground[:k].copy(),
        command_v_w=cmd[:k].copy(),
        frames=frames,
        completed=completed,
    )


def image_relpath(frame: int) -> str:
    """Return the path of camera frame ``frame``'s image, relative to its robot's folder."""
    return f"images/{frame:06d}.png"


def make_driver(robot: RobotConfig) -> WaypointDriver | ExploreDriver:
    """Build the robot's driver (``robot.driver_kind``) on its route."""
    if robot.driver_kind == "waypoint":
        return WaypointDriver(robot.waypoints_xy_m, robot.driver)
    return ExploreDriver(
        robot.waypoints_xy_m,
        robot.driver,
        robot.explore if robot.explore is not None else ExploreParams(),
        robot.camera,
    )


def feature_stream(frames: list[SimFrame]) -> FeatureStream:
    """Concatenate frames into a feature stream (sorted by time, then track id)."""
    if not frames:
        return FeatureStream(
            t_ns=np.zeros(0, np.int64), track_id=np.zeros(0, np.int64), uv_px=np.zeros((0, 2))
        )
    return FeatureStream(
        t_ns=np.concatenate(
            [np.full(f.track_id.shape[0], f.t_ns, np.int64) for f in frames]
        ).astype(np.int64),
        track_id=np.concatenate([f.track_id for f in frames]).astype(np.int64),
        uv_px=np.concatenate([f.uv_px for f in frames]).reshape(-1, 2),
    )


def simulate_robot(
    scenario: Scenario,
    robot: RobotConfig,
    rng_motion: np.random.Generator,
    rng_features: np.random.Generator,
    *,
    report: Progress | None = None,
    images_every: int | None = None,
    renderer: StreamingRenderer | None = None,
) -> tuple[RobotData, Motion]:
    """Simulate one robot of a scenario.

    Args:
        scenario: the scenario.
        robot: which of its robots.
        rng_motion: slip random source.
        rng_features: camera random source (pixel noise, mismatches).
        report: optional progress callable.
        images_every: list every k-th camera frame in ``images`` (0: none; None: the
            robot's ``images_every``). Only the index is made; the PNGs are written by
            :func:`vslam_fg.sim.render.render_dataset_images`, or during the drive by
            ``renderer``.
        renderer: renders the listed images while the robot drives.

    Returns:
        (robot data for the dataset, the motion record).
    """
    every = robot.images_every if images_every is None else int(images_every)
    if every < 0:
        raise ConfigError(f"images_every must be >= 0, got {every}")
    driver = make_driver(robot)
    camera = make_camera(scenario, robot, rng_features)
    motion = drive(
        robot,
        driver,
        rng_motion,
        max_duration_s=scenario.max_duration_s,
        camera=camera,
        progress=lambda: driver.progress,
        report=report,
        watch=None
        if renderer is None
        else renderer.watch(robot.name, robot.camera, robot.mount, every),
    )
    t_img = np.array([f.t_ns for f in motion.frames], dtype=np.int64)
    images = None
    if every > 0:
        sel = np.arange(0, t_img.shape[0], every)
        images = ImageIndex(t_ns=t_img[sel], relpath=tuple(image_relpath(int(j)) for j in sel))
    feats = feature_stream(motion.frames)
    data = RobotData(
        name=robot.name,
        calibration=RobotCalibration(camera=robot.camera, mount=robot.mount, wheels=robot.wheels),
        odometry=OdometryStream(
            t_ns=motion.t_ns, kind=robot.odometry_kind, values=motion.wheel_angles_rad
        ),
        features=feats,
        groundtruth=Trajectory(t_ns=motion.t_ns, pose_xyt=motion.pose_xyt),
        track_truth=camera.track_truth(),
        images=images,
    )
    if isinstance(driver, ExploreDriver):
        log.info(
            "%s: explored with %d strokes over %d images",
            robot.name,
            sum(1 for _, ph, _ in driver.strokes if ph == "forward"),
            driver.n_images,
        )
    log.info(
        "%s: %.1f s, %d odometry samples, %d images, %d observations, %d/%d outlier intervals",
        robot.name,
        motion.t_ns[-1] * 1e-9,
        motion.t_ns.shape[0],
        t_img.shape[0],
        feats.t_ns.shape[0],
        camera.n_outlier_intervals,
        camera.n_intervals,
    )
    return data, motion


def simulate(
    scenario: Scenario | str | Path,
    *,
    seed: int | None = None,
    progress: Progress | None = None,
    images_every: int | None = None,
    driver: str | None = None,
    render_to: str | Path | None = None,
) -> Dataset:
    """Simulate a scenario into a Dataset.

    Images are only indexed here: with ``images_every = k > 0`` (argument, or else each
    robot's ``[robots.camera] images_every``) every k-th camera frame ``j`` is listed in
    ``RobotData.images`` as ``images/<j:06d>.png``; render the PNGs with
    :func:`vslam_fg.sim.render.render_dataset_images` into a folder that is then the
    ``image_root`` of :func:`vslam_fg.io.dataset.write_dataset`. The default is no images.

    Args:
        scenario: a loaded scenario, a built-in name (``office``, ``arena``) or a TOML path.
        seed: overrides the scenario's seed (the CLI's ``--seed``).
        progress: optional callable receiving the completed fraction in [0, 1].
        images_every: overrides every robot's ``images_every`` (0: no images).
        driver: overrides every robot's ``driver_kind``: ``waypoint`` or ``explore``
            (image-based back-and-forth exploration, :mod:`vslam_fg.control.explore`).
        render_to: render the listed images into this folder (``<robot>/images/``) while
            the robots drive, in worker processes
            (:class:`vslam_fg.sim.render.StreamingRenderer`); the same images as
            :func:`vslam_fg.sim.render.render_dataset_images` afterwards.

    Returns:
        The dataset: per robot, quantised wheel angles at the odometry rate, features at the
        camera's images, groundtruth at the odometry times and the track truth; the world's
        landmarks; ``meta`` with scenario, seed and world names.
    """
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if driver is not None:
        sc = with_driver(sc, driver)
    used_seed = sc.seed if seed is None else int(seed)
    streams = np.random.default_rng(used_seed).spawn(2 * len(sc.robots))
    robots: dict[str, RobotData] = {}
    n = len(sc.robots)
    renderer = None
    if render_to is not None:
        from vslam_fg.sim.render_images import StreamingRenderer

        renderer = StreamingRenderer(sc, render_to)
    try:
        for i, robot in enumerate(sc.robots):
            rep = None if progress is None else (lambda f, i=i: progress((i + f) / n))
            data, _ = simulate_robot(
                sc,
                robot,
                streams[2 * i],
                streams[2 * i + 1],
                report=rep,
                images_every=images_every,
                renderer=renderer,
            )
            robots[robot.name] = data
        if renderer is not None:
            renderer.close()
    finally:
        if renderer is not None:
            renderer.cancel()
    if progress is not None:
        progress(1.0)
    meta = {
        "source": "simulator",
        "scenario": sc.name,
        "scenario_origin": sc.origin,
        "seed": str(used_seed),
        "world": sc.world.name,
        "generator": f"vslam_fg.sim {vslam_fg.__version__}",
    }
    if any(rb.driver_kind != "waypoint" for rb in sc.robots):
        meta["driver"] = ",".join(rb.driver_kind for rb in sc.robots)
    return Dataset(
        name=f"sim-{sc.name}-seed{used_seed}",
        robots=robots,
        landmarks=Landmarks(id=sc.world.feature_id.copy(), xyz_m=sc.world.xyz_m.copy()),
        meta=meta,
    )


@dataclass(frozen=True, kw_only=True)
class SimSummary:
    """Headline figures of one simulated robot.

    Attributes:
        duration_s: simulated time.
        path_length_m: groundtruth path length.
        n_images: number of camera frames.
        n_observations: feature observations.
        features_per_frame_median: median observations per frame.
        features_per_frame_min: minimum observations per frame.
        n_tracks: distinct track ids.
        outlier_track_fraction: fraction of track ids whose truth landmark is -1.
    """

    duration_s: float
    path_length_m: float
    n_images: int
    n_observations: int
    features_per_frame_median: float
    features_per_frame_min: int
    n_tracks: int
    outlier_track_fraction: float

    def as_dict(self) -> dict[str, float | int]:
        """Return the figures as a plain dict (for JSON output)."""
        return dataclasses.asdict(self)


def summarise(robot: RobotData, camera_rate_hz: float) -> SimSummary:
    """Compute the headline figures of a simulated robot's data."""
    gt = robot.groundtruth
    feats = robot.features
    if gt is None or feats is None or robot.track_truth is None:
        raise ValueError(f"{robot.name}: not simulated data (no groundtruth, features or truth)")
    t_img = camera_frame_times(gt.t_ns, camera_rate_hz)
    counts = np.zeros(t_img.shape[0], dtype=np.int64)
    frame = np.searchsorted(t_img, feats.t_ns)
    np.add.at(counts, frame, 1)
    steps = np.linalg.norm(np.diff(gt.pose_xyt[:, :2], axis=0), axis=1)
    truth = robot.track_truth
    return SimSummary(
        duration_s=float(gt.t_ns[-1] - gt.t_ns[0]) * 1e-9,
        path_length_m=float(steps.sum()),
        n_images=int(t_img.shape[0]),
        n_observations=int(feats.t_ns.shape[0]),
        features_per_frame_median=float(np.median(counts)) if counts.size else 0.0,
        features_per_frame_min=int(counts.min()) if counts.size else 0,
        n_tracks=int(truth.shape[0]),
        outlier_track_fraction=float(np.mean(truth[:, 1] < 0)) if truth.size else 0.0,
    )


def camera_frame_times(t_ns: IntArray, rate_hz: float) -> IntArray:
    """Return the odometry ticks of ``t_ns`` (uniform, from 0) at which the camera took images.

    The simulator's rule (:func:`vslam_fg.sim.robot.camera_due`): the first tick at or after
    each ``j / rate_hz``.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    if t.shape[0] < 2:
        return t.copy()
    dt = int(t[1] - t[0])
    keep = [camera_due(int(x), dt, rate_hz) for x in t.tolist()]
    return t[np.asarray(keep, dtype=np.bool_)]
