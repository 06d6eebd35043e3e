"""Multi-view triangulation of a point seen by a planar robot's camera.

The linear (DLT) first guess is ``gtsam.triangulatePoint3`` (without its nonlinear
refinement); a few Gauss-Newton steps on the reprojection error of eq. (1)
(:func:`refine_point`, through :mod:`vslam_fg.geometry.camera`) refine it, and
:func:`triangulate` reports whether the point is well constrained: enough views, enough
parallax between the viewing rays, positive depth in every view and a small reprojection
error. A landmark that fails these checks is never put in a graph (it would be
under-determined, or a mismatch).

gtsam's DLT gives the numbers of a hand-written DLT up to rounding
(``tests/estimation/test_triangulation_gtsam.py``). Its refinement (``optimize=True``, LM
with gtsam's default stopping rule) can stop short of the reprojection optimum that the
Gauss-Newton steps reach on poorly conditioned tracks, so the refinement stays here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from vslam_fg.geometry.camera import (
    CameraMount,
    PinholeCamera,
    cam_R_world,
    camera_centres,
    project,
    project_in_front,
    world_to_camera,
)

__all__ = [
    "TriangulationParams",
    "TriangulationResult",
    "cam_R_world",
    "max_parallax_deg",
    "refine_point",
    "triangulate",
    "triangulate_dlt",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class TriangulationParams:
    """Acceptance tests of a triangulated point.

    Attributes:
        min_views: least number of views.
        min_parallax_deg: least angle between two viewing rays at the point, degrees.
        max_reprojection_px: largest reprojection error in any view after refinement, pixels.
        min_depth_m: least depth along the optical axis in every view, metres.
        max_depth_m: largest depth in every view, metres.
        gauss_newton_iters: refinement steps after the DLT.
    """

    min_views: int = 3
    min_parallax_deg: float = 3.0
    max_reprojection_px: float = 3.0
    min_depth_m: float = 0.2
    max_depth_m: float = 15.0
    gauss_newton_iters: int = 5


@dataclass(frozen=True, kw_only=True)
class TriangulationResult:
    """Outcome of :func:`triangulate`.

    Attributes:
        ok: all acceptance tests passed.
        reason: "" when ok, otherwise which test failed first.
        xyz_m: (3,) world point (NaN if the DLT itself failed).
        max_reprojection_px: largest reprojection error over the views, pixels.
        parallax_deg: largest angle between two viewing rays at the point, degrees.
        min_depth_m: smallest depth over the views, metres.
    """

    ok: bool
    reason: str
    xyz_m: FloatArray
    max_reprojection_px: float
    parallax_deg: float
    min_depth_m: float


def _dlt(
    camera: PinholeCamera, mount: CameraMount, world_T_robot: FloatArray, uv_px: FloatArray
) -> tuple[FloatArray, str]:
    """Return the DLT point and "", or NaN and the reason it failed (see :func:`triangulate`)."""
    R = cam_R_world(world_T_robot, mount)
    centres = camera_centres(world_T_robot, mount)
    cams = [gtsam.Pose3(gtsam.Rot3(Rk.T), ck) for Rk, ck in zip(R, centres, strict=True)]
    cal = gtsam.Cal3_S2(camera.fx_px, camera.fy_px, 0.0, camera.cx_px, camera.cy_px)
    try:
        X = gtsam.triangulatePoint3(cams, cal, list(uv_px))  # optimize=False: DLT only
    except RuntimeError as err:  # gtsam's Triangulation{Cheirality,Underconstrained}Exception
        why = "not in front of every view" if "heirality" in str(err) else "point at infinity"
        return np.full(3, np.nan), why
    X = np.asarray(X, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(X)):
        return np.full(3, np.nan), "point at infinity"
    return X, ""


def triangulate_dlt(
    camera: PinholeCamera, mount: CameraMount, world_T_robot: ArrayLike, uv_px: ArrayLike
) -> FloatArray:
    """Linear (DLT) triangulation from N >= 2 views: ``gtsam.triangulatePoint3``, no refinement.

    Each view gives ``u P3 - P1`` and ``v P3 - P2`` rows of ``A X = 0`` with
    ``P = K [cam_R_world | -cam_R_world c]``; the point is the right singular vector of the
    smallest singular value.

    Args:
        camera: intrinsics.
        mount: camera mount.
        world_T_robot: (N, 3) robot poses.
        uv_px: (N, 2) pixels.

    Returns:
        (3,) world point; NaN if the system is rank deficient or the point lies behind a view.
    """
    poses = np.atleast_2d(np.asarray(world_T_robot, dtype=np.float64))
    return _dlt(camera, mount, poses, np.atleast_2d(np.asarray(uv_px, dtype=np.float64)))[0]


def refine_point(
    camera: PinholeCamera,
    mount: CameraMount,
    world_T_robot: ArrayLike,
    uv_px: ArrayLike,
    xyz_m: ArrayLike,
    iters: int,
) -> FloatArray:
    """Refine a world point by Gauss-Newton on the reprojection error of eq. (1).

    The residual is :func:`~vslam_fg.geometry.camera.project` of the camera-frame point
    ``cam_R_world (X - c)`` and its Jacobian
    :func:`~vslam_fg.geometry.camera.project_jacobian` composed with ``cam_R_world`` (both
    from :func:`~vslam_fg.geometry.camera.project_in_front`).

    Args:
        camera: intrinsics.
        mount: camera mount.
        world_T_robot: (N, 3) robot poses (held fixed).
        uv_px: (N, 2) measured pixels.
        xyz_m: (3,) initial world point.
        iters: number of Gauss-Newton steps.

    Returns:
        (3,) refined world point.
    """
    poses = np.atleast_2d(np.asarray(world_T_robot, dtype=np.float64))
    uv = np.asarray(uv_px, dtype=np.float64)
    X = np.asarray(xyz_m, dtype=np.float64).copy()
    R = cam_R_world(poses, mount)
    centres = camera_centres(poses, mount)
    for _ in range(iters):
        cam_p = np.einsum("nij,nj->ni", R, X[None, :] - centres)
        if not cam_p[:, 2].min() > 1e-6:
            break
        pred, Jproj = project_in_front(camera, cam_p)
        r = (pred - uv).reshape(-1)
        J = (Jproj @ R).reshape(-1, 3)
        H = J.T @ J
        try:
            dx = np.linalg.solve(H + 1e-9 * np.trace(H) * np.eye(3), -J.T @ r)
        except np.linalg.LinAlgError:
            break
        X = X + dx
        if float(np.linalg.norm(dx)) < 1e-9:
            break
    return X


def max_parallax_deg(world_T_robot: ArrayLike, mount: CameraMount, xyz_m: ArrayLike) -> float:
    """Largest angle between two viewing rays at a world point, degrees."""
    rays = np.asarray(xyz_m, dtype=np.float64)[None, :] - camera_centres(world_T_robot, mount)
    norms = np.linalg.norm(rays, axis=1, keepdims=True)
    unit = rays / np.where(norms > 0, norms, 1.0)
    cosines = np.clip(unit @ unit.T, -1.0, 1.0)
    return math.degrees(float(np.arccos(np.min(cosines))))


def triangulate(
    camera: PinholeCamera,
    mount: CameraMount,
    world_T_robot: ArrayLike,
    uv_px: ArrayLike,
    params: TriangulationParams,
) -> TriangulationResult:
    """Triangulate one track and check that the point is well constrained.

    Args:
        camera: intrinsics.
        mount: camera mount.
        world_T_robot: (N, 3) robot poses of the views.
        uv_px: (N, 2) pixels of the track in those views.
        params: acceptance tests.

    Returns:
        The point and the verdict.
    """
    poses = np.atleast_2d(np.asarray(world_T_robot, dtype=np.float64))
    uv = np.atleast_2d(np.asarray(uv_px, dtype=np.float64))
    nan3 = np.full(3, np.nan)
    if poses.shape[0] < max(params.min_views, 2):
        return TriangulationResult(
            ok=False,
            reason="too few views",
            xyz_m=nan3,
            max_reprojection_px=math.inf,
            parallax_deg=0.0,
            min_depth_m=math.nan,
        )
    X, why = _dlt(camera, mount, poses, uv)
    if why:
        return TriangulationResult(
            ok=False,
            reason=why,
            xyz_m=nan3,
            max_reprojection_px=math.inf,
            parallax_deg=0.0,
            min_depth_m=math.nan,
        )
    X = refine_point(camera, mount, poses, uv, X, params.gauss_newton_iters)
    cam_p = world_to_camera(poses, mount, X[None, :])
    depth = float(np.min(cam_p[:, 2]))
    far = float(np.max(cam_p[:, 2]))
    parallax = max_parallax_deg(poses, mount, X)
    if depth > 0:
        err = float(np.max(np.linalg.norm(project(camera, cam_p) - uv, axis=1)))
    else:
        err = math.inf
    reason = ""
    if depth < params.min_depth_m:
        reason = "not in front of every view"
    elif far > params.max_depth_m:
        reason = "too far"
    elif parallax < params.min_parallax_deg:
        reason = "too little parallax"
    elif not err <= params.max_reprojection_px:
        reason = "reprojection error too large"
    return TriangulationResult(
        ok=not reason,
        reason=reason,
        xyz_m=X,
        max_reprojection_px=err,
        parallax_deg=parallax,
        min_depth_m=depth,
    )
