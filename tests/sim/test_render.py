"""The image renderer: blob centres, occlusion, wall rows of eq. (1), determinism, datasets."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vslam_fg.geometry import se2
from vslam_fg.geometry.camera import CameraMount, PinholeCamera
from vslam_fg.io.dataset import read_dataset, write_dataset
from vslam_fg.sim.render import (
    BOX,
    BOX_TOP,
    CEILING,
    FLOOR,
    WALL,
    RenderStyle,
    poses_at_times,
    render_dataset_images,
    render_frame,
    render_view,
    render_view_rgb,
)
from vslam_fg.sim.scenario import load_scenario
from vslam_fg.sim.sensors import poses_at, visible_pairs
from vslam_fg.sim.simulator import simulate, simulate_robot
from vslam_fg.sim.world import Box, World

#: blob centroid vs projected pixel (the brief's tolerance)
CENTRE_TOL_PX = 1.0
#: wall top / floor line rows vs eq. (1)
ROW_TOL_PX = 1.0
#: dark-pixel threshold of the blob detector (the disc is 15, faces are > 80)
DARK_GRAY = 60
#: geodesic interpolation vs the simulator's exact arcs
POSE_TOL = 1e-9

CAM = PinholeCamera.from_fov(width_px=640, height_px=480, hfov_deg=50.0, max_depth_m=12.0)
MOUNT = CameraMount(forward_m=0.1, height_m=0.3)
#: robot pose putting the optical centre at the world origin, looking along +x
POSE = np.array([-0.1, 0.0, 0.0])


def _world(
    walls: list[list[list[float]]],
    boxes: tuple[Box, ...] = (),
    xyz: list[list[float]] | None = None,
    normals: list[list[float]] | None = None,
) -> World:
    pts = np.array(xyz if xyz is not None else [[5.0, 0.0, 1.0]], dtype=np.float64)
    nrm = np.array(normals if normals is not None else [[-1.0, 0.0]] * len(pts))
    return World(
        name="test",
        bounds_m=np.array([-10.0, -10.0, 10.0, 10.0]),
        walls_xy_m=np.array(walls, dtype=np.float64).reshape(-1, 2, 2),
        boxes=boxes,
        rooms=(),
        feature_id=np.arange(pts.shape[0], dtype=np.int64),
        xyz_m=pts,
        normal_xy=nrm / np.linalg.norm(nrm, axis=1, keepdims=True),
    )


def _expected_uv(xyz: np.ndarray) -> np.ndarray:
    """Eq. (1) for the optical centre at the origin looking along +x (independent of the code)."""
    depth = xyz[:, 0]
    u = CAM.cx_px + CAM.fx_px * (-xyz[:, 1]) / depth
    v = CAM.cy_px + CAM.fy_px * (-(xyz[:, 2] - MOUNT.height_m)) / depth
    return np.stack([u, v], axis=1)


def _dark_centroid(gray: np.ndarray, uv: np.ndarray, half: int) -> tuple[np.ndarray, int]:
    """Darkness-weighted centroid (u, v) of a window around ``uv``, and its dark-pixel count."""
    u0, v0 = round(float(uv[0])), round(float(uv[1]))
    win = gray[v0 - half : v0 + half + 1, u0 - half : u0 + half + 1].astype(np.float64)
    w = np.clip(DARK_GRAY - win, 0.0, None)  # darkness below the threshold
    rr, cc = np.mgrid[0 : win.shape[0], 0 : win.shape[1]]
    centre = np.array([(w * cc).sum() / w.sum() + u0 - half, (w * rr).sum() / w.sum() + v0 - half])
    return centre, int(np.count_nonzero(w))


def test_blob_centred_on_projection() -> None:
    # sub-pixel positions on a wall at x = 5 and on a nearer one at x = 2.5 (different sizes)
    xyz = [
        [5.0, 0.9137, 1.2345],
        [5.0, -1.2771, 0.55],
        [5.0, 1.1, 1.91],
        [2.5, -0.4321, 0.777],
        [2.5, 0.2, 0.2],
    ]
    walls = [[[5.0, -5.0], [5.0, 5.0]], [[2.5, -0.6], [2.5, -0.35]], [[2.5, 0.15], [2.5, 0.3]]]
    world = _world(walls, xyz=xyz)
    frame = render_frame(world, CAM, MOUNT, POSE)
    np.testing.assert_array_equal(frame.landmark_idx, np.arange(len(xyz)))
    expected = _expected_uv(np.array(xyz))
    np.testing.assert_allclose(frame.uv_px, expected, atol=1e-9)
    # nearer landmarks get larger blobs
    assert frame.radius_px[3] > frame.radius_px[0]
    for k in range(len(xyz)):
        half = math.ceil(frame.radius_px[k] * RenderStyle().blob_ring_ratio) + 2
        centre, n_dark = _dark_centroid(frame.gray, expected[k], half)
        assert n_dark >= 4
        assert np.all(np.abs(centre - expected[k]) < CENTRE_TOL_PX), (k, centre, expected[k])


def test_landmark_behind_wall_not_drawn() -> None:
    # a short wall at x = 2 hides the landmark at (4, 0.1, 1.0); the one at (4, 1.5, 1.0) shows
    walls = [[[4.0, -5.0], [4.0, 5.0]], [[2.0, -0.5], [2.0, 0.5]]]
    xyz = [[4.0, 0.1, 1.0], [4.0, 1.5, 1.0]]
    world = _world(walls, xyz=xyz)
    frame = render_frame(world, CAM, MOUNT, POSE)
    np.testing.assert_array_equal(frame.landmark_idx, [1])
    uv = _expected_uv(np.array(xyz))
    u, v = (round(float(c)) for c in uv[0])
    # the hidden landmark's pixels show the occluding wall: wall class, its depth, no blob
    assert frame.surface[v, u] == WALL
    assert frame.depth_m[v, u] == pytest.approx(2.0, abs=1e-9)
    assert frame.gray[v - 6 : v + 7, u - 6 : u + 7].min() >= DARK_GRAY
    # ...and the visible one is drawn
    _, n_dark = _dark_centroid(frame.gray, uv[1], 4)
    assert n_dark >= 4


@pytest.mark.parametrize("depth_m", [3.0, 7.5])
def test_wall_rows_follow_eq1(depth_m: float) -> None:
    world = _world([[[depth_m, -20.0], [depth_m, 20.0]]], xyz=[[depth_m, 15.0, 1.0]])
    style = RenderStyle()
    frame = render_frame(world, CAM, MOUNT, POSE, style=style)
    v_top = CAM.cy_px - CAM.fy_px * (style.wall_height_m - MOUNT.height_m) / depth_m
    v_floor = CAM.cy_px + CAM.fy_px * MOUNT.height_m / depth_m
    for col in (100, 320, 555):
        rows = np.flatnonzero(frame.surface[:, col] == WALL)
        assert np.all(np.diff(rows) == 1)  # one run
        assert abs(rows[0] - max(v_top, 0.0)) <= ROW_TOL_PX
        assert abs(rows[-1] + 1 - v_floor) <= ROW_TOL_PX
        np.testing.assert_allclose(frame.depth_m[rows, col], depth_m, atol=1e-9)
        assert np.all(frame.surface[rows[-1] + 1 :, col] == FLOOR)
        assert np.all(frame.surface[: rows[0], col] == CEILING)
        # the image changes at the floor line (skirting / floor boundary)
        g = frame.gray[:, col].astype(int)
        assert abs(g[rows[-1]] - g[rows[-1] + 2]) > 3
    if v_top > 0:
        assert frame.surface[0, 320] == CEILING


def test_box_occludes_wall_only_below_its_top() -> None:
    tall = Box(name="tall", center_xy_m=(2.2, 0.0), size_xy_m=(0.4, 2.0), yaw_rad=0.0, height_m=1.0)
    world = _world([[[5.0, -20.0], [5.0, 20.0]]], boxes=(tall,), xyz=[[5.0, 15.0, 1.0]])
    frame = render_frame(world, CAM, MOUNT, POSE)
    d_box = 2.0
    v_box_top = CAM.cy_px + CAM.fy_px * (MOUNT.height_m - 1.0) / d_box
    v_box_bot = CAM.cy_px + CAM.fy_px * MOUNT.height_m / d_box
    col = 320
    rows = np.flatnonzero(frame.surface[:, col] == BOX)
    assert abs(rows[0] - v_box_top) <= ROW_TOL_PX and abs(rows[-1] + 1 - v_box_bot) <= ROW_TOL_PX
    above = np.flatnonzero(frame.surface[: rows[0], col] == WALL)
    assert above.size >= rows[0] - 1  # the wall shows above the box
    np.testing.assert_allclose(frame.depth_m[above, col], 5.0, atol=1e-9)

    # a box lower than the camera shows its top between its front and back top edges
    low = dataclasses.replace(tall, name="low", height_m=0.2)
    frame = render_frame(_world([[[5.0, -20.0], [5.0, 20.0]]], boxes=(low,)), CAM, MOUNT, POSE)
    v_back = CAM.cy_px + CAM.fy_px * (MOUNT.height_m - 0.2) / 2.4
    v_front = CAM.cy_px + CAM.fy_px * (MOUNT.height_m - 0.2) / 2.0
    rows = np.flatnonzero(frame.surface[:, col] == BOX_TOP)
    assert abs(rows[0] - v_back) <= ROW_TOL_PX and abs(rows[-1] + 1 - v_front) <= ROW_TOL_PX


def test_deterministic_uint8_of_camera_size() -> None:
    sc = load_scenario("office")
    robot = sc.robots[0]
    pose = np.array([1.5, 6.0, 0.1])
    a = render_view(sc.world, robot.camera, robot.mount, pose)
    b = render_view(sc.world, robot.camera, robot.mount, pose)
    assert a.dtype == np.uint8 and a.shape == (robot.camera.height_px, robot.camera.width_px)
    np.testing.assert_array_equal(a, b)
    rgb = render_view_rgb(sc.world, robot.camera, robot.mount, pose)
    assert rgb.dtype == np.uint8 and rgb.shape == (*a.shape, 3)
    # not flat: walls, floor, ceiling and blobs give a wide range of grey levels
    assert a.std() > 15 and a.min() < DARK_GRAY and a.max() > 200


def test_renderer_and_sensor_agree_on_office() -> None:
    sc = load_scenario("office")
    robot = sc.robots[0]
    poses = np.array([[1.5, 6.0, 0.0], [4.6, 7.5, np.pi / 2], [12.0, 3.6, np.pi]])
    pairs = visible_pairs(sc.world, robot.camera, robot.mount, poses, sc.features)
    for f, pose in enumerate(poses):
        frame = render_frame(
            sc.world,
            robot.camera,
            robot.mount,
            pose,
            max_incidence_deg=sc.features.max_incidence_deg,
        )
        sel = pairs.frame == f
        assert sel.sum() > 5
        np.testing.assert_array_equal(frame.landmark_idx, pairs.landmark_idx[sel])
        np.testing.assert_allclose(frame.uv_px, pairs.uv_px[sel], atol=1e-9)


def test_dataset_images_round_trip(tmp_path: Path) -> None:
    import cv2

    sc = dataclasses.replace(load_scenario("office"), max_duration_s=3.0)
    assert simulate(sc).robots["robot0"].images is None  # off by default
    ds = simulate(sc, images_every=15)
    im = ds.robots["robot0"].images
    assert im is not None
    assert im.relpath[:2] == ("images/000000.png", "images/000015.png")
    written = render_dataset_images(ds, sc, tmp_path / "render")
    assert written == {"robot0": len(im.relpath)}
    write_dataset(ds, tmp_path / "ds", image_root=tmp_path / "render")
    back = read_dataset(tmp_path / "ds")
    bim = back.robots["robot0"].images
    assert bim is not None and bim.relpath == im.relpath
    np.testing.assert_array_equal(bim.t_ns, im.t_ns)
    gt = ds.robots["robot0"].groundtruth
    assert gt is not None
    pose = poses_at_times(gt, im.t_ns[1:2])[0]
    png = cv2.imread(str(tmp_path / "ds" / "robot0" / im.relpath[1]), cv2.IMREAD_UNCHANGED)
    expected = render_view(
        sc.world,
        sc.robots[0].camera,
        sc.robots[0].mount,
        pose,
        max_incidence_deg=sc.features.max_incidence_deg,
    )
    np.testing.assert_array_equal(png, expected)


def test_parallel_rendering_writes_the_same_images(tmp_path: Path) -> None:
    """Two worker processes write byte-identical PNGs to one (a frame is a function of its pose)."""
    sc = dataclasses.replace(load_scenario("office"), max_duration_s=2.0)
    ds = simulate(sc, images_every=1)
    im = ds.robots["robot0"].images
    assert im is not None and len(im.relpath) > 24  # more than one chunk of work
    one = render_dataset_images(ds, sc, tmp_path / "one", workers=1)
    two = render_dataset_images(ds, sc, tmp_path / "two", workers=2)
    assert one == two == {"robot0": len(im.relpath)}
    for rel in im.relpath:
        a = (tmp_path / "one" / "robot0" / rel).read_bytes()
        assert a == (tmp_path / "two" / "robot0" / rel).read_bytes(), rel


def test_images_rendered_during_the_drive_are_those_rendered_after(tmp_path: Path) -> None:
    """StreamingRenderer (mid-drive chunks and the last one) writes the same PNG bytes."""
    sc = dataclasses.replace(load_scenario("office"), max_duration_s=6.0)
    ds = simulate(sc, images_every=3, render_to=tmp_path / "during")
    im = ds.robots["robot0"].images
    assert im is not None and len(im.relpath) > 24  # one chunk sent mid-drive (tick 500)
    after = render_dataset_images(ds, sc, tmp_path / "after", workers=1)
    assert after == {"robot0": len(im.relpath)}
    files = sorted((tmp_path / "during" / "robot0" / "images").iterdir())
    assert [f"images/{f.name}" for f in files] == list(im.relpath)
    for rel in im.relpath:
        a = (tmp_path / "during" / "robot0" / rel).read_bytes()
        assert a == (tmp_path / "after" / "robot0" / rel).read_bytes(), rel


def test_geodesic_interpolation_recovers_camera_poses() -> None:
    sc = dataclasses.replace(load_scenario("office"), max_duration_s=8.0)
    streams = np.random.default_rng(3).spawn(2)
    data, motion = simulate_robot(sc, sc.robots[0], streams[0], streams[1])
    assert data.groundtruth is not None
    t_q = np.array([0, 66_666_667, 1_033_333_333, 4_966_666_667, int(motion.t_ns[-1])])
    exact = poses_at(t_q, motion.t_ns, motion.pose_xyt, motion.ground_v_w)
    np.testing.assert_allclose(poses_at_times(data.groundtruth, t_q), exact, atol=POSE_TOL)


def test_importing_simulator_and_renderer_does_not_import_cv2() -> None:
    code = (
        "import sys, vslam_fg.sim.simulator, vslam_fg.sim.render; "
        "assert 'cv2' not in sys.modules, 'cv2 imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_bad_style_and_camera_height() -> None:
    from vslam_fg.errors import ConfigError

    with pytest.raises(ConfigError, match="blob_ring_ratio"):
        RenderStyle(blob_ring_ratio=0.5)
    world = _world([[[5.0, -5.0], [5.0, 5.0]]])
    with pytest.raises(ConfigError, match="camera height"):
        render_view(world, CAM, CameraMount(height_m=3.0), POSE)


# --------------------------------------------------------------------------- landmark patches


#: the X-junction's saddle (cornerSubPix from the rounded projection) vs eq. (1), pixels
SADDLE_TOL_PX = 0.5
#: camera effects off: a clean image for exact geometry
CLEAN = RenderStyle(noise_std_gray=0.0, exposure_range=0.0)


def _wall_world(rng: np.random.Generator, depth_m: float, incidence_deg: float) -> World:
    """A long wall facing the camera at an incidence, with three landmarks 0.4 m apart."""
    a = math.radians(incidence_deg)
    n = np.array([-math.cos(a), -math.sin(a)])
    t = np.array([-n[1], n[0]])
    c = np.array([depth_m, rng.uniform(-0.2, 0.2) * depth_m])
    xyz = [
        [*(c + s * t), z] for s, z in zip((-0.4, 0.0, 0.4), rng.uniform(0.2, 1.2, 3), strict=True)
    ]
    return _world([[list(c - 4 * t), list(c + 4 * t)]], xyz=xyz, normals=[list(n)] * 3)


@pytest.mark.parametrize("incidence_deg", [0.0, 30.0, -45.0])
def test_landmark_centre_agrees_with_the_camera_model(incidence_deg: float) -> None:
    import cv2

    rng = np.random.default_rng(7)
    errs = []
    for depth in (1.5, 2.5, 3.5):
        world = _wall_world(rng, depth, incidence_deg)
        frame = render_frame(world, CAM, MOUNT, POSE, style=CLEAN)
        np.testing.assert_allclose(frame.uv_px, _expected_uv(world.xyz_m[frame.landmark_idx]))
        for u, v in frame.uv_px:
            start = np.array([[[round(u), round(v)]]], np.float32)
            crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
            out = cv2.cornerSubPix(frame.gray, start, (2, 2), (-1, -1), crit).ravel()
            errs.append(math.hypot(out[0] - u, out[1] - v))
    assert len(errs) >= 6
    assert max(errs) < SADDLE_TOL_PX, errs


def test_landmark_textures_differ_except_the_deliberate_repeats() -> None:
    from vslam_fg.sim.render import landmark_textures

    style = RenderStyle(patch_repeat_fraction=0.2)
    tex = landmark_textures(500, style)
    rep = tex.texture_id != np.arange(500)
    assert 0.12 < rep.mean() < 0.28
    np.testing.assert_array_equal(tex.cells_gray[rep], tex.cells_gray[tex.texture_id[rep]])
    assert not np.isin(tex.texture_id[rep], np.flatnonzero(rep)).any()  # repeats copy originals
    own = tex.cells_gray[~rep].reshape(int((~rep).sum()), -1)
    assert np.unique(own, axis=0).shape[0] == own.shape[0]
    assert (tex.cells_gray >= style.patch_gray_range[0]).all()
    again = landmark_textures(500, style)
    np.testing.assert_array_equal(again.cells_gray, tex.cells_gray)
    assert (
        landmark_textures(500, dataclasses.replace(style, texture_seed=1)).cells_gray[0, 0, 0]
        != (tex.cells_gray[0, 0, 0])
    )


def test_repeated_textures_look_alike_to_orb() -> None:
    import cv2

    orb = cv2.ORB.create(edgeThreshold=16, patchSize=31, nlevels=1)

    def descriptor(xyz: list[float], seed: int) -> np.ndarray:
        # one landmark on a frontal wall: it wears texture 0 of the style's seed
        world = _world([[[2.5, -5.0], [2.5, 5.0]]], xyz=[xyz])
        frame = render_frame(
            world, CAM, MOUNT, POSE, style=dataclasses.replace(CLEAN, texture_seed=seed)
        )
        kps = cv2.KeyPoint.convert(frame.uv_px.astype(np.float32).reshape(-1, 2), 31.0)
        return np.asarray(orb.compute(frame.gray, kps)[1][0])

    def bits(a: np.ndarray, b: np.ndarray) -> int:
        return int(np.unpackbits(np.bitwise_xor(a, b)).sum())

    here = descriptor([2.5, 0.3, 0.7], 0)
    same = [bits(here, descriptor([2.5, y, z], 0)) for y, z in ((-0.5, 1.1), (0.9, 0.4))]
    other = [bits(here, descriptor([2.5, 0.3, 0.7], seed)) for seed in range(1, 9)]
    assert max(same) < min(other), (same, other)
    assert min(other) > 50


def test_camera_effects_are_seeded_and_optional() -> None:
    sc = load_scenario("office")
    robot = sc.robots[0]
    pose = np.array([1.5, 6.0, 0.1])
    w, c, m = sc.world, robot.camera, robot.mount
    clean = render_view(w, c, m, pose, style=CLEAN)
    noisy = render_view(w, c, m, pose)
    np.testing.assert_array_equal(noisy, render_view(w, c, m, pose))  # a pure function
    diff = noisy.astype(float) - clean.astype(float)
    assert 0.5 < np.std(diff - np.mean(diff)) < 4.0  # sensor noise and the room's gain
    other = render_view(w, c, m, pose, rng=np.random.default_rng(3))
    assert not np.array_equal(other, noisy)
    # the gain of the room the eye is in
    gain = render_frame(w, c, m, pose).exposure_gain
    assert 1.0 - RenderStyle().exposure_range <= gain <= 1.0 + RenderStyle().exposure_range
    assert render_frame(w, c, m, pose, style=CLEAN).exposure_gain == 1.0
    # motion blur from the yaw rate smooths the image along rows only
    still = render_view(w, c, m, pose, style=CLEAN, velocity_vw=(0.25, 0.0))
    np.testing.assert_array_equal(still, clean)
    turning = render_view(w, c, m, pose, style=CLEAN, velocity_vw=(0.0, 1.0)).astype(float)
    gx = lambda im: np.abs(np.diff(im, axis=1)).mean()  # noqa: E731
    gy = lambda im: np.abs(np.diff(im, axis=0)).mean()  # noqa: E731
    assert gx(turning) < 0.8 * gx(clean.astype(float))
    assert gy(turning) > 0.8 * gy(clean.astype(float))
    # render_view is render_frame's image
    np.testing.assert_array_equal(render_frame(w, c, m, pose).gray, noisy)


def test_camera_frames_carry_the_drive_and_its_odometry() -> None:
    from vslam_fg.sim.render import camera_frames, dead_reckoning

    sc = dataclasses.replace(load_scenario("office"), max_duration_s=6.0)
    rd = simulate(sc).robots["robot0"]
    gt = rd.groundtruth
    assert gt is not None
    t = gt.t_ns[0] + np.arange(0, int(5e9), 66_666_667)
    fr = camera_frames(rd, t)
    np.testing.assert_allclose(fr.pose_xyt, poses_at_times(gt, t), atol=POSE_TOL)
    assert fr.arc.shape == (t.shape[0], 2) and np.all(fr.arc[0] == 0.0)
    # odometry arcs follow the true motion up to the wheel slip (2 % in the scenario)
    true = se2.between(fr.pose_xyt[:-1], fr.pose_xyt[1:])
    np.testing.assert_allclose(fr.arc[1:, 0], np.hypot(true[:, 0], true[:, 1]), rtol=0.1, atol=2e-4)
    np.testing.assert_allclose(fr.arc[1:, 1], true[:, 2], atol=4e-3)
    assert np.median(fr.velocity_vw[:, 0]) == pytest.approx(0.25, rel=0.1)
    dr = dead_reckoning(rd)
    assert np.hypot(*(dr.pose_xyt[-1, :2] - gt.pose_xyt[-1, :2])) < 0.1
