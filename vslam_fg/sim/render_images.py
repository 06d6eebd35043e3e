"""The images of a simulated dataset: poses and motion at frame times, camera frames, PNG files.

Owns the interpolation of a trajectory at frame times (:func:`poses_at_times`,
:func:`velocities_at_times`), dead reckoning from a robot's odometry stream, the camera frames
of a drive (:func:`camera_frames`), :func:`write_png` and :func:`render_dataset_images` with
its worker processes (a forkserver pool; the worker functions are top-level here so that the
workers can import them). Logs as ``vslam_fg.sim.render``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vslam_fg.errors import ConfigError
from vslam_fg.geometry import se2
from vslam_fg.geometry.camera import CameraMount, PinholeCamera
from vslam_fg.models.unicycle import increment
from vslam_fg.perception.geometry_check import arc_from_increment
from vslam_fg.records import Dataset, RobotData, Trajectory
from vslam_fg.sim.render_core import render_view
from vslam_fg.sim.render_style import RenderStyle
from vslam_fg.sim.scenario import Scenario
from vslam_fg.sim.simulator import DriveWatch, image_relpath
from vslam_fg.sim.world import World

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

log = logging.getLogger("vslam_fg.sim.render")


# --------------------------------------------------------------------------- datasets


def poses_at_times(trajectory: Trajectory, t_ns: ArrayLike) -> FloatArray:
    """Interpolate a trajectory along the SE(2) geodesic between samples (exact for arcs).

    Between two samples of a unicycle driven at constant ``(v, w)`` the motion is one arc,
    which is the SE(2) geodesic ``a * exp(f log(a^-1 b))``; this recovers the simulator's
    camera poses from its groundtruth. Times outside the span are clamped to its ends.

    Args:
        trajectory: groundtruth, times increasing.
        t_ns: (F,) query times, ns.

    Returns:
        (F, 3) ``world_T_robot``.
    """
    t = trajectory.t_ns
    tq = np.clip(np.asarray(t_ns, dtype=np.int64).reshape(-1), t[0], t[-1])
    p = trajectory.pose_xyt
    if t.shape[0] < 2:
        return np.broadcast_to(p[0], (tq.shape[0], 3)).copy()
    k = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, t.shape[0] - 2)
    frac = (tq - t[k]).astype(np.float64) / (t[k + 1] - t[k]).astype(np.float64)
    xi = se2.log(se2.between(p[k], p[k + 1]))
    return se2.compose(p[k], se2.exp(frac[:, None] * xi))


def velocities_at_times(
    trajectory: Trajectory, t_ns: ArrayLike, *, half_window_ns: int = 5_000_000
) -> FloatArray:
    """Estimate the robot's ``(v_mps, omega_radps)`` at given times from its trajectory.

    The body-frame twist (SE(2) log) between the poses at ``t - dt`` and ``t + dt``
    (:func:`poses_at_times`, clamped to the span) over ``2 dt``: its forward and yaw
    components. Used for the renderer's motion blur.

    Args:
        trajectory: groundtruth, times increasing.
        t_ns: (F,) query times, ns.
        half_window_ns: ``dt``, ns.

    Returns:
        (F, 2) forward speed (m/s) and yaw rate (rad/s); zero where the span is empty.
    """
    tq = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    lo = np.clip(tq - half_window_ns, trajectory.t_ns[0], trajectory.t_ns[-1])
    hi = np.clip(tq + half_window_ns, trajectory.t_ns[0], trajectory.t_ns[-1])
    xi = se2.log(se2.between(poses_at_times(trajectory, lo), poses_at_times(trajectory, hi)))
    dt = (hi - lo).astype(np.float64) * 1e-9
    safe = np.where(dt > 0, dt, 1.0)
    return np.where(dt[:, None] > 0, xi[:, [0, 2]] / safe[:, None], 0.0)


def dead_reckoning(robot: RobotData) -> Trajectory:
    """Integrate a robot's odometry stream into poses (dead reckoning from its first pose).

    ``wheel_angles`` are differenced, ``wheel_rates`` and ``velocity`` samples are held until
    the next sample; each step is an exact arc (``models.unicycle.increment``), composed in
    closed form (headings by a cumulative sum, positions by rotating each increment into the
    world). The start is the groundtruth's first pose when there is one, else the origin.

    Args:
        robot: the robot (odometry stream, wheels, optional groundtruth).

    Returns:
        The odometry trajectory at the odometry sample times.
    """
    odo = robot.odometry
    t = odo.t_ns
    dt = np.diff(t).astype(np.float64) * 1e-9
    w = robot.calibration.wheels
    if odo.kind == "wheel_angles":
        d = np.diff(odo.values, axis=0)
    elif odo.kind == "wheel_rates":
        d = odo.values[:-1] * dt[:, None]
    else:
        d = None
    if d is not None:
        ds = w.wheel_radius_m * (d[:, 0] + d[:, 1]) / 2.0
        dth = w.wheel_radius_m * (d[:, 0] - d[:, 1]) / w.axle_length_m
    else:
        ds = odo.values[:-1, 0] * dt
        dth = odo.values[:-1, 1] * dt
    start = (
        robot.groundtruth.pose_xyt[0]
        if robot.groundtruth is not None and robot.groundtruth.t_ns.size
        else np.zeros(3)
    )
    inc = increment(ds, dth)  # (K, 3) body-frame steps
    heading = start[2] + np.concatenate([[0.0], np.cumsum(dth)])
    c, s = np.cos(heading[:-1]), np.sin(heading[:-1])
    step_xy = np.stack([c * inc[:, 0] - s * inc[:, 1], s * inc[:, 0] + c * inc[:, 1]], axis=1)
    xy = start[:2] + np.concatenate([np.zeros((1, 2)), np.cumsum(step_xy, axis=0)])
    return Trajectory(t_ns=t.copy(), pose_xyt=np.column_stack([xy, se2.wrap_angle(heading)]))


@dataclass(frozen=True, kw_only=True)
class CameraFrames:
    """The camera frames of a simulated drive, as a front end and its scoring see them.

    Attributes:
        t_ns: (F,) frame times.
        pose_xyt: (F, 3) true ``world_T_robot`` at the frames (:func:`poses_at_times`).
        velocity_vw: (F, 2) true ``(v_mps, omega_radps)`` (:func:`velocities_at_times`).
        arc: (F, 2) the odometry's arc ``(ds_m, dtheta_rad)`` from frame ``k - 1`` to ``k``
            (row 0 is zero): the dead-reckoned odometry (:func:`dead_reckoning`, with the
            simulated wheel slip) between the frame times.
    """

    t_ns: IntArray
    pose_xyt: FloatArray
    velocity_vw: FloatArray
    arc: FloatArray


def camera_frames(robot: RobotData, t_ns: ArrayLike) -> CameraFrames:
    """Sample a simulated robot's drive at frame times (poses, motion and odometry arcs).

    Args:
        robot: a simulated robot (groundtruth and odometry).
        t_ns: (F,) frame times within the groundtruth's span.

    Returns:
        The frames.

    Raises:
        ConfigError: a robot without groundtruth.
    """
    if robot.groundtruth is None:
        raise ConfigError(f"robot {robot.name}: camera frames need groundtruth poses")
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    odo = poses_at_times(dead_reckoning(robot), t)
    ds, dth, _ = arc_from_increment(se2.between(odo[:-1], odo[1:]))
    arc = np.concatenate([np.zeros((1, 2)), np.column_stack([ds, dth])])[: t.shape[0]]
    return CameraFrames(
        t_ns=t,
        pose_xyt=poses_at_times(robot.groundtruth, t),
        velocity_vw=velocities_at_times(robot.groundtruth, t),
        arc=arc,
    )


def write_png(path: str | Path, image: ArrayLike) -> None:
    """Write a uint8 (H, W) or (H, W, 3) RGB image as a PNG file (OpenCV, imported lazily)."""
    import cv2

    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write the image {path}")


_WORKER_SCENE: tuple[World, RenderStyle | None, float] | None = None


def _set_worker_scene(world: World, style: RenderStyle | None, max_incidence_deg: float) -> None:
    """Keep the scene of a render worker process (sent once, not with every chunk)."""
    global _WORKER_SCENE
    _WORKER_SCENE = (world, style, max_incidence_deg)


def _worker_chunk(
    camera: PinholeCamera,
    mount: CameraMount,
    poses: FloatArray,
    velocities: FloatArray,
    paths: list[Path],
) -> int:
    """Render and write one chunk in a worker process, in the scene it was given."""
    assert _WORKER_SCENE is not None
    world, style, inc = _WORKER_SCENE
    return _render_and_write(world, camera, mount, style, inc, poses, velocities, paths)


def _render_and_write(
    world: World,
    camera: PinholeCamera,
    mount: CameraMount,
    style: RenderStyle | None,
    max_incidence_deg: float,
    poses: FloatArray,
    velocities: FloatArray,
    paths: list[Path],
) -> int:
    """Render the views at ``poses`` and write them to ``paths`` (one worker's chunk)."""
    for pose, vw, path in zip(poses, velocities, paths, strict=True):
        img = render_view(
            world,
            camera,
            mount,
            pose,
            style=style,
            max_incidence_deg=max_incidence_deg,
            velocity_vw=vw,
        )
        write_png(path, img)
    return len(paths)


def default_workers() -> int:
    """Return the number of CPUs this process may run on (at least 1)."""
    import os

    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


class StreamingRenderer:
    """Render a simulated drive's listed images in worker processes while it is simulated.

    :func:`vslam_fg.sim.simulator.drive` calls the watch of each robot (:meth:`watch`) every
    few hundred ticks with the groundtruth so far and the camera frames taken. Every
    ``every``-th frame (the frames the dataset's image index lists) is sent to a forkserver
    pool, in chunks, once the groundtruth reaches past ``t + half_window_ns`` (so that its
    pose and motion blur are those :func:`render_dataset_images` computes from the whole
    drive: the images are the same, byte for byte). The pool is started at the first chunk,
    so a drive without images costs nothing. :meth:`close` waits for the last image and
    re-raises a worker's error; :meth:`cancel` drops what is not started.

    Args:
        scenario: the scenario being simulated (world, feature model).
        out_root: folder receiving ``<robot>/images/*.png`` (the dataset's ``image_root``).
        style: look of the images.
        workers: render processes (None: one per CPU this process may use).
        chunk: images per task.
        half_window_ns: the motion-blur window of :func:`velocities_at_times`, ns.
    """

    def __init__(
        self,
        scenario: Scenario,
        out_root: str | Path,
        *,
        style: RenderStyle | None = None,
        workers: int | None = None,
        chunk: int = 24,
        half_window_ns: int = 5_000_000,
    ) -> None:
        self._scenario = scenario
        self._root = Path(out_root)
        self._style = style
        self._workers = default_workers() if workers is None else max(1, int(workers))
        self._chunk = max(1, int(chunk))
        self._half_ns = int(half_window_ns)
        self._pool: Any = None
        self._futures: list[Any] = []
        self.written: dict[str, int] = {}

    def watch(self, name: str, camera: PinholeCamera, mount: CameraMount, every: int) -> DriveWatch:
        """Return the watch of one robot's drive, listing every ``every``-th frame (0: none)."""
        state = {"seen": 0}
        pending: list[tuple[int, int]] = []  # (frame index, time)
        self.written.setdefault(name, 0)

        def on_drive(
            t_ns: IntArray, pose_xyt: FloatArray, frame_t_ns: list[int], final: bool
        ) -> None:
            if every <= 0:
                return
            for j in range(state["seen"], len(frame_t_ns)):
                if j % every == 0:
                    pending.append((j, int(frame_t_ns[j])))
            state["seen"] = len(frame_t_ns)
            if final:
                n_ready = len(pending)
            else:
                last = int(t_ns[-1])
                n_ready = sum(1 for _, t in pending if t + self._half_ns < last)
                n_ready -= n_ready % self._chunk
            if n_ready == 0:
                return
            ready, pending[:] = pending[:n_ready], pending[n_ready:]
            traj = Trajectory(t_ns=t_ns, pose_xyt=pose_xyt)
            times = np.array([t for _, t in ready], dtype=np.int64)
            poses = poses_at_times(traj, times)
            vel = velocities_at_times(traj, times, half_window_ns=self._half_ns)
            paths = [self._root / name / image_relpath(j) for j, _ in ready]
            for a in range(0, len(paths), self._chunk):
                b = a + self._chunk
                self._submit(camera, mount, poses[a:b], vel[a:b], paths[a:b])
            self.written[name] += len(paths)

        return on_drive

    def _submit(
        self,
        camera: PinholeCamera,
        mount: CameraMount,
        poses: FloatArray,
        vel: FloatArray,
        paths: list[Path],
    ) -> None:
        inc = self._scenario.features.max_incidence_deg
        world = self._scenario.world
        if self._workers <= 1:
            _render_and_write(world, camera, mount, self._style, inc, poses, vel, paths)
            return
        if self._pool is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(
                max_workers=self._workers,
                mp_context=multiprocessing.get_context("forkserver"),
                initializer=_set_worker_scene,
                initargs=(world, self._style, inc),
            )
        self._futures.append(self._pool.submit(_worker_chunk, camera, mount, poses, vel, paths))

    def close(self) -> dict[str, int]:
        """Wait for every image (re-raising a worker's error); return the count per robot."""
        try:
            for fut in self._futures:
                fut.result()
        finally:
            self.cancel()
        for name, n in self.written.items():
            if n:
                log.info("%s: wrote %d rendered images under %s", name, n, self._root / name)
        return dict(self.written)

    def cancel(self) -> None:
        """Stop the pool, dropping the chunks that have not started."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._futures = []


def render_dataset_images(
    dataset: Dataset,
    scenario: Scenario,
    out_root: str | Path,
    *,
    style: RenderStyle | None = None,
    progress: Callable[[float], None] | None = None,
    workers: int | None = None,
) -> dict[str, int]:
    """Render the images a simulated dataset lists and write them as PNGs.

    For every robot whose ``images`` index is set (``simulate(..., images_every=k)`` or the
    scenario's ``[robots.camera] images_every``), render the view at the groundtruth pose of
    each image time (:func:`poses_at_times`), blurred by the robot's motion at that time
    (:func:`velocities_at_times`), and write it to ``out_root/<robot>/<relpath>``.
    ``out_root`` is then the ``image_root`` of
    :func:`vslam_fg.io.dataset.write_dataset`::

        ds = simulate("office", images_every=10)
        with tempfile.TemporaryDirectory() as tmp:
            render_dataset_images(ds, scenario, tmp)
            write_dataset(ds, folder, image_root=tmp)

    A frame is a pure function of its pose (the noise is seeded by the pose), so the images
    are the same whatever the number of worker processes.

    Args:
        dataset: a simulated dataset (groundtruth and images index per robot).
        scenario: the scenario it was simulated from (world, cameras, feature model).
        out_root: folder receiving ``<robot>/images/*.png``.
        style: look of the images.
        progress: optional callable receiving the completed fraction in [0, 1].
        workers: processes rendering in parallel (None: one per CPU this process may use;
            1: in this process).

    Returns:
        Number of images written per robot name.

    Raises:
        ConfigError: a robot with images but no groundtruth, or not in the scenario.
    """
    root = Path(out_root)
    configs = {r.name: r for r in scenario.robots}
    chunks: list[tuple[PinholeCamera, CameraMount, FloatArray, FloatArray, list[Path]]] = []
    written: dict[str, int] = {}
    chunk = 24
    for name, rd in dataset.robots.items():
        if rd.images is None:
            continue
        if rd.groundtruth is None:
            raise ConfigError(f"robot {name}: images need groundtruth poses to be rendered")
        if name not in configs:
            raise ConfigError(f"robot {name}: not in scenario {scenario.name!r}")
        camera = (
            rd.calibration.camera if rd.calibration.camera is not None else configs[name].camera
        )
        poses = poses_at_times(rd.groundtruth, rd.images.t_ns)
        vel = velocities_at_times(rd.groundtruth, rd.images.t_ns)
        paths = [root / name / rel for rel in rd.images.relpath]
        for a in range(0, len(paths), chunk):
            chunks.append(
                (
                    camera,
                    rd.calibration.mount,
                    poses[a : a + chunk],
                    vel[a : a + chunk],
                    paths[a : a + chunk],
                )
            )
        written[name] = len(paths)
    total = sum(len(c[4]) for c in chunks)
    n_workers = default_workers() if workers is None else max(1, int(workers))
    n_workers = min(n_workers, len(chunks))
    inc = scenario.features.max_incidence_deg
    done = 0
    if n_workers <= 1:
        for camera, mount, poses, vel, paths in chunks:
            done += _render_and_write(scenario.world, camera, mount, style, inc, poses, vel, paths)
            if progress is not None and total:
                progress(done / total)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # a fresh interpreter per worker (not fork: the parent may hold threads and locks)
        ctx = multiprocessing.get_context("forkserver")
        with ProcessPoolExecutor(
            max_workers=n_workers,
            mp_context=ctx,
            initializer=_set_worker_scene,
            initargs=(scenario.world, style, inc),
        ) as pool:
            futures = [pool.submit(_worker_chunk, *c) for c in chunks]
            for fut in as_completed(futures):
                done += fut.result()
                if progress is not None and total:
                    progress(done / total)
    for name, n in written.items():
        log.info("%s: wrote %d rendered images under %s", name, n, root / name)
    if progress is not None:
        progress(1.0)
    return written
