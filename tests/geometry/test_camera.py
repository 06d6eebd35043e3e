"""Planar pinhole camera: eq. (1) projection, eq. (4) inversion, mount convention."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vslam_fg.errors import ConfigError
from vslam_fg.geometry import camera as cam

CAMERA = cam.PinholeCamera.from_fov(width_px=640, height_px=480, hfov_deg=50.0)


def test_fov_from_focal_length() -> None:
    assert math.isclose(math.degrees(CAMERA.hfov_rad), 50.0, rel_tol=1e-12)
    expected_v = 2 * math.degrees(math.atan(240 / CAMERA.fy_px))
    assert math.isclose(math.degrees(CAMERA.vfov_rad), expected_v, rel_tol=1e-12)


def test_mount_matches_design_convention() -> None:
    mount = cam.CameraMount(forward_m=0.1, height_m=0.3)
    T = mount.robot_T_cam()
    # The optical axis (camera z) points along robot x; camera x (image right) along robot -y.
    assert np.allclose(T[:3, 2], [1, 0, 0])
    assert np.allclose(T[:3, 0], [0, -1, 0])
    assert np.allclose(T[:3, 1], [0, 0, -1])
    assert np.allclose(T[:3, 3], [0.1, 0, 0.3])


def test_world_to_camera_agrees_with_homogeneous_transform() -> None:
    rng = np.random.default_rng(5)
    mount = cam.CameraMount(forward_m=0.12, height_m=0.35)
    pose = np.array([1.0, -2.0, 0.7])
    pts = rng.uniform(-5, 5, size=(50, 3))
    world_T_robot = np.eye(4)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    world_T_robot[:2, :2] = [[c, -s], [s, c]]
    world_T_robot[:2, 3] = pose[:2]
    world_T_cam = world_T_robot @ mount.robot_T_cam()
    expected = (np.linalg.inv(world_T_cam) @ np.c_[pts, np.ones(50)].T).T[:, :3]
    got = cam.world_to_camera(pose, mount, pts)
    assert np.allclose(got, expected, atol=1e-12)
    assert np.allclose(cam.camera_to_world(pose, mount, got), pts, atol=1e-12)


def test_projection_and_eq4_inversion_round_trip() -> None:
    rng = np.random.default_rng(1)
    n = 500
    p3 = rng.uniform(0.5, 10, n)
    p1 = rng.uniform(-0.4, 0.4, n) * p3
    h = rng.uniform(-0.25, 2.2, n)
    h[np.abs(h) < 1e-3] = 0.1  # the horizon row is not invertible
    pts = np.stack([p1, -h, p3], axis=1)
    uv = cam.project(CAMERA, pts)
    # eq. (1) in the paper's centred coordinates
    assert np.allclose(uv[:, 0] - CAMERA.cx_px, CAMERA.fx_px * p1 / p3, atol=1e-9)
    assert np.allclose(CAMERA.cy_px - uv[:, 1], CAMERA.fy_px * h / p3, atol=1e-9)
    back = cam.back_project_known_height(CAMERA, uv, h)
    assert np.allclose(back, pts, rtol=1e-10, atol=1e-10)


def test_points_behind_camera_are_nan_and_out_of_view() -> None:
    pts = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 2.0], [5.0, 0.0, 1.0]])
    uv = cam.project(CAMERA, pts)
    assert np.all(np.isnan(uv[0]))
    assert np.allclose(uv[1], [320, 240])
    assert cam.in_view(CAMERA, pts).tolist() == [False, True, False]


def test_projection_jacobian_matches_finite_differences() -> None:
    p = np.array([0.3, -0.4, 3.0])
    J = cam.project_jacobian(CAMERA, p)
    eps = 1e-6
    num = np.zeros((2, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        num[:, i] = (cam.project(CAMERA, p + d) - cam.project(CAMERA, p - d)) / (2 * eps)
    assert np.allclose(J, num, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"fx_px": -1.0},
        {"fy_px": 0.0},
        {"cx_px": 900.0},
        {"width_px": 0},
        {"fx_px": float("nan")},
        {"min_depth_m": 5.0, "max_depth_m": 1.0},
    ],
)
def test_impossible_calibrations_are_rejected(kwargs: dict[str, float]) -> None:
    base = {
        "fx_px": 600.0,
        "fy_px": 600.0,
        "cx_px": 320.0,
        "cy_px": 240.0,
        "width_px": 640,
        "height_px": 480,
    }
    base.update(kwargs)
    with pytest.raises(ConfigError):
        cam.PinholeCamera(**base)  # type: ignore[arg-type]


def test_project_in_front_is_project_and_its_jacobian_exactly() -> None:
    intr = cam.PinholeCamera(
        fx_px=686.0, fy_px=690.0, cx_px=320.0, cy_px=240.0, width_px=640, height_px=480
    )
    rng = np.random.default_rng(5)
    pts = np.c_[rng.normal(0, 2, 50), rng.normal(0, 1, 50), rng.uniform(0.05, 20, 50)]
    uv, J = cam.project_in_front(intr, pts)
    np.testing.assert_array_equal(uv, cam.project(intr, pts))
    np.testing.assert_array_equal(J, cam.project_jacobian(intr, pts))
