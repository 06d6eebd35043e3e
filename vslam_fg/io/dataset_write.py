"""The writer of the vslam_fg dataset format, version 1, and the safety of its output folder.

This module owns :func:`write_dataset` (each robot's CSV streams and its ``dataset.toml``
table, checked first by the stream checks of ``io/dataset_checks.py``), the manifest
``.vslam_fg-dataset.json`` it writes into every folder (:func:`is_written_dataset`), the
decision of which folder may be written or replaced (:func:`check_dataset_output`), and the
build in a hidden sibling folder swapped into place atomically (``renameat2`` on Linux, two
renames elsewhere), so that a crash never leaves a folder that reads as valid.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import glob
import json
import logging
import os
import shutil
import stat
import sys
import tempfile
from pathlib import Path, PurePosixPath
from typing import Any, cast

import numpy as np
import tomli_w

from vslam_fg.errors import ConfigError, FormatError, VslamError
from vslam_fg.files import atomic_write_text, require_regular_file, write_json
from vslam_fg.io.csvutil import (
    FloatArray,
    IntArray,
    read_bytes,
    shown,
    write_csv,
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
    TRACKS_HEADER,
    UNITS,
    DatasetExistsError,
    DatasetOutputError,
    FormatLimits,
)
from vslam_fg.records import (
    Dataset,
    OdometryStream,
    RobotCalibration,
    RobotData,
)

#: the dataset format's logger: its records keep the name they had before the format
#: was split into modules (``vslam_fg.io.dataset``).
logger = logging.getLogger("vslam_fg.io.dataset")

#: an empty odometry stream, to build a robot's calibration tables alone
_NO_ODOMETRY = OdometryStream(
    t_ns=np.zeros(0, np.int64), kind="wheel_angles", values=np.zeros((0, 2))
)


def _writer_check(what: str, fn: Any, *args: Any) -> Any:
    """Run a reader check on in-memory arrays; turn its FormatError into a ConfigError."""
    try:
        return fn(*args)
    except FormatError as e:
        prefix = f"{e.path}:{e.line}: " if e.line is not None else f"{e.path}: "
        msg = str(e)[len(prefix) :] if str(e).startswith(prefix) else str(e)
        plain = e.line is None or msg.startswith(("no rows", "only "))
        row = "" if plain or e.line is None else f" row {e.line - 1}"
        raise ConfigError(f"cannot write {what}{row}: {msg}") from None


def _check_finite(arr: FloatArray, what: str) -> None:
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{what} holds NaN or inf; the dataset format stores finite numbers")


def _check_t(t_ns: IntArray, what: str) -> None:
    if t_ns.shape[0] > 1 and np.any(np.diff(t_ns) < 0):
        raise ConfigError(f"{what}: t_ns must be non-decreasing")


def _check_strict(t_ns: IntArray, what: str) -> None:
    if t_ns.shape[0] > 1 and np.any(np.diff(t_ns) <= 0):
        raise ConfigError(f"{what}: t_ns must be strictly increasing (one sample per time)")


def _check_len(what: str, n: int, *arrays: Any) -> None:
    for a in arrays:
        if len(a) != n:
            raise ConfigError(f"{what}: arrays of different lengths ({n} and {len(a)})")


def _check_relpath(rel: str, what: str) -> None:
    problem = relpath_problem(rel)
    if problem is not None:
        raise ConfigError(f"{what}: image path {shown(rel)} {problem}")


def _robot_toml(robot: RobotData, streams: list[str]) -> dict[str, Any]:
    cal = robot.calibration
    table: dict[str, Any] = {"odometry_kind": robot.odometry.kind, "streams": streams}
    if cal.camera is not None:
        c = cal.camera
        table["camera"] = {
            "fx_px": float(c.fx_px),
            "fy_px": float(c.fy_px),
            "cx_px": float(c.cx_px),
            "cy_px": float(c.cy_px),
            "width_px": int(c.width_px),
            "height_px": int(c.height_px),
            "min_depth_m": float(c.min_depth_m),
            "max_depth_m": float(c.max_depth_m),
        }
    table["robot_T_cam"] = {
        "forward_m": float(cal.mount.forward_m),
        "height_m": float(cal.mount.height_m),
        "matrix": cal.mount.robot_T_cam().tolist(),
    }
    table["wheels"] = {
        "wheel_radius_m": float(cal.wheels.wheel_radius_m),
        "axle_length_m": float(cal.wheels.axle_length_m),
        "ticks_per_rev": int(cal.wheels.ticks_per_rev),
    }
    return table


def _check_calibration_limits(
    name: str, cal: RobotCalibration, limits: FormatLimits, err: Any
) -> None:
    """Refuse calibration values beyond the limits; ``err(key, msg)`` builds the exception."""
    w = cal.wheels
    checks: list[tuple[str, float, float]] = [
        ("wheels.wheel_radius_m", w.wheel_radius_m, limits.max_wheel_radius_m),
        ("wheels.axle_length_m", w.axle_length_m, limits.max_axle_length_m),
        ("wheels.ticks_per_rev", w.ticks_per_rev, limits.max_ticks_per_rev),
        ("robot_T_cam.forward_m", abs(cal.mount.forward_m), limits.max_mount_offset_m),
        ("robot_T_cam.height_m", abs(cal.mount.height_m), limits.max_mount_offset_m),
    ]
    c = cal.camera
    if c is not None:
        checks += [
            ("camera.width_px", c.width_px, limits.max_image_side_px),
            ("camera.height_px", c.height_px, limits.max_image_side_px),
            ("camera.fx_px", c.fx_px, limits.max_focal_px),
            ("camera.fy_px", c.fy_px, limits.max_focal_px),
            ("camera.max_depth_m", c.max_depth_m, limits.max_depth_m),
        ]
    for key, value, limit in checks:
        if not value <= limit:
            raise err(f"robots.{name}.{key}", f"{value!r} is impossible: the limit is {limit:g}")


def _write_robot(
    robot: RobotData,
    out: Path,
    image_root: Path | None,
    landmark_ids: IntArray | None,
    limits: FormatLimits,
) -> list[str]:
    """Write one robot's CSV streams into ``out`` and return the names of the streams written."""
    name = robot.name
    what = f"robot {name}"
    cal = robot.calibration

    def cal_err(key: str, msg: str) -> ConfigError:
        return ConfigError(f"{key}: {msg}")

    _check_calibration_limits(name, cal, limits, cal_err)
    out.mkdir()
    streams: list[str] = []
    odo = robot.odometry
    if odo.kind not in ODOMETRY_HEADERS:
        raise ConfigError(f"{what}: unknown odometry kind {odo.kind!r}")
    t = np.asarray(odo.t_ns, dtype=np.int64)
    vals = np.asarray(odo.values, dtype=np.float64)
    if vals.ndim != 2 or vals.shape[1] != 2:
        raise ConfigError(f"{what}: odometry values must be (N, 2), got {vals.shape}")
    _check_len(f"{what} odometry", len(t), vals)
    _check_finite(vals, f"{what} odometry")
    _check_strict(t, f"{what} odometry")
    path = out / "odometry.csv"
    _writer_check(
        f"{what} odometry",
        check_odometry,
        path,
        odo.kind,
        t,
        vals,
        csv_lines(len(t)),
        cal.wheels,
        limits,
    )
    write_csv(
        path, ODOMETRY_HEADERS[odo.kind], ("int", "float", "float"), (t, vals[:, 0], vals[:, 1])
    )
    streams.append("odometry")

    track_ids: IntArray | None = None
    if robot.track_truth is not None:
        tt = np.asarray(robot.track_truth, dtype=np.int64).reshape(-1, 2)
        path = out / "tracks.csv"
        _writer_check(
            f"{what} track_truth",
            check_tracks,
            path,
            tt[:, 0],
            tt[:, 1],
            csv_lines(tt.shape[0]),
            landmark_ids,
            out.parent / "landmarks.csv",
        )
        track_ids = tt[:, 0]

    if robot.features is not None:
        f = robot.features
        if cal.camera is None:
            raise ConfigError(f"{what} has features but no camera: pixels need intrinsics")
        ft = np.asarray(f.t_ns, dtype=np.int64)
        tid = np.asarray(f.track_id, dtype=np.int64)
        uv = np.asarray(f.uv_px, dtype=np.float64).reshape(-1, 2)
        _check_len(f"{what} features", len(ft), tid, uv)
        _check_finite(uv, f"{what} features")
        _check_t(ft, f"{what} features")
        path = out / "features.csv"
        rows = csv_lines(len(ft))
        _writer_check(
            f"{what} features", check_features, path, ft, tid, uv, rows, cal.camera, limits
        )
        if track_ids is not None:
            _writer_check(
                f"{what} features",
                check_feature_tracks,
                path,
                tid,
                rows,
                track_ids,
                out / "tracks.csv",
            )
        write_csv(
            path, FEATURES_HEADER, ("int", "int", "float", "float"), (ft, tid, uv[:, 0], uv[:, 1])
        )
        streams.append("features")

    if robot.range_bearing is not None:
        rb = robot.range_bearing
        rt = np.asarray(rb.t_ns, dtype=np.int64)
        lid = np.asarray(rb.landmark_id, dtype=np.int64)
        rng = np.asarray(rb.range_m, dtype=np.float64)
        brg = np.asarray(rb.bearing_rad, dtype=np.float64)
        _check_len(f"{what} range_bearing", len(rt), lid, rng, brg)
        _check_finite(rng, f"{what} range_bearing")
        _check_finite(brg, f"{what} range_bearing")
        _check_t(rt, f"{what} range_bearing")
        path = out / "range_bearing.csv"
        _writer_check(
            f"{what} range_bearing",
            check_range_bearing,
            path,
            lid,
            rng,
            brg,
            csv_lines(len(rt)),
            limits,
        )
        write_csv(path, RANGE_BEARING_HEADER, ("int", "int", "float", "float"), (rt, lid, rng, brg))
        streams.append("range_bearing")

    if robot.groundtruth is not None:
        g = robot.groundtruth
        gt = np.asarray(g.t_ns, dtype=np.int64)
        pose = np.asarray(g.pose_xyt, dtype=np.float64).reshape(-1, 3)
        _check_len(f"{what} groundtruth", len(gt), pose)
        _check_finite(pose, f"{what} groundtruth")
        _check_strict(gt, f"{what} groundtruth")
        path = out / "groundtruth.csv"
        _writer_check(
            f"{what} groundtruth", check_groundtruth, path, gt, pose, csv_lines(len(gt)), limits
        )
        write_csv(
            path,
            GROUNDTRUTH_HEADER,
            ("int", "float", "float", "float"),
            (gt, pose[:, 0], pose[:, 1], pose[:, 2]),
        )
        streams.append("groundtruth")

    if robot.images is not None:
        im = robot.images
        it = np.asarray(im.t_ns, dtype=np.int64)
        _check_len(f"{what} images", len(it), im.relpath)
        _check_t(it, f"{what} images")
        path = out / "images.csv"
        _writer_check(f"{what} images", check_image_times, path, it, csv_lines(len(it)))
        if im.relpath and image_root is None:
            raise ConfigError(
                f"{what} has images: pass image_root, the folder holding "
                f"<robot>/<path> image files, to write_dataset"
            )
        for rel in im.relpath:
            _check_relpath(rel, what)
            assert image_root is not None
            src = image_root / name / rel
            try:
                require_regular_file(src)
            except FormatError as e:
                raise ConfigError(f"{what}: image file {e}") from None
            dst = out / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
        write_csv(path, IMAGES_HEADER, ("int", "str"), (it, im.relpath))
        streams.append("images")

    if robot.track_truth is not None:
        tt = np.asarray(robot.track_truth, dtype=np.int64).reshape(-1, 2)
        write_csv(out / "tracks.csv", TRACKS_HEADER, ("int", "int"), (tt[:, 0], tt[:, 1]))
        streams.append("tracks")
    return streams


def _read_manifest(folder: Path) -> dict[str, Any] | None:
    """Return the manifest of a folder write_dataset wrote, or None if it has none."""
    path = folder / MANIFEST_NAME
    try:
        doc = json.loads(read_bytes(path).decode("utf-8"))
    except (VslamError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("generator") != GENERATOR:
        return None
    files = doc.get("files")
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        return None
    return doc


def _folder_entries(folder: Path) -> tuple[set[str], set[str]]:
    """Relative POSIX paths of the files (and symlinks) and of the sub-folders of a folder."""
    files: set[str] = set()
    dirs: set[str] = set()
    for top, subdirs, names in os.walk(folder, followlinks=False):
        rel_top = Path(top).relative_to(folder)
        for d in list(subdirs):
            rel = (rel_top / d).as_posix()
            if (Path(top) / d).is_symlink():
                files.add(rel)
                subdirs.remove(d)
            else:
                dirs.add(rel)
        for n in names:
            files.add((rel_top / n).as_posix())
    return files, dirs


def is_written_dataset(folder: str | os.PathLike[str]) -> bool:
    """Tell whether ``folder`` is a dataset write_dataset wrote (it holds the manifest)."""
    p = Path(folder)
    return p.is_dir() and not p.is_symlink() and _read_manifest(p) is not None


def check_dataset_output(folder: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Check, before any work, that :func:`write_dataset` may write ``folder``.

    A folder may be written when it does not exist (its parent folders are created), when it
    is an empty folder, or, with ``overwrite=True`` only, when it is a dataset vslam_fg wrote
    (it holds the manifest ``.vslam_fg-dataset.json``) that holds no file the manifest does
    not list. Anything else is refused, whatever ``overwrite`` says: a file, a symlink, a
    folder of other files, a dataset holding files the user added, a path under a file.

    Args:
        folder: the output folder.
        overwrite: replace an existing dataset written by vslam_fg (the CLI's ``--force``).

    Returns:
        The folder.

    Raises:
        DatasetExistsError: the folder exists and may not be replaced (one line, saying why).
        DatasetOutputError: the folder cannot be created (a path under a file, a symlink loop,
            no permission).
    """
    p = Path(folder)
    try:
        st = os.lstat(p)
    except (FileNotFoundError, NotADirectoryError):
        st = None
    except OSError as exc:
        raise DatasetOutputError(f"{p}: cannot use as output: {exc.strerror or exc}") from None
    if st is None:
        anc = p.parent
        while not os.path.lexists(anc) and anc != anc.parent:
            anc = anc.parent
        if os.path.lexists(anc) and not anc.is_dir():
            raise DatasetOutputError(f"{p}: cannot create the folder: {anc} is not a folder")
        return p
    if stat.S_ISLNK(st.st_mode):
        raise DatasetExistsError(
            f"{p} is a symbolic link; refusing to replace it (give the real folder)"
        )
    if not stat.S_ISDIR(st.st_mode):
        raise DatasetExistsError(f"{p} exists and is not a folder; refusing to replace it")
    try:
        empty = not any(p.iterdir())
    except OSError as exc:
        raise DatasetOutputError(f"{p}: cannot list: {exc.strerror or exc}") from None
    if empty:
        return p
    manifest = _read_manifest(p)
    if manifest is None:
        raise DatasetExistsError(
            f"{p} exists and is not a dataset written by vslam_fg (no valid {MANIFEST_NAME}); "
            "refusing to replace it"
        )
    if not overwrite:
        raise DatasetExistsError(
            f"{p} already exists (a dataset written by vslam_fg); pass overwrite=True "
            "(--force) to replace it"
        )
    listed = set(cast(list[str], manifest["files"])) | {MANIFEST_NAME}
    parents = {PurePosixPath(f).parent.as_posix() for f in listed}
    allowed_dirs = {str(q) for f in parents for q in [PurePosixPath(f), *PurePosixPath(f).parents]}
    files, dirs = _folder_entries(p)
    foreign = sorted((files - listed) | (dirs - allowed_dirs))
    if foreign:
        more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
        raise DatasetExistsError(
            f"{p} holds files vslam_fg did not write ({', '.join(foreign[:3])}{more}); "
            "refusing to replace it (move them out first)"
        )
    return p


def _dir_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o777 & ~mask


def _fsync_dir(d: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically with Linux ``renameat2(RENAME_EXCHANGE)``; False if unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _remove_stale_builds(dest: Path) -> None:
    """Remove the hidden build folders a killed write of ``dest`` left beside it."""
    parent = dest.parent
    if not parent.is_dir():
        return
    stem = glob.escape(dest.name)
    for tmp in parent.glob(f".{stem}.tmp-*"):
        if tmp.is_dir() and not tmp.is_symlink():
            logger.info("removing %s, left by an interrupted write", tmp)
            shutil.rmtree(tmp, ignore_errors=True)
    if is_written_dataset(dest):
        for old in parent.glob(f".{stem}.old-*"):
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old, ignore_errors=True)
    else:
        for old in parent.glob(f".{stem}.old-*"):
            logger.warning("%s holds the dataset an interrupted write replaced", old)


def write_dataset(
    dataset: Dataset,
    folder: str | os.PathLike[str],
    *,
    image_root: str | os.PathLike[str] | None = None,
    overwrite: bool = False,
    limits: FormatLimits = DEFAULT_LIMITS,
) -> Path:
    """Write a dataset folder in the vslam_fg format, version 1.

    The folder is built as a hidden sibling (``.<name>.tmp-XXXX``) holding the streams, then
    the manifest ``.vslam_fg-dataset.json``, then ``dataset.toml``, and swapped into place
    atomically. What may be replaced is decided by :func:`check_dataset_output`: a missing or
    empty folder is written; an existing dataset written by vslam_fg is replaced only with
    ``overwrite=True``; anything else is refused.

    Args:
        dataset: what to write. Every float must be finite, every stream sorted by t_ns,
            odometry and groundtruth strictly increasing, and every value within ``limits``.
        folder: output folder.
        image_root: folder holding the image files as ``<robot>/<relpath>`` (e.g. the folder
            of a dataset being copied, even ``folder`` itself); needed when a robot has images.
        overwrite: replace an existing dataset folder written by vslam_fg.
        limits: the magnitudes accepted (the reader's, by default).

    Returns:
        The folder written.

    Raises:
        DatasetExistsError: the folder exists and may not be replaced.
        DatasetOutputError: the folder cannot be created.
        ConfigError: the dataset cannot be stored (NaN, unsorted stream, a value beyond the
            limits, bad robot name...), naming the robot, the stream and the row.
        OSError: the disk refused a write (full, read-only...); the old folder is left as
            it was and the build folder is removed.
    """
    dest = Path(folder)
    check_dataset_output(dest, overwrite=overwrite)
    for key, val in dataset.meta.items():
        if not isinstance(key, str) or not isinstance(val, str):
            raise ConfigError(f"dataset meta must map strings to strings, got {key!r}: {val!r}")
    for key, robot in dataset.robots.items():
        if key != robot.name or not NAME_RE.match(key):
            raise ConfigError(
                f"robot {key!r}: the name must match its key and {NAME_RE.pattern} "
                "(it is used as a folder name)"
            )
        if key in RESERVED_NAMES:
            raise ConfigError(f"robot name {key!r} is reserved")

    src_images = Path(image_root) if image_root is not None else None
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DatasetOutputError(f"{dest}: cannot create the folder: {exc.strerror}") from None
    _remove_stale_builds(dest)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    try:
        os.chmod(tmp, _dir_mode())
        doc: dict[str, Any] = {
            "format": FORMAT_NAME,
            "version": 1,
            "name": dataset.name,
            "units": dict(UNITS),
            "meta": dict(dataset.meta),
        }
        world_streams: list[str] = []
        landmark_ids: IntArray | None = None
        if dataset.landmarks is not None:
            lm = dataset.landmarks
            lid = np.asarray(lm.id, dtype=np.int64)
            xyz = np.asarray(lm.xyz_m, dtype=np.float64).reshape(-1, 3)
            _check_len("landmarks", len(lid), xyz)
            _check_finite(xyz, "landmarks")
            path = tmp / "landmarks.csv"
            _writer_check("landmarks", check_landmarks, path, lid, xyz, csv_lines(len(lid)), limits)
            write_csv(
                path,
                LANDMARKS_HEADER,
                ("int", "float", "float", "float"),
                (lid, xyz[:, 0], xyz[:, 1], xyz[:, 2]),
            )
            world_streams.append("landmarks")
            landmark_ids = lid
        doc["streams"] = world_streams
        robots: dict[str, Any] = {}
        for name, robot in dataset.robots.items():
            streams = _write_robot(robot, tmp / name, src_images, landmark_ids, limits)
            robots[name] = _robot_toml(robot, streams)
        doc["robots"] = robots
        text = tomli_w.dumps(doc)
        files, _dirs = _folder_entries(tmp)
        manifest = {
            "generator": GENERATOR,
            "format": FORMAT_NAME,
            "version": 1,
            "files": sorted(files | {"dataset.toml"}),
        }
        write_json(tmp / MANIFEST_NAME, manifest)
        atomic_write_text(tmp / "dataset.toml", text)
        _fsync_dir(tmp)
        # the folder may have changed while the dataset was built: check again
        check_dataset_output(dest, overwrite=overwrite)
        if os.path.lexists(dest):
            if _exchange(tmp, dest):
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                trash = Path(tempfile.mkdtemp(prefix=f".{dest.name}.old-", dir=dest.parent))
                trash.rmdir()
                dest.rename(trash)
                tmp.rename(dest)
                shutil.rmtree(trash, ignore_errors=True)
        else:
            tmp.rename(dest)
        _fsync_dir(dest.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info("wrote dataset %s (%d robots) to %s", dataset.name, len(dataset.robots), dest)
    return dest


__all__ = ["check_dataset_output", "is_written_dataset", "write_dataset"]


def update_calibration(
    folder: str | os.PathLike[str],
    robot: str,
    calibration: RobotCalibration,
    *,
    limits: FormatLimits = DEFAULT_LIMITS,
) -> Path:
    """Replace one robot's calibration tables in a dataset's ``dataset.toml``, atomically.

    The robot's ``camera``, ``robot_T_cam`` (with its matrix) and ``wheels`` tables are
    written from ``calibration``; every other key of the file (format, meta, streams, the
    other robots) is kept. The new file replaces the old one with the atomic writer, so a
    crash leaves the old calibration or the new one.

    Args:
        folder: the dataset folder.
        robot: the robot's name in the dataset.
        calibration: the new calibration (its camera may be None only if the robot has no
            camera table and no features).
        limits: the format's magnitudes (the same ones the writer enforces).

    Returns:
        The path of ``dataset.toml``.

    Raises:
        FormatError: the folder has no readable ``dataset.toml``.
        UnknownRobotError: the robot is not in the dataset.
        ConfigError: a value beyond the limits, or a camera removed from a robot with features.
    """
    from vslam_fg.config import parse_toml
    from vslam_fg.io.dataset_format import check_robot_names

    path = require_regular_file(Path(folder) / "dataset.toml")
    doc = parse_toml(read_bytes(path), path)
    robots = doc.get("robots")
    if not isinstance(robots, dict):
        raise FormatError(path, "robots: expected a table")
    check_robot_names([robot], list(robots), where=str(folder))
    table = robots[robot]
    if not isinstance(table, dict):
        raise FormatError(path, f"robots.{robot}: expected a table")

    def cal_err(key: str, msg: str) -> ConfigError:
        return ConfigError(f"{key}: {msg}")

    _check_calibration_limits(robot, calibration, limits, cal_err)
    streams = table.get("streams", [])
    if calibration.camera is None and isinstance(streams, list) and "features" in streams:
        raise ConfigError(f"robots.{robot}: has features but the calibration has no camera")
    fake = RobotData(name=robot, calibration=calibration, odometry=_NO_ODOMETRY)
    new = _robot_toml(fake, [])
    for key in ("camera", "robot_T_cam", "wheels"):
        if key in new:
            table[key] = new[key]
        else:
            table.pop(key, None)
    return atomic_write_text(path, tomli_w.dumps(doc))
