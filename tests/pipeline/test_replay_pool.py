"""Estimator runs and figures in a worker pool give what the runs one after the other give."""

from __future__ import annotations

import dataclasses
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from vslam_fg.jobs.replay import _kept_here, replay_job
from vslam_fg.jobs.simulate import simulate_and_write
from vslam_fg.pipeline.setup import load_replay_config
from vslam_fg.sim.scenario import load_scenario

#: wall-clock figures, the only ones that may differ between the two ways of running
TIMING_KEYS = ("wall_s", "realtime_factor", "time_per_observation_step", "time_per_odometry_step")


def _scores(doc: dict[str, object]) -> dict[str, dict[str, dict[str, object]]]:
    results = doc["results"]
    assert isinstance(results, dict)
    return {
        est: {
            robot: {k: v for k, v in s.items() if k not in (*TIMING_KEYS, "peak_rss_mb")}
            for robot, s in per_robot.items()
        }
        for est, per_robot in results.items()
    }


def test_the_first_run_and_the_map_maker_stay_in_this_process() -> None:
    assert _kept_here(["ekf", "dead_reckoning", "isam2", "batch"]) == {"ekf", "isam2"}
    assert _kept_here(["isam2", "dead_reckoning"]) == {"isam2"}
    assert _kept_here(["lms", "ekf"]) == {"lms"}


def test_pooled_runs_write_the_same_trajectories_maps_and_scores(tmp_path: Path) -> None:
    sc = dataclasses.replace(load_scenario("office"), max_duration_s=25.0)
    _, ds = simulate_and_write(sc, 3, 0, tmp_path / "ds")
    config = load_replay_config("default")
    estimators = ["isam2", "ekf", "dead_reckoning"]
    one = replay_job(
        ds, estimators, tmp_path / "one", config, plots=True, map_out=tmp_path / "a.vsfgmap"
    )
    ctx = multiprocessing.get_context("forkserver")
    with ProcessPoolExecutor(max_workers=2, mp_context=ctx) as pool:
        two = replay_job(
            ds,
            estimators,
            tmp_path / "two",
            config,
            plots=True,
            map_out=tmp_path / "b.vsfgmap",
            pool=pool,
        )
    assert _scores(one) == _scores(two)
    assert set(_scores(one)) == set(estimators)
    for est in estimators:
        a = (tmp_path / "one" / est / "robot0.tum").read_bytes()
        assert a == (tmp_path / "two" / est / "robot0.tum").read_bytes(), est
    assert (tmp_path / "a.vsfgmap").read_bytes() == (tmp_path / "b.vsfgmap").read_bytes()
    figures = [Path(f).relative_to(tmp_path / "one") for f in one["figures"]]
    assert figures and figures == [Path(f).relative_to(tmp_path / "two") for f in two["figures"]]
    for f in figures:  # drawn in the worker, the same picture
        assert (tmp_path / "one" / f).read_bytes() == (tmp_path / "two" / f).read_bytes(), f
