"""Render a checkerboard seen by a known pinhole camera: test data for camera calibration.

The board lies in its own plane ``Z = 0`` with inner corner ``(i, j)`` at
``(i square_m, j square_m, 0)``; a view is the pose ``cam_T_board`` (rotation, translation)
in the camera frame of ``geometry/camera.py`` (x right, y down, z forward). A board point
``(X, Y)`` maps to the pixel ``K [r1 r2 t] (X, Y, 1)``: a homography, so the image is exact
with :func:`cv2.warpPerspective` of a high-resolution board texture, rendered at
``supersample`` times the resolution (pixel centres kept: ``u_super = s u + (s - 1) / 2``)
and averaged down by blocks (anti-aliasing). Mild Gaussian noise comes from the injected
generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vslam_fg.errors import ConfigError
from vslam_fg.files import atomic_write_bytes
from vslam_fg.geometry.camera import PinholeCamera, project

FloatArray = NDArray[np.float64]
UInt8Array = NDArray[np.uint8]


@dataclass(frozen=True, kw_only=True)
class BoardView:
    """One pose of the board in the camera frame.

    Attributes:
        cam_R_board: (3, 3) rotation.
        cam_t_board: (3,) position of the board's first inner corner, metres.
    """

    cam_R_board: FloatArray
    cam_t_board: FloatArray


@dataclass(frozen=True, kw_only=True)
class BoardRender:
    """How the board images are drawn.

    Attributes:
        texture_px_per_square: texture resolution.
        supersample: render at this many times the resolution, then average by blocks.
        noise_std: Gaussian noise std, grey levels (of 255).
        background: grey level outside the board.
        margin_squares: white border around the squares, in squares.
    """

    texture_px_per_square: int = 64
    supersample: int = 3
    noise_std: float = 2.0
    background: int = 110
    margin_squares: float = 1.0


def _rot(axis: FloatArray, angle: float) -> FloatArray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.asarray(np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K)


def board_corners(cols: int, rows: int, square_m: float) -> FloatArray:
    """Inner corners in the board frame, (rows * cols, 3), row by row (OpenCV's order)."""
    j, i = np.mgrid[0:rows, 0:cols]
    return np.stack([i.ravel() * square_m, j.ravel() * square_m, np.zeros(i.size)], axis=-1)


def _outline(cols: int, rows: int, square_m: float, margin: float) -> FloatArray:
    m = margin * square_m + square_m
    x0, y0, x1, y1 = -m, -m, (cols - 1) * square_m + m, (rows - 1) * square_m + m
    return np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])


def _project(camera: PinholeCamera, view: BoardView, p: FloatArray) -> FloatArray:
    """Pixels (N, 2) of board-frame points, eq. (1) through ``geometry.camera.project``."""
    return project(camera, p @ view.cam_R_board.T + view.cam_t_board)


def random_views(
    camera: PinholeCamera,
    cols: int,
    rows: int,
    square_m: float,
    n: int,
    rng: np.random.Generator,
    *,
    distance_m: tuple[float, float] = (0.5, 1.1),
    max_tilt_deg: float = 35.0,
    margin_px: float = 15.0,
) -> list[BoardView]:
    """Draw ``n`` varied board poses whose whole board (with its border) is in the image.

    Each view tilts the board by up to ``max_tilt_deg`` about a random in-plane axis, spins it
    about the optical axis by up to 30 degrees, and places its centre at a random depth in
    ``distance_m`` and a random image position.
    """
    if n < 1:
        raise ConfigError(f"need at least one view, got {n}")
    centre = np.array([(cols - 1) * square_m / 2, (rows - 1) * square_m / 2, 0.0])
    outline = _outline(cols, rows, square_m, 1.0)
    views: list[BoardView] = []
    for _ in range(200 * n):
        if len(views) == n:
            break
        phi = rng.uniform(0, 2 * math.pi)
        tilt = math.radians(rng.uniform(5.0, max_tilt_deg))
        R = _rot(np.array([math.cos(phi), math.sin(phi), 0.0]), tilt) @ _rot(
            np.array([0.0, 0.0, 1.0]), math.radians(rng.uniform(-30.0, 30.0))
        )
        z = rng.uniform(*distance_m)
        u = rng.uniform(0.3, 0.7) * camera.width_px
        v = rng.uniform(0.3, 0.7) * camera.height_px
        c_cam = np.array(
            [(u - camera.cx_px) / camera.fx_px * z, (v - camera.cy_px) / camera.fy_px * z, z]
        )
        view = BoardView(cam_R_board=R, cam_t_board=c_cam - R @ centre)
        q = outline @ R.T + view.cam_t_board
        if np.any(q[:, 2] <= 0.05):
            continue
        uv = _project(camera, view, outline)
        if (
            np.all(uv[:, 0] >= margin_px)
            and np.all(uv[:, 0] <= camera.width_px - margin_px)
            and np.all(uv[:, 1] >= margin_px)
            and np.all(uv[:, 1] <= camera.height_px - margin_px)
        ):
            views.append(view)
    if len(views) < n:
        raise ConfigError(f"found only {len(views)} of {n} board poses inside the image")
    return views


def _texture(cols: int, rows: int, render: BoardRender) -> tuple[UInt8Array, float]:
    """The board texture and its pixel offset of the first inner corner (texture pixels)."""
    s = render.texture_px_per_square
    n_x, n_y = cols + 1, rows + 1
    margin = round(render.margin_squares * s)
    img = np.full((n_y * s + 2 * margin, n_x * s + 2 * margin), 255, np.uint8)
    for j in range(n_y):
        for i in range(n_x):
            if (i + j) % 2 == 0:
                img[
                    margin + j * s : margin + (j + 1) * s, margin + i * s : margin + (i + 1) * s
                ] = 0
    # pixel centres are at integers: the edge between texture pixels a-1 and a is at a - 0.5
    return img, float(margin + s) - 0.5


def render_board(
    camera: PinholeCamera,
    view: BoardView,
    cols: int,
    rows: int,
    square_m: float,
    rng: np.random.Generator,
    render: BoardRender | None = None,
) -> UInt8Array:
    """Render one grey (H, W) uint8 image of the board seen from ``view``.

    Args:
        camera: the true intrinsics (no distortion).
        view: the board's pose in the camera frame.
        cols: inner corners per row (OpenCV's pattern width).
        rows: inner corners per column.
        square_m: side of a square, metres.
        rng: noise generator.
        render: drawing settings.
    """
    import cv2

    r = render if render is not None else BoardRender()
    tex, off = _texture(cols, rows, r)
    s = r.supersample
    K = np.array(
        [
            [s * camera.fx_px, 0.0, s * camera.cx_px + (s - 1) / 2],
            [0.0, s * camera.fy_px, s * camera.cy_px + (s - 1) / 2],
            [0.0, 0.0, 1.0],
        ]
    )
    # texture pixel (a, b) (centre at integers) -> board metres; corner (0, 0) at ``off``
    px_m = square_m / r.texture_px_per_square
    S = np.array([[px_m, 0.0, -off * px_m], [0.0, px_m, -off * px_m], [0.0, 0.0, 1.0]])
    Rt = np.column_stack([view.cam_R_board[:, 0], view.cam_R_board[:, 1], view.cam_t_board])
    H = K @ Rt @ S
    big = cv2.warpPerspective(
        tex,
        H,
        (camera.width_px * s, camera.height_px * s),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=r.background,
    )
    small = (
        big.reshape(camera.height_px, s, camera.width_px, s).astype(np.float64).mean(axis=(1, 3))
    )
    noisy = small + rng.normal(0.0, r.noise_std, small.shape)
    return np.asarray(np.clip(np.round(noisy), 0, 255), dtype=np.uint8)


def write_board_images(
    folder: str | Path,
    camera: PinholeCamera,
    views: list[BoardView],
    cols: int,
    rows: int,
    square_m: float,
    rng: np.random.Generator,
    render: BoardRender | None = None,
) -> list[Path]:
    """Render every view to ``folder/board_NNN.png`` (atomic writes); return the paths."""
    import cv2

    out: list[Path] = []
    for k, view in enumerate(views):
        img = render_board(camera, view, cols, rows, square_m, rng, render)
        ok, buf = cv2.imencode(".png", img)
        if not ok:
            raise OSError(f"could not encode board image {k}")
        out.append(atomic_write_bytes(Path(folder) / f"board_{k:03d}.png", buf.tobytes()))
    return out


def write_board_video(
    path: str | Path,
    camera: PinholeCamera,
    views: list[BoardView],
    cols: int,
    rows: int,
    square_m: float,
    rng: np.random.Generator,
    render: BoardRender | None = None,
    *,
    fps: float = 10.0,
) -> Path:
    """Render every view as one frame of an MJPG ``.avi`` video; return its path.

    OpenCV's writer writes to a file of its own, so the video is encoded in a temporary
    folder and its bytes then go through the atomic writer.
    """
    import tempfile

    import cv2

    with tempfile.TemporaryDirectory(prefix="vslam-fg-board-") as d:
        tmp = Path(d) / "board.avi"
        writer = cv2.VideoWriter(
            str(tmp),
            cv2.VideoWriter.fourcc(*"MJPG"),
            fps,
            (camera.width_px, camera.height_px),
            False,
        )
        if not writer.isOpened():
            raise OSError(f"could not open a video writer for {path}")
        try:
            for view in views:
                writer.write(render_board(camera, view, cols, rows, square_m, rng, render))
        finally:
            writer.release()
        return atomic_write_bytes(path, tmp.read_bytes())
