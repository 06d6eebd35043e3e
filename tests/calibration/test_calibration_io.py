"""The known-landmark file pair and the in-place calibration update of a dataset."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from vslam_fg.errors import FormatError
from vslam_fg.geometry.camera import CameraMount, PinholeCamera
from vslam_fg.io.dataset import read_dataset, update_calibration, write_dataset
from vslam_fg.io.dataset_format import UnknownRobotError
from vslam_fg.io.landmarks import read_landmarks, write_landmarks
from vslam_fg.models.unicycle import WheelParams
from vslam_fg.records import Dataset, Landmarks, OdometryStream, RobotCalibration, RobotData


def test_landmarks_round_trip_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    lm = Landmarks(id=np.array([3, 1, 7], np.int64), xyz_m=rng.normal(size=(3, 3)))
    back = read_landmarks(write_landmarks(tmp_path / "k.csv", lm))
    np.testing.assert_array_equal(back.id, lm.id)
    np.testing.assert_array_equal(back.xyz_m, lm.xyz_m)


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("id,x_m,y_m,z_m\n", "no landmarks"),
        ("id,x,y,z\n1,0,0,0\n", "header"),
        ("id,x_m,y_m,z_m\n1,0,0,0\n1,1,1,1\n", ":3"),
        ("id,x_m,y_m,z_m\n1,0,nan,0\n", ":2"),
    ],
)
def test_bad_landmark_file_names_file_and_line(tmp_path: Path, text: str, expect: str) -> None:
    p = tmp_path / "k.csv"
    p.write_text(text)
    with pytest.raises(FormatError, match=expect) as e:
        read_landmarks(p)
    assert "k.csv" in str(e.value)


def _dataset() -> Dataset:
    cal = RobotCalibration(
        camera=PinholeCamera.from_fov(width_px=640, height_px=480, hfov_deg=50.0),
        mount=CameraMount(forward_m=0.1, height_m=0.3),
        wheels=WheelParams(wheel_radius_m=0.04, axle_length_m=0.3, ticks_per_rev=100),
    )
    odo = OdometryStream(
        t_ns=np.array([0, 10_000_000], np.int64), kind="wheel_angles", values=np.zeros((2, 2))
    )
    robots = {n: RobotData(name=n, calibration=cal, odometry=odo) for n in ("a", "b")}
    return Dataset(name="t", robots=robots, meta={"k": "v"})


def test_update_calibration_changes_one_robot_keeps_the_rest(tmp_path: Path) -> None:
    ds = _dataset()
    out = write_dataset(ds, tmp_path / "ds")
    old = ds.robots["a"].calibration
    assert old.camera is not None
    new = RobotCalibration(
        camera=dataclasses.replace(old.camera, fx_px=555.5, cy_px=250.25),
        mount=CameraMount(forward_m=0.123, height_m=0.271),
        wheels=WheelParams(wheel_radius_m=0.0415, axle_length_m=0.305, ticks_per_rev=100),
    )
    update_calibration(out, "a", new)
    back = read_dataset(out)
    assert back.robots["a"].calibration == new
    assert back.robots["b"].calibration == old
    assert back.meta == {"k": "v"}
    assert not list(out.glob(".*.tmp"))


def test_update_calibration_unknown_robot(tmp_path: Path) -> None:
    out = write_dataset(_dataset(), tmp_path / "ds")
    before = (out / "dataset.toml").read_bytes()
    with pytest.raises(UnknownRobotError, match="nobody"):
        update_calibration(out, "nobody", _dataset().robots["a"].calibration)
    assert (out / "dataset.toml").read_bytes() == before
