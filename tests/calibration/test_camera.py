"""Camera intrinsics from rendered checkerboards with known intrinsics (target: within 1 %)."""

from __future__ import annotations

import io
import json
import tomllib
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest

from vslam_fg.cli.main import main
from vslam_fg.errors import DegenerateError
from vslam_fg.geometry.camera import PinholeCamera
from vslam_fg.io.dataset import read_dataset
from vslam_fg.perception.calibration import Board, calibrate_camera
from vslam_fg.sim.render_board import random_views, write_board_images, write_board_video

#: the renderer's camera: not square pixels, principal point off-centre
TRUTH = PinholeCamera(
    fx_px=600.0, fy_px=612.0, cx_px=328.0, cy_px=236.0, width_px=640, height_px=480
)
COLS, ROWS, SQUARE_M = 9, 6, 0.03
REL_TOL = 0.01


def _close(cam: PinholeCamera) -> list[float]:
    got = np.array([cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px])
    want = np.array([TRUTH.fx_px, TRUTH.fy_px, TRUTH.cx_px, TRUTH.cy_px])
    rel = np.abs(got / want - 1.0)
    assert np.all(rel <= REL_TOL), rel
    return [float(v) for v in rel]


def test_intrinsics_from_images_within_1_percent(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    views = random_views(TRUTH, COLS, ROWS, SQUARE_M, 20, rng)
    write_board_images(tmp_path / "imgs", TRUTH, views, COLS, ROWS, SQUARE_M, rng)
    res = calibrate_camera(tmp_path / "imgs", Board(cols=COLS, rows=ROWS, square_m=SQUARE_M))
    _close(res.camera)
    # OpenCV's stds of fx, fy, cx, cy are honest here: each error within four of them
    c = res.camera
    err = np.array([c.fx_px - 600.0, c.fy_px - 612.0, c.cx_px - 328.0, c.cy_px - 236.0])
    assert np.all(np.abs(err) <= 4 * res.std_px), (err, res.std_px)
    assert (res.camera.width_px, res.camera.height_px) == (640, 480)
    assert res.views_used == 20 and res.views_no_board == 0
    assert res.rms_px < 0.2


def test_cli_video_into_dataset_and_out_file(
    drive_folder: tuple[Path, Path], tmp_path: Path
) -> None:
    folder, _known = drive_folder
    before = read_dataset(folder).robots["robot0"].calibration
    rng = np.random.default_rng(12)
    views = random_views(TRUTH, COLS, ROWS, SQUARE_M, 16, rng)
    video = write_board_video(tmp_path / "board.avi", TRUTH, views, COLS, ROWS, SQUARE_M, rng)
    argv = ["calibrate", "camera", str(video), "--board", "9x6", "--square", "0.03"]
    buf = io.StringIO()
    with redirect_stdout(buf):
        assert main([*argv, "--dataset", str(folder)]) == 0
    doc = json.loads(buf.getvalue())
    assert doc["views_used"] == 16 and doc["views_rejected"] == 0
    assert 0 < doc["intrinsics"]["fx_px_std"] < 2.0
    assert doc["distortion"]["stored"] is False and set(doc["distortion"]) >= {"k1", "k2"}
    after = read_dataset(folder).robots["robot0"].calibration
    assert after.camera is not None and before.camera is not None
    _close(after.camera)
    assert after.mount == before.mount and after.wheels == before.wheels
    assert after.camera.max_depth_m == before.camera.max_depth_m
    # the same into a TOML file of its own
    out = tmp_path / "cam.toml"
    with redirect_stdout(io.StringIO()):
        assert main([*argv, "--out", str(out)]) == 0
    table = tomllib.loads(out.read_text())
    _close(PinholeCamera(**table["camera"]))
    assert "note" in table["distortion"]


def test_no_board_found_names_the_source(tmp_path: Path) -> None:
    rng = np.random.default_rng(13)
    views = random_views(TRUTH, COLS, ROWS, SQUARE_M, 3, rng)
    write_board_images(tmp_path / "imgs", TRUTH, views, COLS, ROWS, SQUARE_M, rng)
    with pytest.raises(DegenerateError, match=r"imgs.*found in 3 of 3 frames.*at least 8"):
        calibrate_camera(tmp_path / "imgs", Board(cols=COLS, rows=ROWS, square_m=SQUARE_M))
    with pytest.raises(DegenerateError, match="found in 0 of 3"):
        calibrate_camera(tmp_path / "imgs", Board(cols=7, rows=5, square_m=SQUARE_M))
