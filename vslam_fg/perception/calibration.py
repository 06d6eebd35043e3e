"""Camera intrinsics from views of a checkerboard (OpenCV's calibration).

The source is a video file or a folder of images. In each frame (grey),
:func:`cv2.findChessboardCorners` looks for the board's inner corners, :func:`cv2.cornerSubPix`
refines them, and :func:`cv2.calibrateCamera` fits ``K`` and the distortion
``(k1, k2, p1, p2, k3)`` (``k3`` fixed at zero by default, as is usual for moderate fields of
view) to all views. Views whose own reprojection RMS exceeds ``max_view_rms_px`` are dropped
and the fit is repeated once.

The project's camera model (``geometry.camera.PinholeCamera``, eq. (1)) is
``u = cx + alpha_x x / z``, ``v = cy + alpha_y y / z``: ``fx_px = alpha_x``,
``fy_px = alpha_y``, the principal point ``(cx_px, cy_px)``, and no distortion. The distortion
is estimated and reported so that a lens that needs it is seen, but the model cannot hold it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vslam_fg.errors import ConfigError, DegenerateError, FormatError
from vslam_fg.geometry.camera import PinholeCamera

FloatArray = NDArray[np.float64]
UInt8Array = NDArray[np.uint8]

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm")


@dataclass(frozen=True, kw_only=True)
class Board:
    """A checkerboard.

    Attributes:
        cols: inner corners along a row (OpenCV's pattern width; squares - 1).
        rows: inner corners along a column.
        square_m: side of a square, metres.
    """

    cols: int
    rows: int
    square_m: float

    def __post_init__(self) -> None:
        if self.cols < 2 or self.rows < 2:
            raise ConfigError(f"a board needs at least 2x2 inner corners, got {self}")
        if not (math.isfinite(self.square_m) and self.square_m > 0):
            raise ConfigError(f"square size must be positive, got {self.square_m}")

    def object_points(self) -> NDArray[np.float32]:
        """Inner corners in the board frame, (rows * cols, 3) float32, OpenCV's order."""
        j, i = np.mgrid[0 : self.rows, 0 : self.cols]
        pts = np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=-1) * self.square_m
        return np.asarray(pts, dtype=np.float32)


@dataclass(frozen=True, kw_only=True)
class CameraCalibrationParams:
    """Tunables of the checkerboard calibration.

    Attributes:
        min_views: fewer views with the board found is refused.
        max_frames: at most this many frames are examined (a video is sampled evenly).
        subpix_half_window_px: half-size of :func:`cv2.cornerSubPix`'s search window.
        max_view_rms_px: views whose reprojection RMS exceeds this are dropped.
        fix_k3: hold the radial coefficient ``k3`` at zero.
        min_depth_m: ``min_depth_m`` of the camera returned.
        max_depth_m: ``max_depth_m`` of the camera returned.
    """

    min_views: int = 8
    max_frames: int = 200
    subpix_half_window_px: int = 5
    max_view_rms_px: float = 1.0
    fix_k3: bool = True
    min_depth_m: float = 0.1
    max_depth_m: float = 12.0


@dataclass(frozen=True, kw_only=True)
class CameraCalibration:
    """The calibrated camera.

    Attributes:
        camera: the intrinsics (the distortion-free model).
        distortion: (5,) ``k1, k2, p1, p2, k3`` (OpenCV's model; not part of ``camera``).
        std_px: (4,) standard deviations of ``fx, fy, cx, cy`` (OpenCV's, from the fit's
            Jacobian and residual), pixels.
        rms_px: reprojection RMS of the views used, pixels (OpenCV's: per coordinate pair).
        frames: frames examined.
        views_used: views in the final fit.
        views_no_board: frames in which the board was not found.
        views_rejected: views found but dropped for a reprojection RMS above the limit.
        max_distortion_px: largest displacement the distortion makes at the image's corners
            and edge midpoints, pixels (how wrong the distortion-free model is there).
    """

    camera: PinholeCamera
    distortion: FloatArray
    std_px: FloatArray
    rms_px: float
    frames: int
    views_used: int
    views_no_board: int
    views_rejected: int
    max_distortion_px: float


def iter_frames(source: str | Path, max_frames: int) -> Iterator[tuple[str, UInt8Array]]:
    """Yield ``(name, grey image)`` from a video file or a folder of images.

    A folder yields its image files (by suffix, sorted by name), evenly sampled down to
    ``max_frames``; a video yields evenly spaced frames.

    Raises:
        FormatError: the source is missing, holds no image, or is not a readable video.
    """
    import cv2

    src = Path(source)
    if src.is_dir():
        files = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise FormatError(src, f"no image files ({', '.join(IMAGE_SUFFIXES)}) in the folder")
        idx = np.unique(np.linspace(0, len(files) - 1, min(max_frames, len(files))).astype(int))
        for i in idx:
            img = cv2.imread(str(files[i]), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise FormatError(files[i], "not a readable image")
            yield files[i].name, np.asarray(img, dtype=np.uint8)
        return
    if not src.exists():
        raise FormatError(src, "no such file or folder")
    if not src.is_file():
        raise FormatError(src, "expected a video file or a folder of images")
    cap = cv2.VideoCapture(str(src))
    try:
        if not cap.isOpened():
            raise FormatError(src, "not a video OpenCV can read")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        step = max(1, n // max_frames) if n > 0 else 1
        k = 0
        got = 0
        while got < max_frames:
            ok, frame = cap.read()
            if not ok:
                break
            if k % step == 0:
                grey = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
                got += 1
                yield f"frame {k}", np.asarray(grey, dtype=np.uint8)
            k += 1
        if k == 0:
            raise FormatError(src, "not a video OpenCV can read (no frame decoded)")
    finally:
        cap.release()


def find_board(grey: UInt8Array, board: Board, half_window_px: int) -> NDArray[np.float32] | None:
    """Find the board's inner corners in one grey image, (rows * cols, 1, 2) float32, or None."""
    import cv2

    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    found, corners = cv2.findChessboardCorners(grey, (board.cols, board.rows), None, flags)
    if not found or corners is None:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    w = half_window_px
    refined = cv2.cornerSubPix(grey, corners, (w, w), (-1, -1), crit)
    return np.asarray(refined, dtype=np.float32).reshape(-1, 1, 2)


def _fit(
    obj: list[NDArray[np.float32]],
    img: list[NDArray[np.float32]],
    size: tuple[int, int],
    fix_k3: bool,
) -> tuple[float, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Return ``(rms, K, dist (5,), std of (fx, fy, cx, cy) (4,), per-view rms)``."""
    import cv2

    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-12)
    rms, K, dist, rvecs, tvecs, std_in, _std_ex, _per = cv2.calibrateCameraExtended(
        obj, img, size, np.eye(3), np.zeros(5), flags=flags, criteria=crit
    )
    per_view = np.empty(len(obj))
    for i, (o, m) in enumerate(zip(obj, img, strict=True)):
        proj, _ = cv2.projectPoints(o, rvecs[i], tvecs[i], K, dist)
        d = proj.reshape(-1, 2) - m.reshape(-1, 2)
        per_view[i] = math.sqrt(float(np.mean(np.sum(d**2, axis=-1))))
    return (
        float(rms),
        np.asarray(K, np.float64),
        np.asarray(dist, np.float64).ravel()[:5],
        np.asarray(std_in, np.float64).ravel()[:4],
        per_view,
    )


def _max_distortion_px(K: FloatArray, dist: FloatArray, size: tuple[int, int]) -> float:
    """Largest pixel displacement of the distortion at the image corners and edge midpoints."""
    import cv2

    w, h = size
    pts = np.array(
        [[0, 0], [w / 2, 0], [w, 0], [w, h / 2], [w, h], [w / 2, h], [0, h], [0, h / 2]],
        dtype=np.float64,
    )
    und = cv2.undistortPoints(pts.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
    return float(np.max(np.linalg.norm(und - pts, axis=-1)))


def calibrate_camera(
    source: str | Path, board: Board, params: CameraCalibrationParams | None = None
) -> CameraCalibration:
    """Calibrate a camera from a checkerboard video or a folder of checkerboard images.

    Args:
        source: video file or folder of images.
        board: the checkerboard.
        params: tunables.

    Returns:
        The intrinsics, the distortion and the fit's statistics.

    Raises:
        FormatError: the source cannot be read, or its frames differ in size.
        DegenerateError: the board was found in fewer than ``min_views`` frames.
    """
    p = params if params is not None else CameraCalibrationParams()
    obj_pts = board.object_points()
    obj: list[NDArray[np.float32]] = []
    img: list[NDArray[np.float32]] = []
    size: tuple[int, int] | None = None
    frames = 0
    for name, grey in iter_frames(source, p.max_frames):
        frames += 1
        hw = (grey.shape[1], grey.shape[0])
        if size is None:
            size = hw
        elif hw != size:
            raise FormatError(
                source, f"{name} is {hw[0]}x{hw[1]} px, the first frame {size[0]}x{size[1]} px"
            )
        corners = find_board(grey, board, p.subpix_half_window_px)
        if corners is not None:
            obj.append(obj_pts)
            img.append(corners)
    no_board = frames - len(obj)
    if len(obj) < p.min_views or size is None:
        raise DegenerateError(
            f"{source}: the {board.cols}x{board.rows} board was found in {len(obj)} of "
            f"{frames} frames; need at least {p.min_views} (check --board: inner corners)"
        )
    rms, K, dist, std, per_view = _fit(obj, img, size, p.fix_k3)
    keep = per_view <= p.max_view_rms_px
    rejected = int((~keep).sum())
    if rejected:
        if int(keep.sum()) < p.min_views:
            raise DegenerateError(
                f"{source}: only {int(keep.sum())} views fit within {p.max_view_rms_px} px "
                f"(need {p.min_views}); the board detections disagree"
            )
        obj = [o for o, k in zip(obj, keep, strict=True) if k]
        img = [m for m, k in zip(img, keep, strict=True) if k]
        rms, K, dist, std, per_view = _fit(obj, img, size, p.fix_k3)
    camera = PinholeCamera(
        fx_px=float(K[0, 0]),
        fy_px=float(K[1, 1]),
        cx_px=float(K[0, 2]),
        cy_px=float(K[1, 2]),
        width_px=size[0],
        height_px=size[1],
        min_depth_m=p.min_depth_m,
        max_depth_m=p.max_depth_m,
    )
    return CameraCalibration(
        camera=camera,
        distortion=dist,
        std_px=std,
        rms_px=rms,
        frames=frames,
        views_used=len(obj),
        views_no_board=no_board,
        views_rejected=rejected,
        max_distortion_px=_max_distortion_px(K, dist, size),
    )
