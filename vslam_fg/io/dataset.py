"""The vslam_fg dataset format, version 1: a folder of TOML metadata and CSV streams.

See ``docs/dataset-format.md`` for the specification, including the table of what the reader
refuses. :func:`write_dataset` and :func:`read_dataset` are a pair; a round trip is exact
(floats are written with ``repr``), and the writer refuses whatever the reader would refuse.

Layout::

    <folder>/dataset.toml          format, version, name, units, meta, robots' calibration
    <folder>/.vslam_fg-dataset.json  manifest: written by vslam_fg, and the files it wrote
    <folder>/landmarks.csv         id,x_m,y_m,z_m                         (optional)
    <folder>/<robot>/odometry.csv  t_ns,right_rad,left_rad | t_ns,right_radps,left_radps
                                   | t_ns,v_mps,omega_radps
    <folder>/<robot>/features.csv       t_ns,track_id,u_px,v_px       (optional)
    <folder>/<robot>/range_bearing.csv  t_ns,landmark_id,range_m,bearing_rad (optional)
    <folder>/<robot>/groundtruth.csv    t_ns,x_m,y_m,theta_rad        (optional)
    <folder>/<robot>/images.csv         t_ns,path  + images/*.png     (optional)
    <folder>/<robot>/tracks.csv         track_id,landmark_id          (optional)

The writer builds the dataset in a hidden sibling folder, writes the manifest and then
``dataset.toml`` last, and swaps the folder into place (one ``renameat2(RENAME_EXCHANGE)`` on
Linux), so a crash never leaves a folder that reads as valid. It writes into an existing
folder only when that folder is empty, or is a dataset vslam_fg wrote (it holds the manifest
and no file the manifest does not list) and ``overwrite=True`` is passed
(:func:`check_dataset_output`).

The format is split by concept: ``io/dataset_format.py`` holds its constants, limits, errors
and :func:`check_robot_names`; ``io/dataset_checks.py`` the stream checks shared by the reader
and the writer; ``io/dataset_write.py`` the writer and its output folder. This module holds
the reader and re-exports the public names of the others, so ``vslam_fg.io.dataset`` stays
the one entry point.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, cast, get_args

import numpy as np

from vslam_fg.config import parse_toml
from vslam_fg.errors import ConfigError, FormatError
from vslam_fg.files import require_regular_file
from vslam_fg.geometry.camera import CameraMount, PinholeCamera
from vslam_fg.io.csvutil import (
    FloatArray,
    IntArray,
    is_finite_number,
    read_bytes,
    read_csv,
    shown,
    shown_value,
)
from vslam_fg.io.dataset_checks import (
    check_feature_tracks,
    check_features,
    check_groundtruth,
    check_image_times,
    check_landmarks,
    check_odometry,
    check_range_bearing,
    check_tracks,
    csv_lines,
    relpath_problem,
    require_folder,
)
from vslam_fg.io.dataset_format import (
    DEFAULT_LIMITS,
    FEATURES_HEADER,
    FORMAT_NAME,
    GENERATOR,
    GROUNDTRUTH_HEADER,
    IMAGES_HEADER,
    LANDMARKS_HEADER,
    MANIFEST_NAME,
    NAME_RE,
    ODOMETRY_HEADERS,
    RANGE_BEARING_HEADER,
    RESERVED_NAMES,
    ROBOT_STREAMS,
    SUPPORTED_VERSIONS,
    TRACKS_HEADER,
    UNITS,
    WORLD_STREAMS,
    DatasetExistsError,
    DatasetOutputError,
    FormatLimits,
    UnknownRobotError,
    check_robot_names,
)
from vslam_fg.io.dataset_write import (
    check_dataset_output,
    is_written_dataset,
    update_calibration,
    write_dataset,
)
from vslam_fg.models.unicycle import WheelParams
from vslam_fg.records import (
    Dataset,
    FeatureStream,
    ImageIndex,
    Landmarks,
    OdometryKind,
    OdometryStream,
    RangeBearingStream,
    RobotCalibration,
    RobotData,
    Trajectory,
)

logger = logging.getLogger(__name__)

#: tolerance of the robot_T_cam matrix check against forward_m/height_m.
_MATRIX_ATOL = 1e-9


def _key(key: str) -> str:
    """A TOML key for a message: as is when it is a plain name, else quoted and escaped."""
    return key if NAME_RE.match(key) else shown(key)


class _Toml:
    """Typed access to a TOML table, raising FormatError naming dataset.toml and the key."""

    def __init__(self, path: Path, table: Mapping[str, Any], where: str) -> None:
        self.path = path
        self.table = table
        self.where = where

    def _err(self, key: str, msg: str) -> FormatError:
        return FormatError(self.path, f"{self.where}{_key(key)}: {msg}")

    def raw(self, key: str) -> Any:
        if key not in self.table:
            raise self._err(key, "missing key")
        return self.table[key]

    def str_(self, key: str) -> str:
        v = self.raw(key)
        if not isinstance(v, str):
            raise self._err(key, f"expected a string, got {shown_value(v)}")
        return v

    def int_(self, key: str, lo: int, hi: int) -> int:
        v = self.raw(key)
        if not isinstance(v, int) or isinstance(v, bool):
            raise self._err(key, f"expected an integer, got {shown_value(v)}")
        if not lo <= v <= hi:
            raise self._err(key, f"{shown_value(v)} is impossible: expected {lo} to {hi}")
        return v

    def float_(self, key: str, limit: float | None = None) -> float:
        v = self.raw(key)
        if not is_finite_number(v):
            raise self._err(key, f"expected a finite number, got {shown_value(v)}")
        if limit is not None and not abs(v) <= limit:
            raise self._err(key, f"{v!r} is impossible: |{key}| must be <= {limit:g}")
        return float(v)

    def sub(self, key: str) -> _Toml:
        v = self.raw(key)
        if not isinstance(v, dict):
            raise self._err(key, "expected a table")
        return _Toml(self.path, v, f"{self.where}{_key(key)}.")

    def str_list(self, key: str, allowed: tuple[str, ...]) -> list[str]:
        v = self.raw(key)
        if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
            raise self._err(key, f"expected a list of strings, got {shown_value(v)}")
        for s in v:
            if s not in allowed:
                raise self._err(key, f"unknown stream {shown(s)}, expected some of {list(allowed)}")
        if len(set(v)) != len(v):
            raise self._err(key, "a stream is listed twice")
        return list(v)


def _load_toml(path: Path) -> dict[str, Any]:
    if not os.path.lexists(path):
        raise FormatError(path, "missing file (not a vslam_fg dataset folder?)")
    return parse_toml(read_bytes(path), path)


def _read_calibration(path: Path, name: str, rt: _Toml, limits: FormatLimits) -> RobotCalibration:
    camera: PinholeCamera | None = None
    side = limits.max_image_side_px
    try:
        if "camera" in rt.table:
            c = rt.sub("camera")
            camera = PinholeCamera(
                fx_px=c.float_("fx_px", limits.max_focal_px),
                fy_px=c.float_("fy_px", limits.max_focal_px),
                cx_px=c.float_("cx_px", 2.0 * side),
                cy_px=c.float_("cy_px", 2.0 * side),
                width_px=c.int_("width_px", 1, side),
                height_px=c.int_("height_px", 1, side),
                min_depth_m=c.float_("min_depth_m", limits.max_depth_m),
                max_depth_m=c.float_("max_depth_m", limits.max_depth_m),
            )
        m = rt.sub("robot_T_cam")
        mount = CameraMount(
            forward_m=m.float_("forward_m", limits.max_mount_offset_m),
            height_m=m.float_("height_m", limits.max_mount_offset_m),
        )
        w = rt.sub("wheels")
        wheels = WheelParams(
            wheel_radius_m=w.float_("wheel_radius_m", limits.max_wheel_radius_m),
            axle_length_m=w.float_("axle_length_m", limits.max_axle_length_m),
            ticks_per_rev=w.int_("ticks_per_rev", 0, limits.max_ticks_per_rev),
        )
    except ConfigError as e:
        raise FormatError(path, f"robot {name}: impossible calibration: {e}") from None
    if "matrix" in m.table:
        mat_raw = m.raw("matrix")
        try:
            mat = np.array(mat_raw, dtype=np.float64)
        except (ValueError, TypeError, OverflowError):
            mat = np.zeros(0)
        if mat.shape != (4, 4) or not np.all(np.isfinite(mat)):
            raise FormatError(path, f"robots.{name}.robot_T_cam.matrix: expected a 4x4 matrix")
        want = mount.robot_T_cam()
        if not np.allclose(mat, want, rtol=0.0, atol=_MATRIX_ATOL):
            raise FormatError(
                path,
                f"robots.{name}.robot_T_cam.matrix is inconsistent with forward_m="
                f"{mount.forward_m}, height_m={mount.height_m}: expected {want.tolist()} "
                f"(a forward-looking camera), got {mat.tolist()}",
            )
    return RobotCalibration(camera=camera, mount=mount, wheels=wheels)


def _read_robot(
    root: Path,
    toml_path: Path,
    name: str,
    rt: _Toml,
    landmark_ids: IntArray | None,
    limits: FormatLimits,
) -> RobotData:
    calibration = _read_calibration(toml_path, name, rt, limits)
    kind = rt.str_("odometry_kind")
    if kind not in get_args(OdometryKind):
        raise FormatError(
            toml_path,
            f"robots.{name}.odometry_kind: expected one of {list(get_args(OdometryKind))}, "
            f"got {shown(kind)}",
        )
    streams = rt.str_list("streams", ROBOT_STREAMS)
    if "odometry" not in streams:
        raise FormatError(toml_path, f"robots.{name}.streams: 'odometry' is required")
    d = root / name
    require_folder(d, f"the folder of robot {name}")

    path = d / "odometry.csv"
    t, a, b = read_csv(path, ODOMETRY_HEADERS[kind], ("int", "float", "float"))
    ot, ov, _ = check_odometry(
        path,
        kind,
        _i(t),
        np.stack([_f(a), _f(b)], axis=-1),
        _lines(t),
        calibration.wheels,
        limits,
    )
    odometry = OdometryStream(t_ns=ot, kind=cast(OdometryKind, kind), values=ov)

    track_truth = None
    tpath = d / "tracks.csv"
    if "tracks" in streams:
        tid, lid = read_csv(tpath, TRACKS_HEADER, ("int", "int"))
        check_tracks(tpath, _i(tid), _i(lid), _lines(tid), landmark_ids, root / "landmarks.csv")
        track_truth = np.stack([_i(tid), _i(lid)], axis=-1)

    features = None
    if "features" in streams:
        fpath = d / "features.csv"
        if calibration.camera is None:
            raise FormatError(
                toml_path,
                f"robots.{name}: features.csv needs a [robots.{name}.camera] table "
                "(pixels need intrinsics)",
            )
        t, tid, u, v = read_csv(fpath, FEATURES_HEADER, ("int", "int", "float", "float"))
        uv = np.stack([_f(u), _f(v)], -1)
        check_features(fpath, _i(t), _i(tid), uv, _lines(t), calibration.camera, limits)
        if track_truth is not None:
            check_feature_tracks(fpath, _i(tid), _lines(t), track_truth[:, 0], tpath)
        features = FeatureStream(t_ns=_i(t), track_id=_i(tid), uv_px=uv)
    range_bearing = None
    if "range_bearing" in streams:
        rpath = d / "range_bearing.csv"
        t, lid, r, brg = read_csv(rpath, RANGE_BEARING_HEADER, ("int", "int", "float", "float"))
        check_range_bearing(rpath, _i(lid), _f(r), _f(brg), _lines(t), limits)
        range_bearing = RangeBearingStream(
            t_ns=_i(t), landmark_id=_i(lid), range_m=_f(r), bearing_rad=_f(brg)
        )
    groundtruth = None
    if "groundtruth" in streams:
        gpath = d / "groundtruth.csv"
        t, x, y, th = read_csv(gpath, GROUNDTRUTH_HEADER, ("int", "float", "float", "float"))
        gt, gp, _ = check_groundtruth(
            gpath, _i(t), np.stack([_f(x), _f(y), _f(th)], -1), _lines(t), limits
        )
        groundtruth = Trajectory(t_ns=gt, pose_xyt=gp)
    images = None
    if "images" in streams:
        ipath = d / "images.csv"
        t, rel = read_csv(ipath, IMAGES_HEADER, ("int", "str"))
        assert isinstance(rel, tuple)
        check_image_times(ipath, _i(t), _lines(t))
        for k, p in enumerate(rel):
            problem = relpath_problem(p)
            if problem is not None:
                raise FormatError(ipath, f"image path {shown(p)} {problem}", line=k + 2)
            try:
                require_regular_file(d / p)
            except FormatError as e:
                why = str(e)[len(e.path) + 2 :]
                why = " does not exist" if why == "no such file" else f": {why}"
                raise FormatError(ipath, f"image file {shown(p)}{why}", line=k + 2) from None
        images = ImageIndex(t_ns=_i(t), relpath=rel)
    return RobotData(
        name=name,
        calibration=calibration,
        odometry=odometry,
        features=features,
        range_bearing=range_bearing,
        groundtruth=groundtruth,
        images=images,
        track_truth=track_truth,
    )


def _i(x: object) -> IntArray:
    assert isinstance(x, np.ndarray)
    return cast(IntArray, x)


def _f(x: object) -> FloatArray:
    assert isinstance(x, np.ndarray)
    return cast(FloatArray, x)


def _lines(col: object) -> IntArray:
    """Line numbers of the rows of a column read by read_csv (row k is on line k + 2)."""
    return csv_lines(len(cast(Sequence[Any], col)))


def _read_header(root: Path) -> tuple[Path, dict[str, Any]]:
    require_folder(root, "a vslam_fg dataset")
    toml_path = root / "dataset.toml"
    doc = _load_toml(toml_path)
    fmt = doc.get("format")
    if fmt != FORMAT_NAME:
        raise FormatError(toml_path, f"format: expected {FORMAT_NAME!r}, got {shown_value(fmt)}")
    version = doc.get("version")
    supported = ", ".join(str(v) for v in SUPPORTED_VERSIONS)
    if isinstance(version, float):
        raise FormatError(
            toml_path,
            f"version: expected an integer, got {version!r} (write version = "
            f"{SUPPORTED_VERSIONS[-1]}, without a decimal point)",
        )
    if (
        not isinstance(version, int)
        or isinstance(version, bool)
        or version not in (SUPPORTED_VERSIONS)
    ):
        raise FormatError(
            toml_path,
            f"version: unsupported version {shown_value(version)}; this reader supports "
            f"version(s) {supported}",
        )
    return toml_path, doc


def dataset_robot_names(folder: str | os.PathLike[str]) -> list[str]:
    """List the robots of a vslam_fg dataset from its ``dataset.toml`` (no stream is read).

    Raises:
        FormatError: the folder is not a readable vslam_fg dataset header.
    """
    toml_path, doc = _read_header(Path(folder))
    return list(_Toml(toml_path, doc, "").sub("robots").table)


def read_dataset(
    folder: str | os.PathLike[str], *, limits: FormatLimits = DEFAULT_LIMITS
) -> Dataset:
    """Read a dataset folder in the vslam_fg format (see ``docs/dataset-format.md``).

    Args:
        folder: the dataset folder (holding ``dataset.toml``).
        limits: the largest magnitudes accepted (the format's, by default).

    Returns:
        The dataset; arrays are int64/float64 with a leading batch axis. Odometry and
        groundtruth rows that repeat the previous row exactly are dropped (with a warning).

    Raises:
        FormatError: one line naming the file, the 1-based line (for CSV streams) and what
            was expected; ``docs/dataset-format.md`` lists every case (non-regular files,
            invalid TOML, unknown format or version, wrong units, impossible calibration,
            wrong header, wrong column count, spaces, a value that is not a finite number or
            not an int64, a timestamp that goes backwards, a repeated timestamp with other
            values, a value beyond the limits, a repeated id, a pixel outside the image, a
            track twice in one image, a track of an unknown landmark...).
    """
    root = Path(folder)
    toml_path, doc = _read_header(root)
    top = _Toml(toml_path, doc, "")
    name = top.str_("name")
    units = top.sub("units")
    for key, want in UNITS.items():
        got = units.str_(key)
        if got != want:
            raise FormatError(toml_path, f"units.{key}: expected {want!r}, got {shown(got)}")
    meta_t = top.sub("meta") if "meta" in doc else _Toml(toml_path, {}, "meta.")
    meta: dict[str, str] = {}
    for key in meta_t.table:
        meta[key] = meta_t.str_(key)
    world_streams = top.str_list("streams", WORLD_STREAMS)
    robots_t = top.sub("robots")
    for rname in robots_t.table:
        if not NAME_RE.match(rname) or rname in RESERVED_NAMES:
            raise FormatError(
                toml_path,
                f"robots.{shown(rname)}: robot names must match {NAME_RE.pattern} and not be "
                f"{' or '.join(RESERVED_NAMES)}",
            )
    landmarks = None
    if "landmarks" in world_streams:
        lpath = root / "landmarks.csv"
        lid, x, y, z = read_csv(lpath, LANDMARKS_HEADER, ("int", "float", "float", "float"))
        xyz = np.stack([_f(x), _f(y), _f(z)], axis=-1)
        check_landmarks(lpath, _i(lid), xyz, _lines(lid), limits)
        landmarks = Landmarks(id=_i(lid), xyz_m=xyz)
    landmark_ids = landmarks.id if landmarks is not None else None
    robots: dict[str, RobotData] = {}
    for rname in robots_t.table:
        robots[rname] = _read_robot(
            root, toml_path, rname, robots_t.sub(rname), landmark_ids, limits
        )
    known = {"format", "version", "name", "units", "meta", "streams", "robots"}
    extra = sorted(set(doc) - known)
    if extra:
        logger.warning("%s: ignoring unknown keys %s", toml_path, extra)
    return Dataset(name=name, robots=robots, landmarks=landmarks, meta=meta)


__all__ = [
    "DEFAULT_LIMITS",
    "FEATURES_HEADER",
    "FORMAT_NAME",
    "GENERATOR",
    "GROUNDTRUTH_HEADER",
    "IMAGES_HEADER",
    "LANDMARKS_HEADER",
    "MANIFEST_NAME",
    "ODOMETRY_HEADERS",
    "RANGE_BEARING_HEADER",
    "ROBOT_STREAMS",
    "SUPPORTED_VERSIONS",
    "TRACKS_HEADER",
    "UNITS",
    "WORLD_STREAMS",
    "DatasetExistsError",
    "DatasetOutputError",
    "FormatLimits",
    "UnknownRobotError",
    "check_dataset_output",
    "check_robot_names",
    "dataset_robot_names",
    "is_written_dataset",
    "read_dataset",
    "update_calibration",
    "write_dataset",
]
