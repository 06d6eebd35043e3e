"""The calibration jobs behind ``vslam-fg calibrate camera`` and ``vslam-fg calibrate extrinsic``.

Each job runs the library's calibration, writes the result where it was asked to (a dataset's
``dataset.toml`` through :func:`vslam_fg.io.dataset.update_calibration`, or a TOML file of
its own, always with the atomic writer) and returns the report the CLI prints as JSON.
Nothing is written when the calibration fails or is not determined by the data.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path
from typing import Any

import tomli_w

from vslam_fg.errors import ConfigError, DegenerateError
from vslam_fg.files import atomic_write_text
from vslam_fg.records import Dataset

log = logging.getLogger(__name__)

DISTORTION_NAMES = ("k1", "k2", "p1", "p2", "k3")
NOT_STORED_NOTE = (
    "not stored: the camera model of the dataset format (geometry.camera.PinholeCamera) is "
    "distortion-free"
)


def _pick_robot(dataset: Dataset, robot: str | None, where: Path) -> str:
    from vslam_fg.io.dataset_format import check_robot_names

    if robot is not None:
        return check_robot_names([robot], list(dataset.robots), where=str(where))[0]
    if len(dataset.robots) != 1:
        raise ConfigError(
            f"{where}: has robots {', '.join(dataset.robots)}; choose one with --robot"
        )
    return next(iter(dataset.robots))


def calibrate_camera_job(
    source: Path,
    cols: int,
    rows: int,
    square_m: float,
    *,
    dataset: Path | None = None,
    out: Path | None = None,
    robot: str | None = None,
    min_views: int = 8,
    force: bool = False,
) -> dict[str, Any]:
    """Calibrate the intrinsics from a checkerboard source; store them if asked.

    Args:
        source: video file or folder of images.
        cols: inner corners along a row.
        rows: inner corners along a column.
        square_m: side of a square, metres.
        dataset: write the camera into this dataset's TOML (its robot's ``camera`` table;
            the image size must match, the depth range is kept).
        out: write a TOML file with a ``[camera]`` table (dataset-format keys) and a
            ``[distortion]`` table (information only).
        robot: the dataset's robot (needed when it has several).
        min_views: fewer views with the board found is refused.
        force: replace an existing ``out`` file.

    Returns:
        The report (intrinsics, distortion, RMS, views used and rejected, what was written).
    """
    from vslam_fg.perception.calibration import Board, CameraCalibrationParams, calibrate_camera

    if dataset is not None and out is not None:
        raise ConfigError("give --dataset or --out, not both")
    if out is not None and out.exists() and not force:
        raise ConfigError(f"{out}: exists; pass --force to replace it")
    if out is not None and out.is_dir():
        raise ConfigError(f"{out}: is a folder; expected a TOML file")
    board = Board(cols=cols, rows=rows, square_m=square_m)
    target = None
    if dataset is not None:
        from vslam_fg.io.dataset import read_dataset

        ds = read_dataset(dataset)
        name = _pick_robot(ds, robot, dataset)
        target = (ds, name)
    result = calibrate_camera(source, board, CameraCalibrationParams(min_views=min_views))
    cam = result.camera
    written: str | None = None
    if target is not None and dataset is not None:
        from vslam_fg.io.dataset import update_calibration

        ds, name = target
        cal = ds.robots[name].calibration
        if cal.camera is not None:
            old = cal.camera
            if (old.width_px, old.height_px) != (cam.width_px, cam.height_px):
                raise ConfigError(
                    f"{source}: images are {cam.width_px}x{cam.height_px} px but the camera "
                    f"of {dataset} robot {name} is {old.width_px}x{old.height_px} px"
                )
            cam = dataclasses.replace(cam, min_depth_m=old.min_depth_m, max_depth_m=old.max_depth_m)
        written = str(update_calibration(dataset, name, dataclasses.replace(cal, camera=cam)))
    intrinsics = {
        "fx_px": cam.fx_px,
        "fy_px": cam.fy_px,
        "cx_px": cam.cx_px,
        "cy_px": cam.cy_px,
        "width_px": cam.width_px,
        "height_px": cam.height_px,
    }
    distortion = dict(zip(DISTORTION_NAMES, map(float, result.distortion), strict=True))
    intrinsics_std = {
        f"{n}_std": float(v)
        for n, v in zip(("fx_px", "fy_px", "cx_px", "cy_px"), result.std_px, strict=True)
    }
    if out is not None:
        doc = {
            "camera": {
                **intrinsics,
                "min_depth_m": cam.min_depth_m,
                "max_depth_m": cam.max_depth_m,
            },
            "distortion": {**distortion, "note": NOT_STORED_NOTE},
            "calibration": {
                "source": str(source),
                "board": f"{cols}x{rows}",
                "square_m": square_m,
                "rms_px": result.rms_px,
                "views_used": result.views_used,
            },
        }
        written = str(atomic_write_text(out, tomli_w.dumps(doc)))
    if result.max_distortion_px > 1.0:
        log.warning(
            "the fitted distortion moves the image corners by up to %.2f px; the "
            "distortion-free model of the dataset ignores it",
            result.max_distortion_px,
        )
    return {
        "source": str(source),
        "board": f"{cols}x{rows}",
        "square_m": square_m,
        "rms_px": result.rms_px,
        "frames": result.frames,
        "views_used": result.views_used,
        "views_rejected": result.views_no_board + result.views_rejected,
        "views_no_board": result.views_no_board,
        "views_rejected_rms": result.views_rejected,
        "intrinsics": {**intrinsics, **intrinsics_std},
        "distortion": {
            **distortion,
            "max_displacement_px": result.max_distortion_px,
            "stored": False,
            "note": NOT_STORED_NOTE,
        },
        "written": written,
    }


def calibrate_extrinsic_job(
    dataset: Path,
    landmarks: Path,
    *,
    wheels: bool = False,
    robot: str | None = None,
    frame_stride: int = 1,
) -> dict[str, Any]:
    """Calibrate ``robot_T_cam`` (and the wheels) from a drive past known landmarks; store it.

    The dataset's calibration is the starting point (its camera is held fixed); the estimate
    of the parameters the format stores (``forward_m``, ``height_m``, and with ``wheels`` the
    wheel radius and the axle length) replaces it in ``dataset.toml``. The parameters it cannot
    store (lateral offset, yaw, pitch, roll) are reported, with a warning when they differ
    from zero by more than their uncertainty allows.

    Raises:
        DegenerateError: no camera, no features, no encoder odometry, too few observations,
            or a stored parameter not determined by the drive (see
            :mod:`vslam_fg.estimation.extrinsic` for what the drive must contain).
    """
    from vslam_fg.estimation.extrinsic import (
        ExtrinsicParams,
        calibrate_extrinsic,
        check_identifiable,
    )
    from vslam_fg.io.dataset import read_dataset, update_calibration
    from vslam_fg.io.landmarks import read_landmarks

    known = read_landmarks(landmarks)
    ds = read_dataset(dataset)
    name = _pick_robot(ds, robot, dataset)
    data = ds.robots[name]
    cal = data.calibration
    if cal.camera is None:
        raise DegenerateError(f"{dataset}: robot {name} has no camera table")
    if data.features is None:
        raise DegenerateError(f"{dataset}: robot {name} has no features stream")
    params = ExtrinsicParams(frame_stride=frame_stride)
    try:
        res = calibrate_extrinsic(
            camera=cal.camera,
            mount=cal.mount,
            wheels=cal.wheels,
            odometry=data.odometry,
            features=data.features,
            landmarks=known,
            estimate_wheels=wheels,
            params=params,
        )
    except DegenerateError as exc:
        raise DegenerateError(f"{dataset} robot {name} with {landmarks}: {exc}") from None
    weak = check_identifiable(res, params)
    stored_names = ("forward_m", "height_m", "wheel_radius_m", "axle_length_m")
    refuse = [w for w in weak if w.split(" ", 1)[0] in stored_names]
    if refuse:
        raise DegenerateError(
            f"{dataset}: not determined by this drive, nothing written: {'; '.join(refuse)}"
        )
    for w in weak:
        log.warning("not determined by this drive (and not stored): %s", w)
    t, ts = res.translation_m, res.translation_std_m
    ang, angs = res.ypr_rad, res.ypr_std_rad
    not_stored = []
    if abs(t[1]) > max(3 * ts[1], 0.005):
        not_stored.append(f"lateral offset {t[1] * 1000:.1f} mm")
    for n, a, s in zip(("yaw", "pitch", "roll"), ang, angs, strict=True):
        if abs(a) > max(3 * s, math.radians(0.25)):
            not_stored.append(f"{n} {math.degrees(a):.2f} deg")
    if not_stored:
        log.warning(
            "the camera is not the forward, level camera the dataset format models: %s "
            "(measured, not stored)",
            ", ".join(not_stored),
        )
    new_cal = dataclasses.replace(
        cal, mount=res.mount(), wheels=res.wheels if res.wheels is not None else cal.wheels
    )
    written = update_calibration(dataset, name, new_cal)
    mount_doc = {
        "forward_m": t[0],
        "forward_std_m": ts[0],
        "lateral_m": t[1],
        "lateral_std_m": ts[1],
        "height_m": t[2],
        "height_std_m": ts[2],
        "yaw_deg": math.degrees(ang[0]),
        "yaw_std_deg": math.degrees(angs[0]),
        "pitch_deg": math.degrees(ang[1]),
        "pitch_std_deg": math.degrees(angs[1]),
        "roll_deg": math.degrees(ang[2]),
        "roll_std_deg": math.degrees(angs[2]),
        "matrix": res.robot_T_cam.tolist(),
        "initial": {"forward_m": cal.mount.forward_m, "height_m": cal.mount.height_m},
    }
    wheels_doc = None
    if res.wheels is not None:
        wheels_doc = {
            "wheel_radius_m": res.wheels.wheel_radius_m,
            "wheel_radius_std_m": res.wheel_std[0],
            "axle_length_m": res.wheels.axle_length_m,
            "axle_length_std_m": res.wheel_std[1],
            "initial": {
                "wheel_radius_m": cal.wheels.wheel_radius_m,
                "axle_length_m": cal.wheels.axle_length_m,
            },
        }
    return {
        "dataset": str(dataset),
        "robot": name,
        "landmarks": str(landmarks),
        "frames": res.n_frames,
        "observations": res.n_observations,
        "observations_rejected": res.n_rejected,
        "rms_px": res.rms_px,
        "iterations": res.iterations,
        "robot_T_cam": mount_doc,
        "wheels": wheels_doc,
        "stored": ["forward_m", "height_m"]
        + (["wheel_radius_m", "axle_length_m"] if wheels_doc else []),
        "not_stored": ["lateral_m", "yaw", "pitch", "roll"],
        "not_determined": weak,
        "written": str(written),
    }
