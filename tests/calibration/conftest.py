"""Simulated calibration data with known answers (groundtruth for scoring only)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from vslam_fg.geometry.camera import CameraMount
from vslam_fg.io.dataset import write_dataset
from vslam_fg.io.landmarks import write_landmarks
from vslam_fg.models.unicycle import WheelParams
from vslam_fg.records import Dataset
from vslam_fg.sim.scenario import load_scenario
from vslam_fg.sim.simulator import simulate

#: the true mount and wheels of the simulated robot (the scenario's are the nominal ones)
TRUE_MOUNT = CameraMount(forward_m=0.16, height_m=0.27)
TRUE_WHEELS = WheelParams(wheel_radius_m=0.0420, axle_length_m=0.310, ticks_per_rev=23400)
NOMINAL_MOUNT = CameraMount(forward_m=0.10, height_m=0.30)
NOMINAL_WHEELS = WheelParams(wheel_radius_m=0.04125, axle_length_m=0.30, ticks_per_rev=23400)
DRIVE_S = 30.0
SEED = 3


def simulate_drive() -> Dataset:
    """Simulate 30 s of the arena (a straight leg, a left turn, a second leg), true mount."""
    sc = load_scenario("arena")
    rb = dataclasses.replace(sc.robots[0], mount=TRUE_MOUNT, wheels=TRUE_WHEELS)
    return simulate(dataclasses.replace(sc, robots=(rb,), max_duration_s=DRIVE_S), seed=SEED)


def write_nominal(ds: Dataset, folder: Path, *, wheels: bool) -> Path:
    """Write the drive with the nominal mount (and wheels) in its TOML, as if uncalibrated."""
    robots = {}
    for name, r in ds.robots.items():
        cal = dataclasses.replace(
            r.calibration,
            mount=NOMINAL_MOUNT,
            wheels=NOMINAL_WHEELS if wheels else r.calibration.wheels,
        )
        robots[name] = dataclasses.replace(r, calibration=cal)
    return write_dataset(dataclasses.replace(ds, robots=robots), folder)


@pytest.fixture(scope="session")
def drive() -> Dataset:
    return simulate_drive()


@pytest.fixture()
def drive_folder(drive: Dataset, tmp_path: Path) -> tuple[Path, Path]:
    """The drive written with the nominal mount, and a surveyed landmark file."""
    assert drive.landmarks is not None
    known = write_landmarks(tmp_path / "known.csv", drive.landmarks)
    return write_nominal(drive, tmp_path / "ds", wheels=False), known
