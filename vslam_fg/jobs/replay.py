"""The replay job behind ``vslam-fg replay``: read, run every back end, score, write, plot.

This is the callable API between the library and the CLI (``replay_job(...) -> dict``); in
its run folder (:class:`~vslam_fg.jobs.common.RunFolder`: refused if it holds a run and
``force`` is not given; ``run.json`` says whether the run completed) it writes
``<estimator>/<robot>.tum`` (online), ``<estimator>/<robot>_smoothed.tum``, ``metrics.json``,
``config.toml`` and the figures. Where the estimators start at the first groundtruth pose
(``known_start``), ``metrics.json`` says so under ``frame``.

The front end (``frontend``) is per robot ``features`` (the recorded observations) or
``images`` (:class:`~vslam_fg.pipeline.frontend.ImageFrontEnd`: the tracker on the image
files; its track ids are the landmark ids). On the images path the tracker runs once per
robot, inside the first estimator's loop; the next estimators get the same tracked
observations (the tracker is deterministic for a seed, so running it again would give the
same ones). Groundtruth (``tracks.csv``, ``landmarks.csv``, ``groundtruth.csv``) is used only
for scoring: on the images path the landmarks are not scored (the tracks have no
association to the true landmarks), and ``metrics.json`` says which front end ran, with the
tracker's counters, under ``frontend``. A map saved from the images path (``map_out``) holds
the tracker's observations as keyframe features and each track's ORB descriptor as its
landmark's appearance. With a map to localise in (``map_in``), the images path runs
:class:`~vslam_fg.pipeline.frontend.MapFrontEnd` per estimator (its gate is that estimator's
pose): the tracks are re-identified as the map's landmarks, and ``metrics.json`` gives its
counters under ``frontend.<robot>.reid.<estimator>``.
"""

from __future__ import annotations

import dataclasses
import logging
import platform
from collections.abc import Iterator
from concurrent.futures import Executor, Future
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np

from vslam_fg.config import to_table
from vslam_fg.errors import ConfigError, VslamError
from vslam_fg.estimation.base import Estimator
from vslam_fg.files import atomic_write_bytes, write_json
from vslam_fg.io.formats import Format, read_any
from vslam_fg.jobs.common import ProgressFactory, RunFolder, git_hash, peak_rss_mb
from vslam_fg.maps import FeatureMap
from vslam_fg.models.odometry import OdometrySteps
from vslam_fg.pipeline.evaluate import evaluate, is_known_map
from vslam_fg.pipeline.events import Sighting
from vslam_fg.pipeline.frontend import (
    ImageFrontEnd,
    MapFrontEnd,
    choose_frontend,
    feature_stream_of,
    reidentifier_of,
)
from vslam_fg.pipeline.loop import FrontEnd, Recorder
from vslam_fg.pipeline.navigation import KnownLandmarks
from vslam_fg.pipeline.recorders import RerunRecorder
from vslam_fg.pipeline.replay import RunRecord, run_estimator
from vslam_fg.pipeline.setup import (
    ReplayConfig,
    image_frames,
    make_estimator,
    observations,
    odometry_steps,
    truncate,
)
from vslam_fg.records import Dataset, Landmarks, RobotData

log = logging.getLogger(__name__)


def image_root(folder: Path, dataset: Dataset, robot: RobotData) -> Path:
    """The folder a robot's image paths are relative to (KITTI: the sequence folder)."""
    root = dataset.meta.get("image_root")
    return Path(root) if root else Path(folder) / robot.name


#: the back ends whose run may make the maps (``map_out``): always run in this process
SMOOTHERS = ("isam2", "batch")


def _kept_here(estimators: list[str]) -> set[str]:
    """The estimators run in this process when the others go to a pool: the first one, and
    the first smoother (the maker of the maps, whose graph ``map_out`` reads)."""
    if not estimators:
        return set()
    return {estimators[0], next((e for e in estimators if e in SMOOTHERS), estimators[0])}


def replay_in_worker(
    est_name: str,
    rd: RobotData,
    steps: OdometrySteps,
    obs: list[Sighting],
    config: ReplayConfig,
    landmarks: Landmarks | None,
    key_robot: int | None,
    known_id: np.ndarray | None,
) -> tuple[RunRecord, int | None]:
    """One estimator's run on recorded features, in a worker process (``replay_job(pool=)``).

    Returns:
        The run's record and the estimator's rebuild count (None if it has none).
    """
    est = make_estimator(est_name, rd, config, landmarks, robot_index=key_robot)
    front = KnownLandmarks(known_id) if known_id is not None else None
    rec = run_estimator(est, rd.name, steps, obs, front_end=front)
    return rec, getattr(est, "rebuilds", None)


def _iter_runs(
    dataset: Dataset,
    folder: Path,
    robots: list[str],
    estimators: list[str],
    config: ReplayConfig,
    max_seconds: float | None,
    progress: ProgressFactory | None,
    known: Landmarks | None = None,
    rerun: RerunRecorder | None = None,
    frontend: str = "auto",
    seed: int = 0,
    frontends: dict[str, dict[str, Any]] | None = None,
    appearances: dict[str, dict[int, np.ndarray]] | None = None,
    map_features: FeatureMap | None = None,
    pool: Executor | None = None,
) -> Iterator[tuple[str, RobotData, RunRecord, Estimator | None, int | None, int | None]]:
    ahead: dict[tuple[str, str], Future[tuple[RunRecord, int | None]]] = {}
    if pool is not None and rerun is None:
        # recorded features: the runs are independent; every robot's others go to the pool now
        here = _kept_here(estimators)
        for r_index, robot_name in enumerate(robots):
            rd = dataset.robots[robot_name]
            if choose_frontend(frontend, rd) != "features":
                continue
            if max_seconds is not None:
                rd = truncate(rd, max_seconds)
            for est_name in estimators:
                if est_name not in here:
                    ahead[robot_name, est_name] = pool.submit(
                        replay_in_worker,
                        est_name,
                        rd,
                        odometry_steps(rd, config),
                        list(observations(rd)),
                        config,
                        known if known is not None else dataset.landmarks,
                        r_index if len(robots) > 1 else None,
                        None if known is None else known.id,
                    )
    for r_index, robot_name in enumerate(robots):
        rd = dataset.robots[robot_name]
        if max_seconds is not None:
            rd = truncate(rd, max_seconds)
        steps = odometry_steps(rd, config)
        kind = choose_frontend(frontend, rd)
        tracker: ImageFrontEnd | None = None
        obs: list[Sighting]
        cam = rd.calibration.camera
        if kind == "images":
            obs = list(image_frames(rd, image_root(folder, dataset, rd)))
            if cam is None:
                raise ConfigError(f"robot {robot_name}: the images path needs a camera")
            tracker = ImageFrontEnd(
                cam, rd.calibration.mount, config.tracker, np.random.default_rng(seed)
            )
        else:
            obs = list(observations(rd))
        tracked: list[Sighting] | None = None
        reid_stats: dict[str, Any] = {}
        key_robot = r_index if len(robots) > 1 else None
        for est_name in estimators:
            if (robot_name, est_name) in ahead:
                ctx = progress(f"{est_name} {robot_name}") if progress else nullcontext(None)
                with ctx as bar:
                    rec, rebuilds = ahead.pop((robot_name, est_name)).result()
                    if bar is not None:
                        bar(1.0)
                yield robot_name, rd, rec, None, key_robot, rebuilds
                continue
            landmarks = known if known is not None else dataset.landmarks
            on_map = kind == "images" and map_features is not None
            if kind == "images" and not on_map:
                landmarks = None  # the tracks' ids are not the dataset's landmark ids
            est = make_estimator(est_name, rd, config, landmarks, robot_index=key_robot)
            front: FrontEnd | None = KnownLandmarks(known.id) if known is not None else None
            run_obs = obs
            map_front: MapFrontEnd | None = None
            if on_map:
                # the observations depend on the estimator's pose (the gate): track again
                assert map_features is not None and cam is not None
                map_front = MapFrontEnd(
                    ImageFrontEnd(
                        cam, rd.calibration.mount, config.tracker, np.random.default_rng(seed)
                    ),
                    reidentifier_of(map_features, cam, rd.calibration.mount, seed=seed),
                    est.pose,
                )
                front = map_front
            elif tracker is not None:
                if tracked is None:
                    front = tracker
                else:
                    run_obs = tracked
            ctx = progress(f"{est_name} {robot_name}") if progress else nullcontext(None)
            recs: list[Recorder] = []
            if rerun is not None:
                rerun.follow(f"{robot_name}/{est_name}")
                recs.append(rerun)
            with ctx as bar:
                rec = run_estimator(
                    est, robot_name, steps, run_obs, progress=bar, front_end=front, recorders=recs
                )
            if map_front is not None:
                reid_stats[est_name] = dataclasses.asdict(map_front.stats())
                if tracker is not None and not tracker.produced:
                    tracker = map_front.images
                rd_run = dataclasses.replace(
                    rd, features=feature_stream_of(map_front.produced), track_truth=None
                )
                yield robot_name, rd_run, rec, est, key_robot, getattr(est, "rebuilds", None)
                continue
            if tracker is not None and tracked is None:
                tracked = list(tracker.produced)
                # what the estimators saw: the tracker's observations, no track truth
                rd = dataclasses.replace(
                    rd, features=feature_stream_of(tracker.produced), track_truth=None
                )
                if appearances is not None:
                    appearances[robot_name] = dict(tracker.descriptors)
            yield robot_name, rd, rec, est, key_robot, getattr(est, "rebuilds", None)
        if frontends is not None:
            doc: dict[str, Any] = {"kind": kind}
            if tracker is not None:
                doc["tracker"] = dataclasses.asdict(tracker.stats())
                doc["tracker"]["descriptors_kept"] = len(tracker.descriptors)
                doc["tracker_seed"] = seed
                doc["scoring"] = (
                    "groundtruth poses only; the landmarks are not scored (tracker ids have no "
                    "association to the true landmarks)"
                )
            if reid_stats:
                doc["reid"] = reid_stats
                doc["scoring"] = (
                    "groundtruth poses only; the tracks are re-identified as the map's "
                    "landmarks (ids of the map, not of the dataset)"
                )
            frontends[robot_name] = doc


def _check_images_path(
    dataset: Dataset,
    names: list[str],
    frontend: str,
    estimators: list[str],
    config: ReplayConfig,
    *,
    map_in: str | Path | None,
) -> bool:
    """Resolve the front end of every robot; refuse what the images path cannot do yet."""
    kinds = [choose_frontend(frontend, dataset.robots[r]) for r in names]
    if "images" not in kinds:
        return False
    if map_in is not None:
        return True  # localisation in the map: the tracks are re-identified as its landmarks
    if config.known_landmarks:
        raise ConfigError(
            "--known-landmarks with --frontend images: the tracks' ids are not the dataset's "
            "landmark ids"
        )
    if "lms" in estimators:
        raise ConfigError("lms with --frontend images: lms needs known landmarks")
    return True


def replay_job(
    folder: str | Path,
    estimators: list[str],
    out: str | Path,
    config: ReplayConfig,
    *,
    fmt: Format = "auto",
    robots: list[str] | None = None,
    max_seconds: float | None = None,
    rate_hz: float | None = None,
    plots: bool = True,
    progress: ProgressFactory | None = None,
    map_out: str | Path | None = None,
    map_in: str | Path | None = None,
    rerun: str | Path | None = None,
    force: bool = False,
    command: str = "vslam-fg replay",
    frontend: str = "auto",
    seed: int = 0,
    pool: Executor | None = None,
) -> dict[str, Any]:
    """Replay a dataset through each chosen back end and write trajectories, metrics and plots.

    Args:
        folder: dataset folder.
        estimators: back-end names (see :data:`vslam_fg.pipeline.setup.ESTIMATORS`).
        out: output folder (a new one, or one an earlier vslam-fg run wrote, with ``force``).
        config: the replay configuration.
        fmt: dataset format, or ``auto`` to detect it from the folder.
        robots: the robots to replay (all if None).
        max_seconds: replay only the first seconds of each robot.
        rate_hz: score trajectories and NEES at this rate (None: at every odometry time).
        plots: write the figures.
        progress: factory of progress-bar contexts, one per (estimator, robot) run.
        map_out: save the maps built by the first smoother (isam2 or batch) here; with
            several robots, one file per robot (``<stem>_<robot><suffix>``).
        map_in: localise in this saved map: its landmarks are the known landmarks (not the
            dataset's groundtruth), and only observations of them reach the estimators.
        rerun: write a Rerun log of every run here (``.rrd``; needs the rerun extra).
        force: replace an output folder (and map files) an earlier run wrote.
        command: the command line, for ``run.json``.
        frontend: ``features`` (the recorded observations), ``images`` (the tracker on the
            image files) or ``auto`` (per robot: features when recorded, else images).
        seed: seed of the tracker's RANSAC (the images path).
        pool: run the estimators on recorded features in its worker processes, beside the
            first one and the maker of the maps (which run here), and draw the figures there
            while the maps are saved; the records are the same, only the wall-clock figures
            differ. None: one after the other, here.

    Returns:
        The content of ``metrics.json``.
    """
    import tomli_w

    from vslam_fg.io.dataset import check_robot_names
    from vslam_fg.io.mrclam import robot_names
    from vslam_fg.io.tum import write_tum

    run = RunFolder(out, command=command, force=force, inputs=(Path(folder),))
    run.check()
    if robots is not None:
        robots = check_robot_names(robots, robot_names(folder, fmt), where=str(folder))
    dataset, report = read_any(folder, fmt)
    names = robots or list(dataset.robots)
    images_path = _check_images_path(dataset, names, frontend, estimators, config, map_in=map_in)
    known = None
    map_features = None
    if map_in is not None:
        from vslam_fg.maps import load_maps

        maps_in = load_maps(Path(map_in))
        map_features = maps_in.features
        known = Landmarks(id=maps_in.features.ids.copy(), xyz_m=maps_in.features.xyz_m.copy())
        config = dataclasses.replace(config, known_landmarks=True)
    map_paths = (
        {r: map_path_of(Path(map_out), r, len(names)) for r in names} if map_out is not None else {}
    )
    for p in map_paths.values():
        check_map_out(p, force=force, inputs=(Path(folder), run.path))
    results: dict[str, dict[str, Any]] = {e: {} for e in estimators}
    figures_input: dict[str, list[tuple[RobotData, RunRecord]]] = {r: [] for r in names}
    maps_written: dict[str, Any] = {}
    frontends: dict[str, dict[str, Any]] = {}
    appearances: dict[str, dict[int, np.ndarray]] = {}
    with run:
        live = RerunRecorder(Path(rerun)) if rerun is not None else None
        runs = _iter_runs(
            dataset,
            Path(folder),
            names,
            estimators,
            config,
            max_seconds,
            progress,
            known,
            live,
            frontend=frontend,
            seed=seed,
            frontends=frontends,
            appearances=appearances,
            map_features=map_features,
            pool=pool,
        )
        map_makers: dict[str, tuple[RobotData, RunRecord, Estimator, int | None]] = {}

        def save_maps_of(robot_name: str) -> None:
            rd_m, rec_m, est_m, key_m = map_makers[robot_name]
            maps_written[robot_name] = _save_maps(
                map_paths[robot_name],
                rd_m,
                rec_m,
                est_m,
                key_m,
                image_root(Path(folder), dataset, rd_m),
                appearances.get(robot_name),
            )

        for robot_name, rd, rec, est, key_robot, rebuilds in runs:
            if robot_name in map_paths and robot_name not in map_makers and rec.smoothed:
                assert est is not None  # the maker of the maps runs in this process
                map_makers[robot_name] = (rd, rec, est, key_robot)
                if pool is None:  # else after the runs, beside the figures
                    save_maps_of(robot_name)
            write_tum(rec.online, run.file(f"{rec.estimator}/{robot_name}.tum"))
            if rec.smoothed is not None:
                write_tum(rec.smoothed, run.file(f"{rec.estimator}/{robot_name}_smoothed.tum"))
            on_images = choose_frontend(frontend, rd) == "images"
            scores = evaluate(
                rec,
                dataclasses.replace(rd, track_truth=None) if on_images else rd,
                None if on_images else dataset.landmarks,
                rate_hz=rate_hz,
                known_start=config.known_start,
            )
            scores["peak_rss_mb"] = peak_rss_mb()
            if rebuilds is not None:
                scores["rebuilds"] = rebuilds
            results[rec.estimator][robot_name] = scores
            figures_input[robot_name].append((rd, rec))
            log.info("%s %s: done in %.1f s", rec.estimator, robot_name, rec.wall_s)
        plotting: Future[list[Path]] | None = None
        if plots and pool is not None:
            plotting = pool.submit(
                _plot, run.path, dataset, figures_input, skip_landmarks=images_path
            )
        for robot_name in map_makers:
            if robot_name not in maps_written:
                save_maps_of(robot_name)
        map_makers.clear()
        has_truth = any(dataset.robots[r].groundtruth is not None for r in names)
        metrics_doc: dict[str, Any] = {
            "dataset": str(folder),
            "dataset_name": dataset.name,
            "reader": report,
            "estimators": estimators,
            "robots": names,
            "frame": (
                "the first groundtruth pose of each robot (known_start): the estimators start "
                "there, so raw ATE measures drift from a known start"
                if config.known_start and has_truth
                else "each robot's own start (the origin): compare with the aligned ATE"
            ),
            "max_seconds": max_seconds,
            "score_rate_hz": rate_hz,
            "git": git_hash(),
            "python": platform.python_version(),
            "results": results,
            "summary": _summaries(results),
            "maps": maps_written,
            "localised_in_map": str(map_in) if map_in is not None else None,
            "frontend": frontends,
        }
        if report.get("format") == "kitti":
            metrics_doc["kitti"] = (
                "the planar pose (groundtruth) is KITTI's camera pose projected on the road "
                "plane; the odometry is NOT measured: it is made from that groundtruth by "
                "differencing consecutive poses plus seeded noise ("
                + str(report.get("odometry", ""))
                + ")"
            )
        atomic_write_bytes(
            run.file("config.toml"), tomli_w.dumps(_toml_safe(to_table(config))).encode()
        )
        if plots:
            figs = (
                plotting.result()
                if plotting is not None
                else _plot(run.path, dataset, figures_input, skip_landmarks=images_path)
            )
            for f in figs:
                run.add(f)
            metrics_doc["figures"] = [str(p) for p in figs]
        write_json(run.file("metrics.json"), metrics_doc)
        if live is not None:
            live.close()
    return metrics_doc


def map_path_of(map_out: Path, robot: str, n_robots: int) -> Path:
    """Return where the map of one robot goes: ``map_out``, or ``<stem>_<robot><suffix>``."""
    return (
        map_out if n_robots == 1 else map_out.with_name(f"{map_out.stem}_{robot}{map_out.suffix}")
    )


def check_map_out(path: Path, *, force: bool, inputs: tuple[Path, ...] = ()) -> None:
    """Refuse a map output that would overwrite a file not meant to be replaced.

    An existing file is replaced only with ``force``, and only if it is a map file (it starts
    with the map format's magic); a folder, a path under a file, or a path inside an input is
    refused.

    Raises:
        ConfigError: naming the path and the reason.
    """
    from vslam_fg.maps.codec import MAGIC

    p = Path(path)
    for parent in p.parents:
        if parent.exists() and not parent.is_dir():
            raise ConfigError(f"--map-out {p}: {parent} is a file, not a folder")
    if p.is_dir():
        raise ConfigError(
            f"--map-out {p}: is a folder; give a file name such as {p / 'map.vsfgmap'}"
        )
    res = p.resolve()
    for inp in inputs:
        src = inp.resolve()
        if res == src or src in res.parents:
            raise ConfigError(f"--map-out {p}: is inside {inp}")
    if p.exists() and not p.is_file():
        raise ConfigError(f"--map-out {p}: exists and is not a regular file")
    if p.exists():
        try:
            with p.open("rb") as f:
                head = f.read(len(MAGIC))
        except OSError as exc:
            raise ConfigError(
                f"--map-out {p}: cannot read the existing file: {exc.strerror}"
            ) from None
        if head != MAGIC:
            raise ConfigError(f"--map-out {p}: exists and is not a vslam-fg map; not replaced")
        if not force:
            raise ConfigError(f"--map-out {p}: exists; give --force to replace it")


def _save_maps(
    path: Path,
    rd: RobotData,
    rec: RunRecord,
    est: Estimator,
    key_robot: int | None,
    robot_dir: Path,
    appearance_of: dict[int, np.ndarray] | None = None,
) -> dict[str, Any]:
    """Build and save the maps of one robot from a smoother's run.

    On the images path ``rd.features`` is the tracker's output and ``appearance_of`` its ORB
    descriptors (each landmark's appearance in the feature map).
    """
    from vslam_fg.maps import map_info, save_maps
    from vslam_fg.pipeline.mapping import map_from_run

    maps, report = map_from_run(
        rd,
        rec,
        est,
        robot_index=key_robot,
        robot_dir=robot_dir if rd.images is not None else None,
        appearance_of=appearance_of,
    )
    save_maps(path, maps)
    return {"path": str(path), "estimator": rec.estimator, **report, "info": map_info(maps)}


def _summaries(results: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Mean figures over robots, per estimator."""
    out: dict[str, Any] = {}
    for est, per_robot in results.items():
        if not per_robot:
            continue
        rows = list(per_robot.values())

        def mean_of(*path: str, rows: list[dict[str, Any]] = rows) -> float | None:
            vals = []
            for r in rows:
                v: Any = r
                for p in path:
                    v = v.get(p) if isinstance(v, dict) else None
                if isinstance(v, int | float):
                    vals.append(float(v))
            return float(np.mean(vals)) if vals else None

        out[est] = {
            "online_ate_aligned_rmse_m": mean_of("online", "aligned", "rmse_m"),
            "online_ate_raw_rmse_m": mean_of("online", "raw", "rmse_m"),
            "smoothed_ate_aligned_rmse_m": mean_of("smoothed", "aligned", "rmse_m"),
            "smoothed_ate_raw_rmse_m": mean_of("smoothed", "raw", "rmse_m"),
            "final_error_m": mean_of("online", "raw", "final_m"),
            "nees_mean": mean_of("nees", "mean"),
            "nees_inside_95": mean_of("nees", "inside_95"),
            "landmark_rmse_m": mean_of("landmarks", "rmse_m"),
            "time_per_observation_step_median_ms": mean_of(
                "time_per_observation_step", "median_ms"
            ),
            "realtime_factor": mean_of("realtime_factor"),
        }
    return out


def _plot(
    out_dir: Path,
    dataset: Dataset,
    runs: dict[str, list[tuple[RobotData, RunRecord]]],
    *,
    skip_landmarks: bool = False,
) -> list[Path]:
    from vslam_fg.plots.figures import save_replay_figures

    paths: list[Path] = []
    walls = None
    world_name = dataset.meta.get("world")
    if world_name:
        try:
            from vslam_fg.sim.world import load_world

            walls = load_world(world_name).walls_xy_m
        except VslamError:  # the walls are decoration only
            walls = None
    for robot_name, recs in runs.items():
        if not recs:
            continue
        rd = recs[0][0]
        pairs = [] if skip_landmarks else _landmark_pairs(recs, rd, dataset.landmarks)
        paths += save_replay_figures(
            out_dir,
            robot_name,
            rd.groundtruth,
            [(rec.estimator, rec.online, rec.online_cov, rec.smoothed) for _, rec in recs],
            pairs,
            walls,
        )
    return paths


def _landmark_pairs(
    recs: list[tuple[RobotData, RunRecord]], rd: RobotData, truth: Landmarks | None
) -> list[tuple[str, np.ndarray, np.ndarray]]:
    if truth is None:
        return []
    pos = {int(i): k for k, i in enumerate(truth.id.tolist())}
    lut = (
        dict(zip(rd.track_truth[:, 0].tolist(), rd.track_truth[:, 1].tolist(), strict=True))
        if rd.track_truth is not None
        else {}
    )
    out = []
    for _, rec in recs:
        if rec.landmarks.id.shape[0] == 0 or is_known_map(rec.landmarks):
            continue
        ids = [lut.get(int(i), int(i)) for i in rec.landmarks.id.tolist()]
        rows = [k for k, i in enumerate(ids) if i in pos]
        if not rows:
            continue
        est = rec.landmarks.xyz_m[rows]
        tru = truth.xyz_m[[pos[ids[k]] for k in rows]]
        out.append((rec.estimator, est, tru))
    return out


def _toml_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _toml_safe(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list):
        return [_toml_safe(v) for v in obj]
    return obj
