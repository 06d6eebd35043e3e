"""The demo's servoing figures and drive animation, on a small arena with an oracle map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure
from PIL import Image

from vslam_fg.jobs.demo import (
    DrivePath,
    drive_frame_poses,
    drive_frames,
    goal_views,
    render_drive_views,
)
from vslam_fg.maps import MapSet, apply_delta, delta
from vslam_fg.pipeline.demo import DemoParams, GoalRun, choose_demo_goals, drive_goals_recorded
from vslam_fg.plots.animate import save_drive_gif
from vslam_fg.plots.servo import GoalViews, plot_servoed, save_servo_figures, save_trajectory_figure
from vslam_fg.sim.oracle import oracle_maps
from vslam_fg.sim.scenario import Scenario, load_scenario

#: goal-image marks vs the same landmarks seen from the final true pose. Their offset is the
#: image shift of the final *true* pose error (the controller stops on its estimate): about
#: fx * (heading error) plus fx * (position error) / depth, plus this much for the pixel noise
#: of the stored goal image and the map's landmark errors.
MARK_BASE_PX = 5.0
#: a controller in the loop moves the robot: the recorded path is as long as the drive
PATH_TOL_M = 0.05

Setup = tuple[Scenario, MapSet, dict[int, np.ndarray], list[GoalRun], list[GoalViews]]


@pytest.fixture(scope="module")
def driven() -> Setup:
    sc = load_scenario("arena")
    maps0, truth = oracle_maps(sc, seed=0, max_seconds=40.0)
    maps = MapSet()
    apply_delta(maps, delta(maps0, -1))  # a copy: the unmapped goal adds a node
    start = np.array(sc.robots[0].start_pose_xyt)
    params = DemoParams(mapped_distance_m=(2.0, 5.0), min_goal_features=6)
    goals = list(choose_demo_goals(maps, truth, sc, start, params))
    runs = drive_goals_recorded(
        sc, maps, goals, start_xyt=start, rng=np.random.default_rng(1), params=params.nav
    )
    views = [goal_views(sc, maps, truth, r) for r in runs]
    assert all(v is not None for v in views)
    return sc, maps, truth, runs, [v for v in views if v is not None]


def test_goals_are_one_mapped_one_unmapped_and_reached(driven: Setup) -> None:
    _, maps, _, runs, _ = driven
    assert [r.goal.key is not None for r in runs] == [True, False]
    assert runs[0].goal.key in maps.topo
    for r in runs:
        assert r.record["status"] == "reached"
        assert r.record["final_error_m"] < 0.03
        # the recorded true path ends where the record says and is as long as it says
        assert r.result is not None
        assert np.allclose(r.true_xyt[-1], r.result.final_true_xyt)
        step = np.hypot(*np.diff(r.true_xyt[:, :2], axis=0).T).sum()
        assert step == pytest.approx(r.record["path_length_m"], abs=PATH_TOL_M)
    assert runs[1].alpha_id.shape[0] >= 4


def test_fig9_marks_coincide_with_the_real_features(driven: Setup) -> None:
    """The goal-image marks of Fig. 9 sit on the real image's projected features."""
    sc, _, _, runs, views = driven
    fx = sc.robots[0].camera.fx_px
    for run, v in zip(runs, views, strict=True):
        fig = Figure()
        artists = plot_servoed(fig.subplots(), v)
        marks = np.asarray(artists[1].get_offsets())
        assert np.allclose(marks, v.goal_uv_px)  # the figure marks what the views say
        common, a, b = np.intersect1d(v.goal_id, v.final.landmark_id, return_indices=True)
        assert common.shape[0] >= 4
        d = np.hypot(*(marks[a] - v.final.uv_px[b]).T)
        xy = sc.world.xyz_m[np.searchsorted(sc.world.feature_id, common), :2]
        depth = np.hypot(*(xy - v.final.world_T_robot[:2]).T).min()
        shift = fx * np.radians(run.record["final_heading_error_deg"])
        shift += fx * run.record["final_error_m"] / depth
        assert float(d.max()) < shift + MARK_BASE_PX
        assert np.allclose(np.sort(d), np.sort(v.coincidence_px()))


def test_mapped_goal_image_is_the_keyframe_image(driven: Setup) -> None:
    """Fig. 7's image at D is rendered at D's true pose: its landmarks are D's stored ones."""
    sc, _, _, _, views = driven
    pix_std = sc.robots[0].pixel_noise.std_px
    v = views[0]
    common, a, b = np.intersect1d(v.grabbed_id, v.grabbed.landmark_id, return_indices=True)
    assert common.shape[0] >= 0.9 * v.grabbed_id.shape[0]
    err = np.hypot(*(v.grabbed_uv_px[a] - v.grabbed.uv_px[b]).T)
    assert float(err.max()) < 5.0 * pix_std + 0.01  # the stored pixels carry the sensor noise


def test_figures_and_gif_are_written(driven: Setup, tmp_path: Path) -> None:
    sc, maps, _, runs, views = driven
    paths = save_servo_figures(tmp_path, views, sc.robots[0].camera)
    assert [p.name for p in paths] == ["fig7_grabbed.png", "fig8_virtual.png", "fig9_servoed.png"]
    traj = save_trajectory_figure(
        tmp_path / "trajectory.png",
        sc.world,
        exploration_xyt=runs[0].true_xyt,
        runs=[(r.true_xyt, r.goal.world_T_goal, r.goal.key is not None) for r in runs],
        keyframes_xyt=np.stack([kf.pose_xyt for kf in maps.topo.keyframes()]),
    )
    for p in [*paths, traj]:
        assert p.stat().st_size > 10_000
    frames = drive_frames(sc, runs, n_frames=6, image_stride=4)
    assert frames.images.shape == (6, 120, 160, 3)
    assert np.allclose(frames.world_T_robot[-1], runs[-1].true_xyt[-1])
    # the demo renders the views in two halves (worker and main): the same frames
    poses = drive_frame_poses([DrivePath.of(r) for r in runs], 6)
    halves = [render_drive_views(sc, part, image_stride=4) for part in (poses[:3], poses[3:])]
    split = drive_frames(sc, runs, n_frames=6, image_stride=4, images=np.concatenate(halves))
    np.testing.assert_array_equal(split.images, frames.images)
    np.testing.assert_array_equal(split.world_T_robot, frames.world_T_robot)
    gif = save_drive_gif(tmp_path / "drive.gif", sc.world, frames, fps=5, dpi=60)
    with Image.open(gif) as im:
        assert im.n_frames == 6
