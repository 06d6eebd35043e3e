"""``vslam-fg import-bag`` as a user runs it: a bag in, a dataset that replays out."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from bag_samples import (
    GROUNDTRUTH_TOPIC,
    IMAGE_TOPIC,
    INFO_TOPIC,
    ODOM_TOPIC,
    write_dataset_bag,
    write_sample_bag,
)

from vslam_fg.cli.main import main
from vslam_fg.geometry import se2
from vslam_fg.io.dataset import read_dataset
from vslam_fg.io.tum import read_tum
from vslam_fg.jobs.simulate import simulate_and_write
from vslam_fg.sim.scenario import load_scenario

#: the dead-reckoning replay of an imported Odometry topic against the Odometry poses, m and
#: rad (the TUM file holds repr floats: the only error is the integration's rounding)
REPLAY_TOL = 1e-9


def test_import_bag_then_replay_gives_back_the_odometry_poses(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "drive"
    truth = write_sample_bag(bag, fmt="mcap", image="jpeg", n_images=12)
    ds = tmp_path / "ds"
    argv = [
        "import-bag",
        str(bag),
        "--image-topic",
        IMAGE_TOPIC,
        "--odom-topic",
        ODOM_TOPIC,
        "--camera-info-topic",
        INFO_TOPIC,
        "--out",
        str(ds),
        "--robot",
        "koala",
    ]
    assert main(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["dataset"] == str(ds) and doc["images"]["messages"] == 12
    assert doc["odometry"]["messages"] == truth.odom_t_ns.size
    assert read_dataset(ds).robots["koala"].images is not None
    # the same again is refused in one line, and replaced with --force
    assert main(argv) == 2
    assert "--force" in capsys.readouterr().err
    assert main([*argv, "--force"]) == 0
    capsys.readouterr()

    rep = tmp_path / "rep"
    rc = main(
        [
            "replay",
            str(ds),
            "--frontend",
            "images",
            "--estimator",
            "dead_reckoning",
            "--no-plots",
            "--no-progress",
            "--out",
            str(rep),
        ]
    )
    assert rc == 0
    traj = read_tum(rep / "dead_reckoning" / "koala.tum")
    p = truth.odom_pose_xyt
    rel = se2.between(np.broadcast_to(p[0], p.shape), p)
    k = np.searchsorted(truth.odom_t_ns, traj.t_ns)
    np.testing.assert_array_equal(truth.odom_t_ns[k], traj.t_ns)
    d = traj.pose_xyt - rel[k]
    d[:, 2] = se2.wrap_angle(d[:, 2])
    assert np.abs(d).max() < REPLAY_TOL
    # the whole drive is there: from the first stamp to the last
    assert traj.t_ns[0] == truth.odom_t_ns[0] and traj.t_ns[-1] == truth.odom_t_ns[-1]


def test_import_bag_with_groundtruth_scores_dead_reckoning_at_zero_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Perfect odometry from the first groundtruth pose: the raw ATE is rounding only."""
    bag = tmp_path / "drive.bag"
    write_sample_bag(bag, fmt="ros1", n_images=8, groundtruth=True)
    ds = tmp_path / "ds"
    argv = ["import-bag", str(bag), "--image-topic", IMAGE_TOPIC, "--odom-topic", ODOM_TOPIC]
    argv += ["--camera-info-topic", INFO_TOPIC, "--groundtruth-topic", GROUNDTRUTH_TOPIC]
    assert main([*argv, "--out", str(ds)]) == 0
    assert json.loads(capsys.readouterr().out)["groundtruth"]["messages"] == 29
    rep = tmp_path / "rep"
    replay = ["replay", str(ds), "--frontend", "images", "--estimator", "dead_reckoning"]
    assert main([*replay, "--no-plots", "--no-progress", "--out", str(rep)]) == 0
    summary = json.loads(capsys.readouterr().out)["summary"]["dead_reckoning"]
    assert summary["online_ate_raw_rmse_m"] < REPLAY_TOL


def test_a_simulated_drive_through_a_bag_replays_byte_identically(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Simulated arena (rendered images) -> MCAP bag -> import-bag -> iSAM2 on the images.

    The images, wheel angles, calibration and groundtruth survive the bag, so the online and
    smoothed iSAM2 trajectories (and dead reckoning) are the same bytes as from the original.
    """
    sc = dataclasses.replace(load_scenario("arena"), max_duration_s=4.0)
    sim = tmp_path / "sim"
    simulate_and_write(sc, 2, 1, sim)
    bag = tmp_path / "bag"
    write_dataset_bag(sim, "robot0", bag, fmt="mcap")
    ds = tmp_path / "imported"
    argv = ["import-bag", str(bag), "--image-topic", "/cam/image", "--camera-info-topic"]
    argv += ["/cam/info", "--odom-topic", "/joints", "--left-joint", "wl", "--right-joint", "wr"]
    argv += ["--wheel-radius", "0.04125", "--axle-length", "0.3", "--ticks-per-rev", "23400"]
    argv += ["--camera-forward", "0.1", "--camera-height", "0.3", "--groundtruth-topic"]
    argv += ["/truth", "--robot", "robot0", "--out", str(ds)]
    assert main(argv) == 0
    capsys.readouterr()
    outs = {}
    for name, folder in (("sim", sim), ("bag", ds)):
        outs[name] = tmp_path / f"rep_{name}"
        replay = ["replay", str(folder), "--frontend", "images", "--estimator"]
        replay += ["dead_reckoning,isam2", "--no-plots", "--no-progress", "--out", str(outs[name])]
        assert main(replay) == 0
    capsys.readouterr()
    for rel in ("isam2/robot0.tum", "isam2/robot0_smoothed.tum", "dead_reckoning/robot0.tum"):
        assert (outs["bag"] / rel).read_bytes() == (outs["sim"] / rel).read_bytes(), rel
