"""The planar pinhole camera of the paper, eq. (1), its inversion, eq. (4), and its mount.

Frames (see DESIGN.md):

* Robot frame: x forward, y left, z up, origin at the middle of the wheel axle.
* Camera frame: GTSAM's axes, z along the optical axis, x right (image u), y down (image v).
  The forward-looking camera sits ``forward_m`` ahead of the axle and ``height_m`` above the
  floor, optical axis horizontal: ``robot_T_cam = (R_rc, [d, 0, h])`` with
  ``R_rc = [[0,0,1],[-1,0,0],[0,-1,0]]``.

The paper writes the camera frame with motion in the X-Z plane and Y as height. The mapping,
done once, here, is

* paper ``p1`` (lateral) = camera ``x`` (right),
* paper ``p3`` (depth) = camera ``z`` (forward),
* paper ``h`` (height of the feature above the optical centre) = ``-`` camera ``y``,

and the paper's image coordinates are centred on the principal point with y up:
``x_img = u - cx`` and ``y_img = cy - v``. Eq. (1) then reads
``x_img = alpha_x p1 / p3`` and ``y_img = alpha_y h / p3``; eq. (4) inverts it for a feature
of known height ``h``: ``p3 = alpha_y h / y_img`` and ``p1 = x_img p3 / alpha_x``.
The paper's camera sits over the axle midpoint: ``forward_m = 0``.

This module is the one projection path of the project: the frame changes
(:func:`world_to_camera`, :func:`camera_to_world`, :func:`camera_to_robot`, all through
:meth:`CameraMount.robot_T_cam`), eq. (1) (:func:`project`, :func:`world_to_pixels`) with its
analytic Jacobians w.r.t. the pose and the point (:func:`world_to_pixels_jacobians`, the model of
``gtsam.PlanarProjectionFactor2``), and its inverses: rays (:func:`pixel_rays`,
:func:`pixel_world_rays`, :func:`pixel_bearing_rad`), a point at a given depth
(:func:`back_project_depth`) and eq. (4) (:func:`back_project_known_height`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vslam_fg.errors import ConfigError
from vslam_fg.geometry.se2 import body_to_world_jacobian

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Rotation robot <- camera for a forward-looking camera with a horizontal optical axis.
ROBOT_R_CAM_FORWARD: FloatArray = np.array(
    [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=np.float64
)


@dataclass(frozen=True, kw_only=True)
class PinholeCamera:
    """Intrinsics of a calibrated pinhole camera (no distortion), pixels.

    Attributes:
        fx_px: focal length alpha_x of eq. (1), pixels.
        fy_px: focal length alpha_y of eq. (1), pixels.
        cx_px: principal point u, pixels.
        cy_px: principal point v, pixels.
        width_px: image width, pixels.
        height_px: image height, pixels.
        min_depth_m: closest depth at which a feature is considered visible.
        max_depth_m: farthest depth at which a feature is still tracked.
    """

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int
    min_depth_m: float = 0.1
    max_depth_m: float = 12.0

    def __post_init__(self) -> None:
        vals = [self.fx_px, self.fy_px, self.cx_px, self.cy_px, self.min_depth_m, self.max_depth_m]
        if not all(math.isfinite(float(v)) for v in vals):
            raise ConfigError(f"camera intrinsics must be finite, got {self}")
        if self.fx_px <= 0 or self.fy_px <= 0:
            raise ConfigError(
                f"focal lengths must be positive, got fx={self.fx_px}, fy={self.fy_px}"
            )
        if self.width_px <= 0 or self.height_px <= 0:
            raise ConfigError(f"image size must be positive, got {self.width_px}x{self.height_px}")
        if not (0 <= self.cx_px <= self.width_px and 0 <= self.cy_px <= self.height_px):
            raise ConfigError(
                f"principal point ({self.cx_px}, {self.cy_px}) lies outside the "
                f"{self.width_px}x{self.height_px} image"
            )
        if not 0 < self.min_depth_m < self.max_depth_m:
            raise ConfigError(
                f"need 0 < min_depth_m < max_depth_m, got {self.min_depth_m}, {self.max_depth_m}"
            )

    @classmethod
    def from_fov(
        cls,
        *,
        width_px: int,
        height_px: int,
        hfov_deg: float,
        min_depth_m: float = 0.1,
        max_depth_m: float = 12.0,
    ) -> PinholeCamera:
        """Build a camera with square pixels and a centred principal point from its FOV."""
        if not 0 < hfov_deg < 180:
            raise ConfigError(f"horizontal field of view must be in (0, 180) deg, got {hfov_deg}")
        f = 0.5 * width_px / math.tan(math.radians(hfov_deg) / 2)
        return cls(
            fx_px=f,
            fy_px=f,
            cx_px=width_px / 2,
            cy_px=height_px / 2,
            width_px=width_px,
            height_px=height_px,
            min_depth_m=min_depth_m,
            max_depth_m=max_depth_m,
        )

    @property
    def hfov_rad(self) -> float:
        """Horizontal field of view, radians (from the image edges through the principal point)."""
        return math.atan(self.cx_px / self.fx_px) + math.atan(
            (self.width_px - self.cx_px) / self.fx_px
        )

    @property
    def vfov_rad(self) -> float:
        """Vertical field of view, radians."""
        return math.atan(self.cy_px / self.fy_px) + math.atan(
            (self.height_px - self.cy_px) / self.fy_px
        )

    @property
    def bearing_limits_rad(self) -> tuple[float, float]:
        """Horizontal bearing limits (left, right) in the robot's sense: positive is to the left."""
        return math.atan(self.cx_px / self.fx_px), -math.atan(
            (self.width_px - self.cx_px) / self.fx_px
        )

    def matrix(self) -> FloatArray:
        """Return the 3x3 calibration matrix K."""
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]],
            dtype=np.float64,
        )


@dataclass(frozen=True, kw_only=True)
class CameraMount:
    """Where a forward-looking camera sits on the robot (optical axis horizontal, forward).

    Every function of this module reads the extrinsic through :meth:`robot_T_cam`; the
    rotation is the forward-looking one of DESIGN.md.

    Attributes:
        forward_m: offset d of the optical centre ahead of the axle midpoint, metres.
        height_m: height h of the optical centre above the floor, metres.
    """

    forward_m: float = 0.0
    height_m: float = 0.3

    def __post_init__(self) -> None:
        if not (math.isfinite(self.forward_m) and math.isfinite(self.height_m)):
            raise ConfigError(f"camera mount must be finite, got {self}")

    def robot_T_cam(self) -> FloatArray:
        """Return the 4x4 homogeneous transform robot <- camera (DESIGN.md convention).

        A fresh copy of a matrix made once per mount (the frames below ask for it per call).
        """
        return _robot_T_cam(self.forward_m, self.height_m).copy()


@functools.lru_cache(maxsize=64)
def _robot_T_cam(forward_m: float, height_m: float) -> FloatArray:
    T = np.eye(4)
    T[:3, :3] = ROBOT_R_CAM_FORWARD
    T[:3, 3] = [forward_m, 0.0, height_m]
    T.setflags(write=False)
    return T


# --------------------------------------------------------------------------- frames


def _rot_z_t(theta: FloatArray) -> FloatArray:
    """Return ``Rz(theta)^T`` (world -> robot rotation), shape ``theta.shape + (3, 3)``."""
    c, s = np.cos(theta), np.sin(theta)
    R = np.zeros((*np.shape(c), 3, 3))
    R[..., 0, 0] = c
    R[..., 0, 1] = s
    R[..., 1, 0] = -s
    R[..., 1, 1] = c
    R[..., 2, 2] = 1.0
    return R


def cam_R_world(world_T_robot: ArrayLike, mount: CameraMount | None = None) -> FloatArray:
    """Rotation world -> camera of planar poses, (N, 3, 3): ``robot_R_cam^T Rz(theta)^T``.

    Args:
        world_T_robot: (3,) or (N, 3) poses.
        mount: the camera mount (its rotation); None: ``CameraMount()``, whose rotation is
            that of every mount.

    Returns:
        (N, 3, 3) rotations (N = 1 for a single pose).
    """
    pose = np.atleast_2d(np.asarray(world_T_robot, dtype=np.float64))
    R = (mount if mount is not None else CameraMount()).robot_T_cam()[:3, :3]
    return np.asarray(R.T @ _rot_z_t(pose[:, 2]), dtype=np.float64)


def camera_centres(world_T_robot: ArrayLike, mount: CameraMount) -> FloatArray:
    """Optical centres in the world frame, (N, 3), metres."""
    pose = np.atleast_2d(np.asarray(world_T_robot, dtype=np.float64))
    t = mount.robot_T_cam()[:3, 3]
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    return np.stack(
        [pose[:, 0] + c * t[0] - s * t[1], pose[:, 1] + s * t[0] + c * t[1], np.full_like(c, t[2])],
        axis=-1,
    )


def _rotate(M: FloatArray, v: tuple[FloatArray, FloatArray, FloatArray]) -> FloatArray:
    """Return ``M v`` for a constant (3, 3) ``M`` and a vector given by its component arrays.

    Zero entries of ``M`` are skipped and unit ones applied as a sign, so that an axis
    permutation (the forward mount) costs no multiplications: this runs over every
    (frame, landmark) pair of a simulation.
    """
    out = []
    for i in range(3):
        acc: FloatArray | None = None
        for j in range(3):
            m = float(M[i, j])
            if m == 0.0:
                continue
            term = v[j] if m == 1.0 else -v[j] if m == -1.0 else m * v[j]
            acc = term if acc is None else acc + term
        out.append(np.zeros_like(v[0]) if acc is None else acc)
    return np.stack(np.broadcast_arrays(*out), axis=-1)


def _robot_frame(pose: FloatArray, p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Robot-frame coordinates ``Rz(theta)^T (p - (x, y, 0))`` of world points (broadcast)."""
    c = np.cos(pose[..., 2])
    s = np.sin(pose[..., 2])
    dx = p[..., 0] - pose[..., 0]
    dy = p[..., 1] - pose[..., 1]
    return c * dx + s * dy, -s * dx + c * dy, p[..., 2]


def world_to_camera(world_T_robot: ArrayLike, mount: CameraMount, world_p: ArrayLike) -> FloatArray:
    """Express world points in the camera frame (GTSAM axes).

    ``cam_p = robot_R_cam^T (Rz(theta)^T (p - (x, y, 0)) - robot_t_cam)``.

    Args:
        world_T_robot: (3,) planar pose ``(x_m, y_m, theta_rad)``, or (..., 3) broadcast
            against the points' leading axes.
        mount: camera mount.
        world_p: (..., 3) points ``(x_m, y_m, z_m)`` in the world frame, z up.

    Returns:
        cam_p: (..., 3) points in the camera frame, metres (x right, y down, z forward).
    """
    T = mount.robot_T_cam()
    t = T[:3, 3]
    rx, ry, rz = _robot_frame(
        np.asarray(world_T_robot, dtype=np.float64), np.asarray(world_p, dtype=np.float64)
    )
    return _rotate(T[:3, :3].T, (rx - t[0], ry - t[1], rz - t[2]))


def camera_to_world(world_T_robot: ArrayLike, mount: CameraMount, cam_p: ArrayLike) -> FloatArray:
    """Inverse of :func:`world_to_camera`: (..., 3) camera-frame points to world points."""
    pose = np.asarray(world_T_robot, dtype=np.float64)
    r = camera_to_robot(mount, cam_p)
    c = np.cos(pose[..., 2])
    s = np.sin(pose[..., 2])
    rx, ry, rz = r[..., 0], r[..., 1], r[..., 2]
    return np.stack(
        np.broadcast_arrays(pose[..., 0] + c * rx - s * ry, pose[..., 1] + s * rx + c * ry, rz),
        axis=-1,
    )


def camera_to_robot(mount: CameraMount, cam_p: ArrayLike) -> FloatArray:
    """Express camera-frame points in the robot frame, (..., 3): ``robot_T_cam cam_p``."""
    T = mount.robot_T_cam()
    q = np.asarray(cam_p, dtype=np.float64)
    r = _rotate(T[:3, :3], (q[..., 0], q[..., 1], q[..., 2]))
    return np.asarray(r + T[:3, 3], dtype=np.float64)


PoseTangent = Literal["world", "body"]


def _pose_tangent(J_world: FloatArray, pose: FloatArray, tangent: PoseTangent) -> FloatArray:
    """Re-express (..., k, 3) Jacobians w.r.t. the world-additive pose in ``tangent``."""
    if tangent == "world":
        return J_world
    if tangent == "body":
        return np.asarray(J_world @ body_to_world_jacobian(pose), dtype=np.float64)
    raise ValueError(f"pose tangent must be 'world' or 'body', got {tangent!r}")


def world_to_camera_jacobians(
    world_T_robot: ArrayLike,
    mount: CameraMount,
    world_p: ArrayLike,
    *,
    pose_tangent: PoseTangent = "world",
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Express world points in the camera frame, with Jacobians w.r.t. the pose and the point.

    Args:
        world_T_robot: (3,) pose ``world_T_robot``.
        mount: camera mount.
        world_p: (m, 3) world points, metres.
        pose_tangent: the pose perturbation of the Jacobian: ``"world"``, the additive
            ``(dx, dy, dtheta)`` in world axes (the EKF state), or ``"body"``, the
            gtsam.Pose2 tangent (``pose * Exp(xi)``); see :mod:`vslam_fg.geometry.se2`.

    Returns:
        ``(cam_p (m, 3), d cam_p / d pose (m, 3, 3), d cam_p / d world_p (m, 3, 3))``.
    """
    pose = np.asarray(world_T_robot, dtype=np.float64).reshape(3)
    p = np.asarray(world_p, dtype=np.float64).reshape(-1, 3)
    T = mount.robot_T_cam()
    R, t = T[:3, :3], T[:3, 3]
    rx, ry, rz = _robot_frame(pose, p)
    cam = _rotate(R.T, (rx - t[0], ry - t[1], rz - t[2]))
    C = cam_R_world(pose, mount)[0]  # d cam / d world_p
    m = p.shape[0]
    Jp = np.zeros((m, 3, 3))
    Jp[:, :, :2] = -C[:, :2]
    # d Rz(theta)^T v / d theta = (ry, -rx, 0), then through robot_R_cam^T
    Jp[:, :, 2] = _rotate(R.T, (ry, -rx, np.zeros(m)))
    Jl = np.broadcast_to(C, (m, 3, 3)).copy()
    return cam, _pose_tangent(Jp, pose, pose_tangent), Jl


def camera_to_world_jacobians(
    world_T_robot: ArrayLike,
    mount: CameraMount,
    cam_p: ArrayLike,
    *,
    pose_tangent: PoseTangent = "world",
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Map camera-frame points to the world, with Jacobians w.r.t. the pose and the point.

    Args:
        world_T_robot: (3,) pose ``world_T_robot``.
        mount: camera mount.
        cam_p: (m, 3) camera-frame points (GTSAM axes), metres.
        pose_tangent: see :func:`world_to_camera_jacobians`.

    Returns:
        ``(world_p (m, 3), d world_p / d pose (m, 3, 3), d world_p / d cam_p (m, 3, 3))``.
    """
    pose = np.asarray(world_T_robot, dtype=np.float64).reshape(3)
    q = np.asarray(cam_p, dtype=np.float64).reshape(-1, 3)
    r = camera_to_robot(mount, q)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    rx, ry = r[:, 0], r[:, 1]
    world = np.stack([pose[0] + c * rx - s * ry, pose[1] + s * rx + c * ry, r[:, 2]], axis=-1)
    m = q.shape[0]
    Jp = np.zeros((m, 3, 3))
    Jp[:, 0, 0] = 1.0
    Jp[:, 1, 1] = 1.0
    Jp[:, 0, 2] = -s * rx - c * ry
    Jp[:, 1, 2] = c * rx - s * ry
    Jq = np.broadcast_to(cam_R_world(pose, mount)[0].T, (m, 3, 3)).copy()
    return world, _pose_tangent(Jp, pose, pose_tangent), Jq


# --------------------------------------------------------------------------- eq. (1)


def project(camera: PinholeCamera, cam_p: ArrayLike) -> FloatArray:
    """Project camera-frame points to pixels, eq. (1).

    ``u = cx + alpha_x p1 / p3`` and ``v = cy - alpha_y h / p3`` with ``p1 = x``, ``p3 = z``,
    ``h = -y``. Points at or behind the optical centre give NaN.

    Args:
        camera: intrinsics.
        cam_p: (..., 3) camera-frame points, metres.

    Returns:
        uv_px: (..., 2) pixels.
    """
    q = np.asarray(cam_p, dtype=np.float64)
    z = q[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_z = np.where(z > 0, 1.0 / np.where(z > 0, z, 1.0), np.nan)
    u = camera.cx_px + camera.fx_px * q[..., 0] * inv_z
    v = camera.cy_px + camera.fy_px * q[..., 1] * inv_z
    return np.stack([u, v], axis=-1)


def project_jacobian(camera: PinholeCamera, cam_p: ArrayLike) -> FloatArray:
    """Jacobian of :func:`project` w.r.t. the camera-frame point, (..., 2, 3); NaN at z <= 0."""
    q = np.asarray(cam_p, dtype=np.float64)
    x, y = q[..., 0], q[..., 1]
    z = np.where(q[..., 2] > 0, q[..., 2], np.nan)
    zero = np.zeros_like(z)
    row_u = np.stack([camera.fx_px / z, zero, -camera.fx_px * x / z**2], axis=-1)
    row_v = np.stack([zero, camera.fy_px / z, -camera.fy_px * y / z**2], axis=-1)
    return np.stack([row_u, row_v], axis=-2)


def project_in_front(camera: PinholeCamera, cam_p: FloatArray) -> tuple[FloatArray, FloatArray]:
    """:func:`project` and :func:`project_jacobian` of points known to lie in front, at once.

    The same numbers as the two functions for ``z > 0`` (the same formulas), with one
    ``1 / z`` and no masking: for inner loops (Gauss-Newton) that have checked the depths.

    Args:
        camera: intrinsics.
        cam_p: (N, 3) camera-frame points, every ``z > 0``.

    Returns:
        uv_px (N, 2) and the Jacobian (N, 2, 3).
    """
    x, y, z = cam_p[:, 0], cam_p[:, 1], cam_p[:, 2]
    inv_z = 1.0 / z
    n = cam_p.shape[0]
    uv = np.empty((n, 2))
    uv[:, 0] = camera.cx_px + camera.fx_px * x * inv_z
    uv[:, 1] = camera.cy_px + camera.fy_px * y * inv_z
    J = np.zeros((n, 2, 3))
    z2 = z**2
    J[:, 0, 0] = camera.fx_px / z
    J[:, 0, 2] = -camera.fx_px * x / z2
    J[:, 1, 1] = camera.fy_px / z
    J[:, 1, 2] = -camera.fy_px * y / z2
    return uv, J


def world_to_pixels(
    camera: PinholeCamera, mount: CameraMount, world_T_robot: ArrayLike, world_p: ArrayLike
) -> FloatArray:
    """Project world points seen from planar poses, eq. (1) after the mount, (..., 2) pixels."""
    return project(camera, world_to_camera(world_T_robot, mount, world_p))


def world_to_pixels_jacobians(
    camera: PinholeCamera,
    mount: CameraMount,
    world_T_robot: ArrayLike,
    world_p: ArrayLike,
    *,
    pose_tangent: PoseTangent = "world",
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Predict pixels of world points, eq. (1) after the mount, with analytic Jacobians.

    The model of ``gtsam.PlanarProjectionFactor2`` (a Pose2, a Point3, ``robot_T_cam`` and a
    distortion-free calibration); with ``pose_tangent="body"`` the Jacobians are the ones that
    factor uses.

    Args:
        camera: intrinsics.
        mount: camera mount.
        world_T_robot: (3,) pose ``world_T_robot``.
        world_p: (m, 3) world points, metres.
        pose_tangent: see :func:`world_to_camera_jacobians`.

    Returns:
        ``(uv_px (m, 2), H_pose (m, 2, 3), H_point (m, 2, 3), depth_m (m,))``. Points at or
        behind the optical centre have NaN pixels and Jacobians.
    """
    cam, Jp, Jl = world_to_camera_jacobians(
        world_T_robot, mount, world_p, pose_tangent=pose_tangent
    )
    Jproj = project_jacobian(camera, cam)
    return project(camera, cam), Jproj @ Jp, Jproj @ Jl, cam[:, 2]


# --------------------------------------------------------------------------- inverses


def pixel_rays(camera: PinholeCamera, uv_px: ArrayLike) -> FloatArray:
    """Camera-frame directions ``((u - cx) / fx, (v - cy) / fy, 1)`` of pixels, (..., 3).

    The inverse of eq. (1) up to depth: the point at depth ``z`` is ``z`` times the ray.
    """
    uv = np.asarray(uv_px, dtype=np.float64)
    x = (uv[..., 0] - camera.cx_px) / camera.fx_px
    y = (uv[..., 1] - camera.cy_px) / camera.fy_px
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def pixel_world_rays(
    camera: PinholeCamera, mount: CameraMount, world_T_robot: ArrayLike, uv_px: ArrayLike
) -> FloatArray:
    """Unit world-frame directions of the rays through pixels seen from poses, (N, 3).

    Args:
        camera: intrinsics.
        mount: camera mount (its rotation).
        world_T_robot: (N, 3) poses.
        uv_px: (N, 2) pixels.

    Returns:
        (N, 3) unit vectors.
    """
    R = cam_R_world(world_T_robot, mount)
    rays = np.einsum("nji,nj->ni", R, pixel_rays(camera, np.atleast_2d(uv_px)))
    return np.asarray(rays / np.linalg.norm(rays, axis=-1, keepdims=True), dtype=np.float64)


def pixel_bearing_rad(camera: PinholeCamera, mount: CameraMount, uv_px: ArrayLike) -> FloatArray:
    """Bearing of the ray through each pixel in the robot frame (left positive), (...,) radians.

    For the forward mount this is ``-atan((u - cx) / fx)`` (image ``u`` grows to the right,
    robot ``y`` to the left).
    """
    r = pixel_rays(camera, uv_px) @ mount.robot_T_cam()[:3, :3].T
    return np.asarray(np.arctan2(r[..., 1], r[..., 0]), dtype=np.float64)


def back_project_depth(camera: PinholeCamera, uv_px: ArrayLike, depth_m: ArrayLike) -> FloatArray:
    """Camera-frame points at a given depth along the rays of pixels, (..., 3), metres."""
    return pixel_rays(camera, uv_px) * np.asarray(depth_m, dtype=np.float64)[..., None]


def back_project_depth_jacobian(
    camera: PinholeCamera, uv_px: ArrayLike, depth_m: ArrayLike
) -> FloatArray:
    """Jacobian of :func:`back_project_depth` w.r.t. ``(u, v, depth)``, (..., 3, 3)."""
    ray = pixel_rays(camera, uv_px)
    z = np.broadcast_to(np.asarray(depth_m, dtype=np.float64), ray.shape[:-1])
    J = np.zeros((*ray.shape[:-1], 3, 3))
    J[..., 0, 0] = z / camera.fx_px
    J[..., 1, 1] = z / camera.fy_px
    J[..., :, 2] = ray
    return J


def back_project_known_height(
    camera: PinholeCamera, uv_px: ArrayLike, h_m: ArrayLike
) -> FloatArray:
    """Invert eq. (1) for features of known height above the optical centre, eq. (4).

    ``p3 = alpha_y h / y_img`` and ``p1 = x_img p3 / alpha_x`` with ``x_img = u - cx`` and
    ``y_img = cy - v``. A feature on the horizon (``y_img = 0``) or whose pixel row puts it
    behind the camera for the given height gives NaN.

    Args:
        camera: intrinsics.
        uv_px: (..., 2) pixels.
        h_m: (...,) height of each feature above the optical centre, metres (negative below).

    Returns:
        cam_p: (..., 3) camera-frame points ``(p1, -h, p3)``, metres.
    """
    uv = np.asarray(uv_px, dtype=np.float64)
    h = np.asarray(h_m, dtype=np.float64)
    x_img = uv[..., 0] - camera.cx_px
    y_img = camera.cy_px - uv[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        p3 = camera.fy_px * h / y_img
    p3 = np.where(np.isfinite(p3) & (p3 > 0), p3, np.nan)
    p1 = x_img * p3 / camera.fx_px
    return np.stack(np.broadcast_arrays(p1, -h, p3), axis=-1)


def back_project_known_height_jacobian(
    camera: PinholeCamera, uv_px: ArrayLike, h_m: ArrayLike
) -> FloatArray:
    """Jacobian of :func:`back_project_known_height` w.r.t. the pixel, (..., 3, 2).

    ``d p3 / d v = p3 / y_img``, ``d p1 / d u = p3 / fx``, ``d p1 / d v = x_img (d p3 / d v)
    / fx``; the height row is zero. NaN where eq. (4) is undefined.
    """
    uv = np.asarray(uv_px, dtype=np.float64)
    cam = back_project_known_height(camera, uv, h_m)
    x_img = uv[..., 0] - camera.cx_px
    y_img = camera.cy_px - uv[..., 1]
    p3 = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        dp3_dv = p3 / y_img
    J = np.zeros((*cam.shape[:-1], 3, 2))
    J[..., 0, 0] = p3 / camera.fx_px
    J[..., 0, 1] = x_img * dp3_dv / camera.fx_px
    J[..., 2, 1] = dp3_dv
    return J


def in_view(camera: PinholeCamera, cam_p: ArrayLike, margin_px: float = 0.0) -> BoolArray:
    """Tell which camera-frame points fall inside the image and the depth range.

    Args:
        camera: intrinsics.
        cam_p: (..., 3) camera-frame points.
        margin_px: a border, in pixels, inside which points count as out of view.

    Returns:
        (...,) booleans.
    """
    q = np.asarray(cam_p, dtype=np.float64)
    z = q[..., 2]
    uv = project(camera, q)
    with np.errstate(invalid="ignore"):
        ok = (
            (z >= camera.min_depth_m)
            & (z <= camera.max_depth_m)
            & (uv[..., 0] >= margin_px)
            & (uv[..., 0] <= camera.width_px - margin_px)
            & (uv[..., 1] >= margin_px)
            & (uv[..., 1] <= camera.height_px - margin_px)
        )
    return np.asarray(ok, dtype=np.bool_)
