"""The whole ``vslam-fg demo``: explore and map the office, then servo to two goals.

:func:`demo_job` runs, in order, and times each stage:

1. **simulate** the scenario's route (the image-based exploration strokes by default) with
   rendered images every ``images_every`` camera frames and write the dataset
   (:func:`vslam_fg.jobs.simulate.simulate_and_write`);
2. **map**: replay it through iSAM2 and dead reckoning with metrics and figures, saving the
   feature and topological maps (:func:`vslam_fg.jobs.replay.replay_job` with ``map_out``;
   the landmarks the estimator judges outliers are left out of the map);
3. **navigate** from the start pose with iSAM2 in the loop, in localisation mode on the saved
   map, to one *mapped* goal (a keyframe of the map) and one *unmapped* goal (a free pose
   offset from a keyframe, reached through a virtual image, Sec. IV of the paper), chosen by
   :func:`vslam_fg.pipeline.demo.choose_demo_goals`;
4. **figures**: the paper's Figs. 7-9 analogues (:mod:`vslam_fg.plots.servo`) -- the image
   grabbed at the goal's keyframe D, the virtual image at the unmapped goal with the
   reprojected features and the alpha set, the final servoed real images with the goal
   features overlaid -- the top view of every trajectory, and a GIF of the drive
   (:mod:`vslam_fg.plots.animate`).

A figure worker process (:func:`_figure_worker`) takes what needs nothing more of the run:
the overview, the dead-reckoning replay and the replay's figures beside iSAM2, half of the
GIF's views and the GIF beside Figs. 7-9. The outputs are those of one process.

The images of the figures and the GIF are rendered from the recorded true poses
(:func:`vslam_fg.sim.render.render_frame` is deterministic): they are what the simulated
camera saw, without its pixel noise. Groundtruth appears only in scores and figures.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vslam_fg.control.virtual import virtual_image
from vslam_fg.files import to_jsonable, write_json
from vslam_fg.jobs.common import ProgressFactory, RunFolder, git_hash, no_progress
from vslam_fg.maps.mapset import MapSet
from vslam_fg.pipeline.demo import DemoParams, GoalRun, choose_demo_goals, drive_goals_recorded
from vslam_fg.pipeline.goals import GoalSpec, summarise
from vslam_fg.pipeline.mapping import keyframe_truth
from vslam_fg.plots.animate import DriveFrames
from vslam_fg.plots.servo import CameraShot, GoalViews
from vslam_fg.sim.scenario import Scenario

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
Progress = Callable[[float], None]


def camera_shot(
    scenario: Scenario, world_T_robot: ArrayLike, *, robot_index: int = 0
) -> CameraShot:
    """Render the colour view of a robot's camera at a true pose, with its landmarks."""
    from vslam_fg.sim.render import render_frame

    robot = scenario.robots[robot_index]
    pose = np.asarray(world_T_robot, np.float64).reshape(3).copy()
    fr = render_frame(
        scenario.world,
        robot.camera,
        robot.mount,
        pose,
        max_incidence_deg=scenario.features.max_incidence_deg,
        with_rgb=True,
    )
    assert fr.rgb is not None
    ids = scenario.world.feature_id[fr.landmark_idx].astype(np.int64)
    return CameraShot(world_T_robot=pose, rgb=fr.rgb, landmark_id=ids, uv_px=fr.uv_px.copy())


def goal_views(
    scenario: Scenario,
    maps: MapSet,
    truth: dict[int, FloatArray],
    run: GoalRun,
    *,
    robot_index: int = 0,
) -> GoalViews | None:
    """Assemble the Figs. 7-9 data of one driven goal (None when it was not driven).

    Args:
        scenario: the scenario (world, camera).
        maps: the maps the robot navigated on.
        truth: each keyframe's groundtruth pose (where D's image was grabbed).
        run: the driven goal.
        robot_index: which robot.
    """
    if run.result is None or not run.subgoals:
        return None
    robot = scenario.robots[robot_index]
    rec = run.record
    d_key = int(run.goal.key) if run.goal.key is not None else int(rec["keyframe_d"])
    kf = maps.topo.keyframe(d_key)
    grabbed = camera_shot(scenario, truth.get(d_key, kf.pose_xyt), robot_index=robot_index)
    final_sub = run.subgoals[-1]
    goal_xyt = np.asarray(run.goal.world_T_goal, np.float64)
    if run.goal.key is not None:
        sel = np.isin(kf.landmark_id, final_sub.landmark_id)
        goal_id, goal_uv = kf.landmark_id[sel], kf.uv_px[sel]
        virtual_id, virtual_uv = np.zeros(0, np.int64), np.zeros((0, 2))
    else:
        xyz_v = maps.features.xyz_m[maps.features.rows_of(run.virtual_id)]
        virtual_id = run.virtual_id
        virtual_uv, _ = virtual_image(robot.camera, robot.mount, goal_xyt, xyz_v)
        goal_id = final_sub.landmark_id.copy()
        xyz_g = maps.features.xyz_m[maps.features.rows_of(goal_id)]
        goal_uv, _ = virtual_image(robot.camera, robot.mount, goal_xyt, xyz_g)
    final = camera_shot(scenario, run.true_xyt[-1], robot_index=robot_index)
    return GoalViews(
        mapped=run.goal.key is not None,
        status=str(rec["status"]),
        world_T_goal=goal_xyt.copy(),
        keyframe_d=d_key,
        grabbed=grabbed,
        grabbed_id=kf.landmark_id.copy(),
        grabbed_uv_px=kf.uv_px.copy(),
        alpha_id=run.alpha_id.copy(),
        virtual_id=np.asarray(virtual_id, np.int64),
        virtual_uv_px=np.asarray(virtual_uv, np.float64).reshape(-1, 2),
        goal_id=np.asarray(goal_id, np.int64),
        goal_uv_px=np.asarray(goal_uv, np.float64).reshape(-1, 2),
        final=final,
        final_error_m=float(rec["final_error_m"]),
        final_heading_error_deg=float(rec["final_heading_error_deg"]),
    )


@dataclasses.dataclass(frozen=True, kw_only=True)
class DrivePath:
    """What the drive animation needs of one goal's drive (a light, picklable GoalRun).

    Attributes:
        goal: the goal.
        t_ns: (T,) times of the true path, ns.
        true_xyt: (T, 3) true ``world_T_robot`` over the drive.
    """

    goal: GoalSpec
    t_ns: IntArray
    true_xyt: FloatArray

    @staticmethod
    def of(run: GoalRun) -> DrivePath:
        """The path of a driven goal."""
        return DrivePath(goal=run.goal, t_ns=run.t_ns, true_xyt=run.true_xyt)


def drive_frames(
    scenario: Scenario,
    runs: Sequence[GoalRun | DrivePath],
    *,
    n_frames: int,
    image_stride: int = 2,
    robot_index: int = 0,
    images: NDArray[np.uint8] | None = None,
) -> DriveFrames:
    """Sample the recorded drive uniformly in time and render the camera view of each frame.

    The last frame is the end of the drive (the final servoed pose). ``images``: the views
    at :func:`drive_frame_poses`, already rendered (:func:`render_drive_views`).
    """
    t_all, x_all, g_all, pick = _drive_samples(runs, n_frames)
    if images is None:
        images = render_drive_views(
            scenario, x_all[pick], image_stride=image_stride, robot_index=robot_index
        )
    return DriveFrames(
        t_s=(t_all[pick] - t_all[0]).astype(np.float64) * 1e-9,
        world_T_robot=x_all[pick].copy(),
        goal_index=g_all[pick],
        images=np.asarray(images, np.uint8),
        path_xyt=x_all.copy(),
        path_index=pick.copy(),
        goals_xyt=np.stack([np.asarray(r.goal.world_T_goal, np.float64) for r in runs]),
        goal_mapped=np.array([r.goal.key is not None for r in runs], dtype=np.bool_),
    )


def _drive_samples(
    runs: Sequence[GoalRun | DrivePath], n_frames: int
) -> tuple[IntArray, FloatArray, IntArray, IntArray]:
    ts = [r.t_ns for r in runs]
    xs = [r.true_xyt for r in runs]
    t_all = np.concatenate(ts) if ts else np.zeros(1, np.int64)
    x_all = np.concatenate(xs) if xs else np.zeros((1, 3))
    g_all = np.concatenate([np.full(t.shape[0], i, np.int64) for i, t in enumerate(ts)])
    pick = np.unique(np.linspace(0, t_all.shape[0] - 1, n_frames).round().astype(np.int64))
    return t_all, x_all, g_all, pick


def drive_frame_poses(runs: Sequence[GoalRun | DrivePath], n_frames: int) -> FloatArray:
    """The true poses of the animation's frames, (F, 3) (see :func:`drive_frames`)."""
    _, x_all, _, pick = _drive_samples(runs, n_frames)
    return np.asarray(x_all[pick], np.float64)


def render_drive_views(
    scenario: Scenario, poses_xyt: FloatArray, *, image_stride: int = 2, robot_index: int = 0
) -> NDArray[np.uint8]:
    """Render the colour camera view at each pose, keeping every ``image_stride``-th pixel."""
    from vslam_fg.sim.render import render_view_rgb

    robot = scenario.robots[robot_index]
    s = int(image_stride)
    views = [
        render_view_rgb(
            scenario.world,
            robot.camera,
            robot.mount,
            pose,
            max_incidence_deg=scenario.features.max_incidence_deg,
        )[::s, ::s]
        for pose in np.asarray(poses_xyt, np.float64).reshape(-1, 3)
    ]
    return np.stack(views).astype(np.uint8)


def demo_job(
    *,
    scenario: str | Path | Scenario = "office",
    seed: int | None = 0,
    out: Path,
    images_every: int | None = 15,
    bars: ProgressFactory = no_progress,
    params: DemoParams | None = None,
    driver: Literal["explore", "waypoint"] | None = "explore",
    force: bool = False,
    command: str = "vslam-fg demo",
) -> dict[str, Any]:
    """Run the whole demo (module docstring) and return its summary (also ``out/demo.json``).

    Writes ``out/dataset/``, ``out/overview.png``, ``out/replay/`` (TUM trajectories,
    ``metrics.json``, figures), ``out/<scenario>.vsfgmap`` (the maps, as explored), and
    ``out/navigation/``: ``navigation.json`` (goal records), ``fig7_grabbed.png``,
    ``fig8_virtual.png``, ``fig9_servoed.png``, ``trajectory.png`` and ``drive.gif``.

    Args:
        scenario: a scenario, built-in name or TOML path.
        seed: seed of the simulation and the navigation (None: the scenario's).
        out: output folder.
        images_every: render every k-th camera frame of the mapping drive (map thumbnails).
        bars: progress-bar factory.
        params: goals, navigation and animation parameters.
        driver: how the mapping drive covers the route: ``"explore"``, the image-based
            back-and-forth exploration (:mod:`vslam_fg.control.explore`), ``"waypoint"``,
            the plain waypoint follower; None: the scenario's setting.
        force: replace an output folder an earlier demo wrote.
        command: the command line, for ``run.json``.

    Returns:
        The summary: paths, estimator scores, goal records and figure checks.
    """
    from vslam_fg.sim.scenario import load_scenario

    dp = params or DemoParams()
    t0 = time.perf_counter()
    c0 = time.process_time()
    out = Path(out)
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    with RunFolder(out, command=command, force=force) as run, _figure_worker() as figures:
        return _demo(run, sc, seed, images_every, bars, dp, driver, t0, c0, figures)


@contextlib.contextmanager
def _figure_worker() -> Iterator[Executor]:
    """One worker process for the figures that need nothing more of the run (forkserver).

    The worker starts with its first task, the overview, at the start of the map stage
    (while the simulation runs, its renderers have the second core), and draws the overview,
    replays dead reckoning and draws the replay's figures beside iSAM2, then renders half of
    the GIF's views and draws the GIF beside Figs. 7-9.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("forkserver"))
    try:
        yield pool
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _demo(
    run: RunFolder,
    sc: Scenario,
    seed: int | None,
    images_every: int | None,
    bars: ProgressFactory,
    dp: DemoParams,
    driver: Literal["explore", "waypoint"] | None,
    t0: float,
    c0: float,
    worker: Executor,
) -> dict[str, Any]:
    from vslam_fg.jobs.replay import replay_job
    from vslam_fg.jobs.simulate import simulate_and_write
    from vslam_fg.maps import load_maps
    from vslam_fg.pipeline.setup import load_replay_config
    from vslam_fg.plots.figures import save_overview
    from vslam_fg.plots.servo import save_servo_figures, save_trajectory_figure
    from vslam_fg.sim.simulator import summarise as summarise_robot

    out = run.path
    walls: dict[str, float] = {}
    cpus: dict[str, float] = {}
    dataset, ds_path = simulate_and_write(
        sc, seed, images_every, run.file("dataset"), bars=bars, driver=driver
    )
    run.add_dir("dataset")
    overview_job = worker.submit(save_overview, out / "overview.png", sc.world, dataset)
    walls["simulate_s"] = time.perf_counter() - t0
    cpus["simulate_s"] = time.process_time() - c0

    t1, c1 = time.perf_counter(), time.process_time()
    map_path = out / f"{sc.name}.vsfgmap"
    doc = replay_job(
        ds_path,
        ["isam2", "dead_reckoning"],
        out / "replay",
        load_replay_config("default"),
        progress=bars,
        map_out=run.file(map_path.name),
        pool=worker,  # dead reckoning beside iSAM2
    )
    run.adopt("replay")
    walls["map_s"] = time.perf_counter() - t1
    cpus["map_s"] = time.process_time() - c1

    t2, c2 = time.perf_counter(), time.process_time()
    robot = sc.robots[0]
    rd = dataset.robots[robot.name]
    saved = doc["maps"][robot.name]["path"]
    maps = load_maps(Path(saved))
    assert rd.groundtruth is not None
    truth = keyframe_truth(maps, rd.groundtruth)
    start = np.asarray(robot.start_pose_xyt, np.float64)
    goals = list(choose_demo_goals(maps, truth, sc, start, dp))
    nav_seed = int(dataset.meta["seed"]) if seed is None else int(seed)
    with bars("navigate") as bar:
        runs = drive_goals_recorded(
            sc,
            maps,
            goals,
            start_xyt=start,
            rng=np.random.default_rng(nav_seed),
            params=dp.nav,
            progress=bar,
        )
    walls["navigate_s"] = time.perf_counter() - t2
    cpus["navigate_s"] = time.process_time() - c2

    t3, c3 = time.perf_counter(), time.process_time()
    nav_dir = out / "navigation"
    nav_dir.mkdir(parents=True, exist_ok=True)
    run.add_dir("navigation")
    # the GIF: its views rendered half in the worker, half here; then drawn in the worker
    # while Figs. 7-9 are drawn here
    from vslam_fg.plots.animate import save_drive_gif

    paths = [DrivePath.of(r) for r in runs]
    poses = drive_frame_poses(paths, dp.gif_frames)
    half = poses.shape[0] // 2
    stride = dp.gif_image_stride
    first_views = worker.submit(render_drive_views, sc, poses[:half], image_stride=stride)
    last_views = render_drive_views(sc, poses[half:], image_stride=stride)
    frames = drive_frames(
        sc,
        paths,
        n_frames=dp.gif_frames,
        image_stride=stride,
        images=np.concatenate([first_views.result(), last_views]),
    )
    gif_job = worker.submit(
        save_drive_gif, nav_dir / "drive.gif", sc.world, frames, fps=dp.gif_fps, dpi=dp.gif_dpi
    )
    records = [r.record for r in runs]
    views = [goal_views(sc, maps, truth, r) for r in runs]
    figures = save_servo_figures(nav_dir, [v for v in views if v is not None], robot.camera)
    figures.append(
        save_trajectory_figure(
            nav_dir / "trajectory.png",
            sc.world,
            exploration_xyt=rd.groundtruth.pose_xyt,
            runs=[(r.true_xyt, r.goal.world_T_goal, r.goal.key is not None) for r in runs],
            keyframes_xyt=np.stack([kf.pose_xyt for kf in maps.topo.keyframes()]),
            keyframe_d_xyt=[
                maps.topo.keyframe(v.keyframe_d).pose_xyt for v in views if v is not None
            ],
        )
    )
    with bars("animate") as bar:
        gif, n_gif_frames = gif_job.result(), int(frames.t_s.shape[0])
        bar(1.0)
    overview = run.add(overview_job.result())
    walls["figures_s"] = time.perf_counter() - t3
    cpus["figures_s"] = time.process_time() - c3

    checks = [
        {
            "mapped": v.mapped,
            "keyframe_d": v.keyframe_d,
            "n_goal_features_in_final_image": int(v.coincidence_px().shape[0]),
            "goal_vs_final_px_median": float(np.median(v.coincidence_px()))
            if v.coincidence_px().shape[0]
            else None,
            "goal_vs_final_px_max": float(np.max(v.coincidence_px()))
            if v.coincidence_px().shape[0]
            else None,
        }
        for v in views
        if v is not None
    ]
    nav_doc = {
        "scenario": sc.name,
        "seed": nav_seed,
        "git": git_hash(),
        "map": str(saved),
        "goals": records,
        "summary": summarise(records),
        "servo_image_checks": checks,
    }
    write_json(nav_dir / "navigation.json", nav_doc)

    robots = {
        name: dataclasses.asdict(summarise_robot(r, sc.robots[i].camera_rate_hz))
        for i, (name, r) in enumerate(dataset.robots.items())
    }
    walls["total_s"] = time.perf_counter() - t0
    cpus["total_s"] = time.process_time() - c0
    summary: dict[str, Any] = {
        "dataset": str(ds_path),
        "overview_png": str(overview),
        "figures": doc.get("figures", []),
        "map": {r: m["path"] for r, m in doc["maps"].items()},
        "scenario": sc.name,
        "seed": int(dataset.meta["seed"]),
        "robots": robots,
        "estimates": doc["summary"],
        "navigation": {
            "json": str(nav_dir / "navigation.json"),
            "figures": [str(p) for p in figures],
            "gif": str(gif),
            "gif_frames": n_gif_frames,
            "goals": [
                {
                    k: r.get(k)
                    for k in (
                        "mapped",
                        "goal_xyt",
                        "status",
                        "final_error_m",
                        "final_heading_error_deg",
                        "time_s",
                        "path_length_m",
                        "n_legs",
                        "keyframe_d",
                        "alpha_size",
                    )
                }
                for r in records
            ],
            "servo_image_checks": checks,
        },
        "wall_s": {k: round(v, 2) for k, v in walls.items()},
        "cpu_s": {k: round(v, 2) for k, v in cpus.items()},
    }
    summary = to_jsonable(summary)
    write_json(run.file("demo.json"), summary)
    return dict(summary)
