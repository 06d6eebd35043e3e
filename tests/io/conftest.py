"""Fixtures of the io tests: the real-data folder and a small hand-built dataset."""

from __future__ import annotations

import importlib.util
import os
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from vslam_fg.geometry.camera import CameraMount, PinholeCamera
from vslam_fg.models.unicycle import WheelParams
from vslam_fg.records import (
    Dataset,
    FeatureStream,
    ImageIndex,
    Landmarks,
    OdometryStream,
    RangeBearingStream,
    RobotCalibration,
    RobotData,
    Trajectory,
)


def _register_sibling(name: str) -> None:
    """Make ``tests/io/<name>.py`` importable as ``name`` (pytest runs in importlib mode)."""
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)


_register_sibling("bad_inputs")
_register_sibling("bag_samples")


def mrclam_folder() -> Path:
    """Return the MR.CLAM Dataset6 folder, or skip the test with the reason."""
    root = os.environ.get("VSLAM_FG_DATA")
    if not root:
        pytest.skip("VSLAM_FG_DATA not set (point it at the shared data folder to run)")
    folder = Path(root) / "mrclam" / "MRCLAM_Dataset6"
    if not folder.is_dir():
        pytest.skip(f"MR.CLAM data missing: {folder} is not a folder")
    return folder


def small_dataset(image_names: tuple[str, ...] = ()) -> Dataset:
    """Build a two-robot dataset holding every stream kind, with awkward floats.

    Every value is within the format's limits (speeds, pixels inside the 640x480 image,
    tracks of known landmarks), so that the bad-input table can push each one over.
    """
    rng = np.random.default_rng(1234)
    t0 = 1_700_000_000_123_456_789

    def t(n: int, step: int) -> np.ndarray:
        return (t0 + np.arange(n, dtype=np.int64) * step).astype(np.int64)

    cal_a = RobotCalibration(
        camera=PinholeCamera(
            fx_px=500.123456789,
            fy_px=501.0,
            cx_px=320.5,
            cy_px=240.25,
            width_px=640,
            height_px=480,
            min_depth_m=0.2,
            max_depth_m=15.0,
        ),
        mount=CameraMount(forward_m=0.1, height_m=0.3),
        wheels=WheelParams(wheel_radius_m=0.04125, axle_length_m=0.3, ticks_per_rev=4096),
    )
    cal_b = RobotCalibration(
        camera=None,
        mount=CameraMount(forward_m=0.0, height_m=0.25),
        wheels=WheelParams(wheel_radius_m=0.036, axle_length_m=0.235),
    )
    n_odo, n_feat, n_rb, n_gt = 7, 9, 5, 6
    feat_t = np.sort(np.repeat(t(3, 33_333_333), 3))
    alpha = RobotData(
        name="alpha",
        calibration=cal_a,
        odometry=OdometryStream(
            t_ns=t(n_odo, 10_000_000),
            kind="wheel_angles",
            values=np.cumsum(rng.normal(scale=0.1, size=(n_odo, 2)), axis=0),
        ),
        features=FeatureStream(
            t_ns=feat_t,
            track_id=np.array([0, 1, 2, 0, 1, 3, 0, 3, 4], dtype=np.int64),
            uv_px=rng.uniform(0, 480, size=(n_feat, 2)) + 1e-13,
        ),
        range_bearing=RangeBearingStream(
            t_ns=np.array([0, 0, 5, 7, 7], dtype=np.int64) + t0,
            landmark_id=np.array([6, 7, 6, 20, 11], dtype=np.int64),
            range_m=rng.uniform(0.5, 5, size=n_rb),
            bearing_rad=rng.uniform(-0.6, 0.6, size=n_rb),
        ),
        groundtruth=Trajectory(
            t_ns=t(n_gt, 16_666_667),
            pose_xyt=[1e3, 0.0, 0.0] + rng.normal(size=(n_gt, 3)) * [1e-2, 1e-9, 3.0],
        ),
        images=ImageIndex(t_ns=t(len(image_names), 33_333_333), relpath=image_names),
        track_truth=np.array([[0, 10], [1, 11], [2, -1], [3, 12], [4, 13]], dtype=np.int64),
    )
    beta = RobotData(
        name="beta",
        calibration=cal_b,
        odometry=OdometryStream(
            t_ns=np.array([5, 6, 7, 9], dtype=np.int64) - 10,
            kind="velocity",
            values=np.array([[0.1, -0.0], [0.2, 1 / 3], [5e-324, -1e-300], [0.0, 0.0]]),
        ),
        range_bearing=RangeBearingStream(
            t_ns=np.zeros(0, dtype=np.int64),
            landmark_id=np.zeros(0, dtype=np.int64),
            range_m=np.zeros(0),
            bearing_rad=np.zeros(0),
        ),
    )
    gamma = RobotData(
        name="gamma.2",
        calibration=cal_b,
        odometry=OdometryStream(
            t_ns=t(3, 1), kind="wheel_rates", values=np.array([[1.0, 2.0], [3.5, -4.25], [0, 0]])
        ),
    )
    return Dataset(
        name="hand built",
        robots={"alpha": alpha, "beta": beta, "gamma.2": gamma},
        landmarks=Landmarks(
            id=np.array([6, 7, 10, 11, 12, 13, 20], dtype=np.int64), xyz_m=rng.normal(size=(7, 3))
        ),
        meta={"scenario": "unit test", "seed": "1234", "quote": 'a "b" = c'},
    )


@pytest.fixture
def mrclam_dir() -> Path:
    """The MR.CLAM Dataset6 folder (skips when VSLAM_FG_DATA is unset or the folder missing)."""
    return mrclam_folder()


@pytest.fixture
def small() -> Dataset:
    """A two-robot (plus one bare robot) dataset with every stream kind except images."""
    return small_dataset()


@pytest.fixture
def small_factory() -> Callable[[tuple[str, ...]], Dataset]:
    """The builder of :func:`small_dataset`, to add image names."""
    return small_dataset


@pytest.fixture(scope="session")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Valid folders to copy and mutate: ``vslam_fg`` (the small dataset, written by
    write_dataset) and ``mrclam`` (a hand-made MR.CLAM folder). Never modify them in place."""
    from vslam_fg.io.dataset import write_dataset

    root = tmp_path_factory.mktemp("pristine")
    return {
        "vslam_fg": write_dataset(small_dataset(), root / "vslam_fg"),
        "mrclam": sys.modules["bad_inputs"].write_mrclam_fake(root / "mrclam"),
    }
