"""Batched SE(2) on ``(..., 3)`` arrays ``(x_m, y_m, theta_rad)``.

A pose ``a_T_b`` maps coordinates in frame ``b`` to frame ``a``, so that
``compose(a_T_b, b_T_c) == a_T_c``. Every function broadcasts over leading axes and
returns float64 arrays. :func:`wrap_angle` is the one angle-wrapping function of the
project: every residual and innovation uses it.

Two parameterisations of a pose perturbation are in use, and the covariance frame changes
between them live here:

* *body* (gtsam.Pose2, the :class:`~vslam_fg.estimation.base.Estimator` convention):
  ``true = mean * Exp(xi)``, ``xi = (x, y, theta)`` in the robot frame;
* *world-additive* (the EKFs' state): ``true = mean + dx`` with ``dx = (dx, dy, dtheta)`` in
  world axes and ``dtheta`` wrapped.

To first order ``dx = J xi`` with ``J = blockdiag(R(theta), 1)``
(:func:`body_to_world_jacobian`), so ``cov_world = J cov_body J^T``.
"""

from __future__ import annotations

import math
from typing import overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

_TWO_PI = 2.0 * math.pi


@overload
def wrap_angle(angle_rad: float) -> float: ...  # type: ignore[overload-overlap]


@overload
def wrap_angle(angle_rad: ArrayLike) -> FloatArray: ...


def wrap_angle(angle_rad: ArrayLike) -> float | FloatArray:
    """Wrap angles to ``[-pi, pi)``: ``mod(a + pi, 2 pi) - pi``; angles inside are unchanged.

    A Python (or numpy) float gives a float, computed without numpy's per-call overhead (the
    odometry hot paths call this at 100 Hz); anything else gives a float64 array of its shape.
    Both paths give the same numbers.

    Args:
        angle_rad: a float, or an array of any shape, radians.

    Returns:
        A float, or an array of the same shape, radians in ``[-pi, pi)``.
    """
    if type(angle_rad) is float or (
        isinstance(angle_rad, float | int) and not isinstance(angle_rad, bool)
    ):
        a = float(angle_rad)
        if -math.pi <= a < math.pi:
            return a
        return (a + math.pi) % _TWO_PI - math.pi
    arr = np.asarray(angle_rad, dtype=np.float64)
    inside = (arr >= -np.pi) & (arr < np.pi)
    return np.asarray(np.where(inside, arr, np.mod(arr + np.pi, _TWO_PI) - np.pi), np.float64)


def _as_pose(p: ArrayLike) -> FloatArray:
    arr = np.asarray(p, dtype=np.float64)
    if arr.shape[-1:] != (3,):
        raise ValueError(f"expected a pose array of shape (..., 3), got {arr.shape}")
    return arr


def _one_pose(p: ArrayLike) -> tuple[float, float, float] | None:
    """The three floats of a single float64 pose array (3,), else None (the general path)."""
    if type(p) is np.ndarray and p.shape == (3,) and p.dtype == np.float64:
        x, y, t = p.tolist()
        return x, y, t
    return None


def _compose_floats(p: tuple[float, float, float], q: tuple[float, float, float]) -> FloatArray:
    # the array path's formulas, in the same order, on Python floats (no numpy overhead)
    c, s = math.cos(p[2]), math.sin(p[2])
    return np.array(
        [p[0] + c * q[0] - s * q[1], p[1] + s * q[0] + c * q[1], wrap_angle(p[2] + q[2])]
    )


def _inverse_floats(p: tuple[float, float, float]) -> tuple[float, float, float]:
    c, s = math.cos(p[2]), math.sin(p[2])
    return (-c * p[0] - s * p[1], s * p[0] - c * p[1], wrap_angle(-p[2]))


def compose(a_T_b: ArrayLike, b_T_c: ArrayLike) -> FloatArray:
    """Compose two poses: ``a_T_c = a_T_b * b_T_c``.

    Args:
        a_T_b: (..., 3).
        b_T_c: (..., 3), broadcast against ``a_T_b``.

    Returns:
        a_T_c: (..., 3), angle wrapped.
    """
    one_p, one_q = _one_pose(a_T_b), _one_pose(b_T_c)
    if one_p is not None and one_q is not None:
        return _compose_floats(one_p, one_q)
    p = _as_pose(a_T_b)
    q = _as_pose(b_T_c)
    c = np.cos(p[..., 2])
    s = np.sin(p[..., 2])
    x = p[..., 0] + c * q[..., 0] - s * q[..., 1]
    y = p[..., 1] + s * q[..., 0] + c * q[..., 1]
    t = wrap_angle(p[..., 2] + q[..., 2])
    return np.stack(np.broadcast_arrays(x, y, t), axis=-1)


def inverse(a_T_b: ArrayLike) -> FloatArray:
    """Invert a pose: ``b_T_a``.

    Args:
        a_T_b: (..., 3).

    Returns:
        b_T_a: (..., 3).
    """
    one = _one_pose(a_T_b)
    if one is not None:
        return np.array(_inverse_floats(one))
    p = _as_pose(a_T_b)
    c = np.cos(p[..., 2])
    s = np.sin(p[..., 2])
    x = -c * p[..., 0] - s * p[..., 1]
    y = s * p[..., 0] - c * p[..., 1]
    return np.stack([x, y, wrap_angle(-p[..., 2])], axis=-1)


def between(w_T_a: ArrayLike, w_T_b: ArrayLike) -> FloatArray:
    """Relative pose ``a_T_b = inverse(w_T_a) * w_T_b``.

    Args:
        w_T_a: (..., 3).
        w_T_b: (..., 3).

    Returns:
        a_T_b: (..., 3).
    """
    one_a, one_b = _one_pose(w_T_a), _one_pose(w_T_b)
    if one_a is not None and one_b is not None:
        return _compose_floats(_inverse_floats(one_a), one_b)
    return compose(inverse(w_T_a), w_T_b)


def transform_points(a_T_b: ArrayLike, b_p_xy: ArrayLike) -> FloatArray:
    """Map planar points from frame ``b`` to frame ``a``.

    Args:
        a_T_b: (3,) or (..., 3), broadcast against the points' leading axes.
        b_p_xy: (..., 2) points in frame ``b``, metres.

    Returns:
        a_p_xy: (..., 2), metres.
    """
    p = _as_pose(a_T_b)
    q = np.asarray(b_p_xy, dtype=np.float64)
    c = np.cos(p[..., 2])
    s = np.sin(p[..., 2])
    if p.ndim == 1:
        x = p[0] + c * q[..., 0] - s * q[..., 1]
        y = p[1] + s * q[..., 0] + c * q[..., 1]
    else:
        x = p[..., 0] + c * q[..., 0] - s * q[..., 1]
        y = p[..., 1] + s * q[..., 0] + c * q[..., 1]
    return np.stack([x, y], axis=-1)


def rotation_matrix(theta_rad: ArrayLike) -> FloatArray:
    """Return the 2x2 rotation matrices ``R(theta)``, shape ``(..., 2, 2)``."""
    t = np.asarray(theta_rad, dtype=np.float64)
    c = np.cos(t)
    s = np.sin(t)
    return np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)


def adjoint(a_T_b: ArrayLike) -> FloatArray:
    """Adjoint of SE(2) for tangent vectors ordered ``(x, y, theta)``, shape ``(..., 3, 3)``.

    It maps a perturbation expressed in frame ``b`` into frame ``a``:
    ``a_T_b * Exp(xi) == Exp(Ad(a_T_b) xi) * a_T_b``. Used to propagate covariances
    through compositions (same ordering as gtsam.Pose2).
    """
    p = _as_pose(a_T_b)
    c = np.cos(p[..., 2])
    s = np.sin(p[..., 2])
    zero = np.zeros_like(c)
    one = np.ones_like(c)
    rows = [
        np.stack([c, -s, p[..., 1]], axis=-1),
        np.stack([s, c, -p[..., 0]], axis=-1),
        np.stack([zero, zero, one], axis=-1),
    ]
    return np.stack(rows, axis=-2)


def log(a_T_b: ArrayLike) -> FloatArray:
    """Logarithm map of SE(2) to tangent vectors ``(x, y, theta)`` (gtsam.Pose2.Logmap order).

    Args:
        a_T_b: (..., 3).

    Returns:
        (..., 3) tangent vectors.
    """
    p = _as_pose(a_T_b)
    th = wrap_angle(p[..., 2])
    small = np.abs(th) < 1e-8
    safe = np.where(small, 1.0, th)
    half = safe / 2.0
    # V^{-1} = (th/2) [[cot(th/2), 1], [-1, cot(th/2)]] for the translation part
    a = np.where(small, 1.0 - th**2 / 12.0, half * np.cos(half) / np.sin(half))
    b = np.where(small, th / 2.0, half)
    x = a * p[..., 0] + b * p[..., 1]
    y = -b * p[..., 0] + a * p[..., 1]
    return np.stack([x, y, th], axis=-1)


def exp(xi: ArrayLike) -> FloatArray:
    """Exponential map of SE(2) from tangent vectors ``(x, y, theta)``; inverse of :func:`log`."""
    v = np.asarray(xi, dtype=np.float64)
    th = v[..., 2]
    small = np.abs(th) < 1e-8
    safe = np.where(small, 1.0, th)
    sinc = np.where(small, 1.0 - th**2 / 6.0, np.sin(safe) / safe)
    cosc = np.where(small, th / 2.0, (1.0 - np.cos(safe)) / safe)
    x = sinc * v[..., 0] - cosc * v[..., 1]
    y = cosc * v[..., 0] + sinc * v[..., 1]
    return np.stack([x, y, wrap_angle(th)], axis=-1)


def body_to_world_jacobian(mean_xyt: ArrayLike) -> FloatArray:
    """First-order map of a body-frame perturbation to a world-additive one, (..., 3, 3).

    ``blockdiag(R(theta), 1)``: ``mean * Exp(xi) ~ mean + J xi`` (see the module docstring).

    Args:
        mean_xyt: (..., 3) poses ``world_T_robot``.

    Returns:
        (..., 3, 3) Jacobians.
    """
    p = _as_pose(mean_xyt)
    c = np.cos(p[..., 2])
    s = np.sin(p[..., 2])
    zero = np.zeros_like(c)
    one = np.ones_like(c)
    rows = [
        np.stack([c, -s, zero], axis=-1),
        np.stack([s, c, zero], axis=-1),
        np.stack([zero, zero, one], axis=-1),
    ]
    return np.stack(rows, axis=-2)


def pose_cov_world_to_body(mean_xyt: ArrayLike, cov_world: ArrayLike) -> FloatArray:
    """Convert world-additive pose covariances to the body frame (gtsam.Pose2 convention).

    Args:
        mean_xyt: (..., 3) poses ``world_T_robot``.
        cov_world: (..., 3, 3) covariances of ``(dx_m, dy_m, dtheta_rad)`` in world axes.

    Returns:
        (..., 3, 3) covariances of the body-frame tangent ``xi`` (``true = mean * Exp(xi)``).
    """
    J = body_to_world_jacobian(mean_xyt)
    C = np.asarray(cov_world, dtype=np.float64)
    return np.asarray(np.swapaxes(J, -1, -2) @ C @ J, dtype=np.float64)


def pose_cov_body_to_world(mean_xyt: ArrayLike, cov_body: ArrayLike) -> FloatArray:
    """Inverse of :func:`pose_cov_world_to_body`, (..., 3, 3)."""
    J = body_to_world_jacobian(mean_xyt)
    C = np.asarray(cov_body, dtype=np.float64)
    return np.asarray(J @ C @ np.swapaxes(J, -1, -2), dtype=np.float64)
