"""The camera mount (and the wheels) from a simulated drive past known landmarks.

The robot drives 30 s in the arena (a straight leg, a 90-degree left turn, a second leg) with
a mount and wheels that differ from the nominal ones its dataset TOML holds; the calibration
starts from the nominal values and sees only odometry, features and the landmark file.
Targets (issue #14): the mount within 1 cm and 0.5 degrees.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest

from vslam_fg.cli.main import main
from vslam_fg.errors import DegenerateError
from vslam_fg.estimation.extrinsic import (
    ExtrinsicParams,
    calibrate_extrinsic,
    check_identifiable,
)
from vslam_fg.geometry.camera import ROBOT_R_CAM_FORWARD
from vslam_fg.io.dataset import read_dataset
from vslam_fg.io.landmarks import write_landmarks
from vslam_fg.records import Dataset

from .conftest import (
    NOMINAL_MOUNT,
    NOMINAL_WHEELS,
    TRUE_MOUNT,
    TRUE_WHEELS,
    write_nominal,
)

TRANS_TOL_M = 0.01
ANGLE_TOL_RAD = math.radians(0.5)
#: wheel targets, about three marginal stds of this drive (radius 3.5e-5 m = 0.08 %,
#: axle 1.1 mm = 0.36 %): the radius is seen over the 7 m driven, the axle only in one turn
RADIUS_TOL_FRAC = 0.0025
AXLE_TOL_FRAC = 0.01


def _rotation_error_rad(robot_T_cam: np.ndarray) -> float:
    dR = robot_T_cam[:3, :3] @ ROBOT_R_CAM_FORWARD.T
    return float(math.acos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0)))


def test_mount_from_nominal_within_1cm_and_half_degree(drive: Dataset) -> None:
    r = drive.robots["robot0"]
    assert r.calibration.camera is not None and r.features is not None
    assert drive.landmarks is not None
    res = calibrate_extrinsic(
        camera=r.calibration.camera,
        mount=NOMINAL_MOUNT,
        wheels=TRUE_WHEELS,
        odometry=r.odometry,
        features=r.features,
        landmarks=drive.landmarks,
    )
    truth = TRUE_MOUNT.robot_T_cam()
    err = res.robot_T_cam[:3, 3] - truth[:3, 3]
    assert np.linalg.norm(err) <= TRANS_TOL_M, err
    assert _rotation_error_rad(res.robot_T_cam) <= ANGLE_TOL_RAD
    # the marginal stds are honest: each error within four of them
    assert np.all(np.abs(err) <= 4 * res.translation_std_m + 1e-4), (err, res.translation_std_m)
    assert np.all(np.abs(res.ypr_rad) <= 4 * res.ypr_std_rad + 1e-4)
    assert check_identifiable(res, ExtrinsicParams()) == []
    # 1 px pixel noise: the RMS of the 2-D residual is about sqrt(2) px
    assert 1.2 <= res.rms_px <= 1.6
    assert res.n_rejected == 0


def test_cli_mount_and_wheels_written_without_groundtruth(drive: Dataset, tmp_path: Path) -> None:
    assert drive.landmarks is not None
    known = write_landmarks(tmp_path / "known.csv", drive.landmarks)
    # the calibration needs no groundtruth: write the drive without it
    robots = {
        n: dataclasses.replace(r, groundtruth=None, track_truth=None)
        for n, r in drive.robots.items()
    }
    bare = dataclasses.replace(drive, robots=robots, landmarks=None)
    folder = write_nominal(bare, tmp_path / "ds", wheels=True)
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["calibrate", "extrinsic", str(folder), "--landmarks", str(known), "--wheels"])
    assert rc == 0
    doc = json.loads(buf.getvalue())
    assert doc["stored"] == ["forward_m", "height_m", "wheel_radius_m", "axle_length_m"]
    assert doc["robot_T_cam"]["initial"] == {"forward_m": 0.10, "height_m": 0.30}
    cal = read_dataset(folder).robots["robot0"].calibration
    assert abs(cal.mount.forward_m - TRUE_MOUNT.forward_m) <= TRANS_TOL_M
    assert abs(cal.mount.height_m - TRUE_MOUNT.height_m) <= TRANS_TOL_M
    assert abs(doc["robot_T_cam"]["lateral_m"]) <= TRANS_TOL_M
    for k in ("yaw_deg", "pitch_deg", "roll_deg"):
        assert abs(doc["robot_T_cam"][k]) <= 0.5
    w = cal.wheels
    assert abs(w.wheel_radius_m / TRUE_WHEELS.wheel_radius_m - 1) <= RADIUS_TOL_FRAC
    assert abs(w.axle_length_m / TRUE_WHEELS.axle_length_m - 1) <= AXLE_TOL_FRAC
    assert w != NOMINAL_WHEELS and w.ticks_per_rev == TRUE_WHEELS.ticks_per_rev


def test_straight_drive_leaves_the_offsets_undetermined(drive: Dataset, tmp_path: Path) -> None:
    """Before the first turn the forward and lateral offsets are not observable: refused."""
    r = drive.robots["robot0"]
    assert r.features is not None and drive.landmarks is not None
    t_end = int(r.odometry.t_ns[0] + 10e9)
    odo = r.odometry
    k = odo.t_ns <= t_end
    f = r.features
    m = f.t_ns <= t_end
    straight = dataclasses.replace(
        r,
        odometry=dataclasses.replace(odo, t_ns=odo.t_ns[k], values=odo.values[k]),
        features=dataclasses.replace(f, t_ns=f.t_ns[m], track_id=f.track_id[m], uv_px=f.uv_px[m]),
        groundtruth=None,
        track_truth=None,
    )
    assert r.groundtruth is not None
    gt = r.groundtruth
    assert np.ptp(gt.pose_xyt[gt.t_ns <= t_end, 2]) < math.radians(5)  # it is straight
    ds = dataclasses.replace(drive, robots={"robot0": straight}, landmarks=None)
    folder = write_nominal(ds, tmp_path / "ds", wheels=False)
    known = write_landmarks(tmp_path / "known.csv", drive.landmarks)
    before = (folder / "dataset.toml").read_bytes()
    from vslam_fg.jobs.calibrate import calibrate_extrinsic_job

    with pytest.raises(DegenerateError, match=r"forward_m.*turns"):
        calibrate_extrinsic_job(folder, known)
    assert (folder / "dataset.toml").read_bytes() == before


def test_mis_surveyed_landmarks_are_gated_out(drive: Dataset) -> None:
    """Five landmarks of the file 0.5 m off: their observations are dropped, the rest holds."""
    r = drive.robots["robot0"]
    assert r.calibration.camera is not None and r.features is not None
    assert drive.landmarks is not None
    seen, counts = np.unique(r.features.track_id, return_counts=True)
    busiest = seen[np.argsort(counts)[-5:]]
    xyz = drive.landmarks.xyz_m.copy()
    bad = np.isin(drive.landmarks.id, busiest)
    xyz[bad, :2] += 0.5
    wrong = dataclasses.replace(drive.landmarks, xyz_m=xyz)
    res = calibrate_extrinsic(
        camera=r.calibration.camera,
        mount=NOMINAL_MOUNT,
        wheels=TRUE_WHEELS,
        odometry=r.odometry,
        features=r.features,
        landmarks=wrong,
    )
    assert res.n_rejected >= int(np.sort(counts)[-5:].sum() * 0.8)
    err = res.robot_T_cam[:3, 3] - TRUE_MOUNT.robot_T_cam()[:3, 3]
    assert np.linalg.norm(err) <= TRANS_TOL_M, err
    assert _rotation_error_rad(res.robot_T_cam) <= ANGLE_TOL_RAD
