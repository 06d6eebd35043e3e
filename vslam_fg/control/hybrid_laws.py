"""The hybrid supervisor's command laws and filters, each a pure function of its inputs.

This module owns the pieces ``hybrid_step`` (``control/hybrid.py``) composes: the speed scale
and certainty test from the pose covariance (:func:`covariance_speed_scale`,
:func:`position_std_m`, :func:`certain_enough`), the saturation and rate limit of a command,
the FOV safety filter on the bearing-rate model (:func:`fov_filter`), the segment errors and
tracking law of TRACK, and the straight one-segment plan of a leg on the estimate
(:func:`straight_plan`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from vslam_fg.control.hybrid_state import (
    FloatArray,
    HybridParams,
)
from vslam_fg.control.planner import FovPlan
from vslam_fg.errors import ConfigError
from vslam_fg.geometry.se2 import wrap_angle


def covariance_speed_scale(
    cov: ArrayLike | None, params: HybridParams, *, std_m: float | None = None
) -> float:
    """Return the speed factor for a 3x3 pose covariance: 1, ``slow_factor`` or 0 (refuse).

    The position std is the square root of the largest eigenvalue of the 2x2 position block
    (m). Above ``refuse_std_m`` the controller refuses (0); above ``slow_std_m`` it slows down.
    A missing covariance means full speed; a non-finite one refuses. ``std_m``: that std,
    when the caller has it (:func:`position_std_m` of ``cov``).
    """
    if cov is None:
        return 1.0
    c = np.asarray(cov, dtype=np.float64)
    if c.shape != (3, 3):
        raise ConfigError(f"pose covariance must be 3x3, got {c.shape}")
    if not np.all(np.isfinite(c)):
        return 0.0
    std = position_std_m(c) if std_m is None else std_m
    if std > params.refuse_std_m:
        return 0.0
    if std > params.slow_std_m:
        return params.slow_factor
    return 1.0


def position_std_m(cov: ArrayLike | None) -> float:
    """Return the position std of a 3x3 pose covariance: sqrt of its 2x2 block's largest
    eigenvalue, metres (0 for None, inf for a non-finite covariance)."""
    if cov is None:
        return 0.0
    c = np.asarray(cov, dtype=np.float64)
    if not np.all(np.isfinite(c)):
        return math.inf
    pos = 0.5 * (c[:2, :2] + c[:2, :2].T)
    return math.sqrt(max(float(np.linalg.eigvalsh(pos)[-1]), 0.0))


def certain_enough(
    cov: ArrayLike | None, params: HybridParams, *, std_m: float | None = None
) -> bool:
    """Tell whether ``reach_sigma`` position stds fit in ``reach_bound_factor * pos_tol_m``.

    ``std_m``: :func:`position_std_m` of ``cov``, when the caller has it.
    """
    if params.reach_sigma <= 0:
        return True
    bound = params.reach_bound_factor * params.pos_tol_m
    std = position_std_m(cov) if std_m is None else std_m
    return params.reach_sigma * std <= bound


def saturate_command(v: float, w: float, v_max: float, w_max: float) -> tuple[float, float]:
    """Scale ``(v, w)`` by one factor so that ``|v| <= v_max`` and ``|w| <= w_max``.

    The common factor keeps the path curvature ``w / v``, so the geometry of the nominal path
    (and of the spiral) is preserved; only the time law changes.
    """
    s = 1.0
    if abs(v) > v_max:
        s = v_max / abs(v)
    if abs(w) * s > w_max:
        s = w_max / abs(w)
    return v * s, w * s


def rate_limit(
    v: float, w: float, v_prev: float, w_prev: float, dt_s: float, params: HybridParams
) -> tuple[float, float]:
    """Limit the change of ``(v, w)`` over ``dt`` by ``a_max`` and ``alpha_max``."""
    dv = params.a_max_mps2 * dt_s
    dw = params.alpha_max_radps2 * dt_s
    return (
        min(max(v, v_prev - dv), v_prev + dv),
        min(max(w, w_prev - dw), w_prev + dw),
    )


def fov_filter(
    v: float,
    w: float,
    beta_rad: ArrayLike,
    rho_m: ArrayLike,
    dt_s: float,
    limit_rad: float,
    forward_m: float,
) -> tuple[float, float, bool]:
    """Clip ``(v, w)`` so that every predicted bearing stays within ``limit``.

    With ``beta_i' = a_i v - b_i w`` (``a_i = sin(beta_i)/rho_i``,
    ``b_i = 1 + d cos(beta_i)/rho_i > 0``), the one-step prediction
    ``beta_i + beta_i' dt`` lies in ``[-L, L]`` for ``w`` in
    ``[max_i (beta_i + a_i v dt - L) / (b_i dt), min_i (beta_i + a_i v dt + L) / (b_i dt)]``.
    ``v`` is scaled by the largest factor in ``[0, 1]`` for which that window is not empty
    (constraints linear in the factor), then ``w`` is clipped into it. At an edge
    (``beta_i = L``) the clipped yaw rate is the log-spiral law ``v sin(beta)/(rho + d cos(beta))``.

    Args:
        v: desired speed, m/s.
        w: desired yaw rate, rad/s.
        beta_rad: (N,) current bearings.
        rho_m: (N,) current ranges from the camera, metres.
        dt_s: step, seconds.
        limit_rad: bearing limit ``L``.
        forward_m: camera offset ``d``, metres.

    Returns:
        The filtered ``(v, w)`` and whether the filter changed the command.
    """
    b_ = np.asarray(beta_rad, dtype=np.float64)
    r_ = np.asarray(rho_m, dtype=np.float64)
    a = np.sin(b_) / r_
    b = 1.0 + forward_m * np.cos(b_) / r_
    lo0 = (b_ - limit_rad) / (b * dt_s)
    hi0 = (b_ + limit_rad) / (b * dt_s)
    slope = a * v / b
    # Window non-empty iff hi0_j + s slope_j >= lo0_i + s slope_i for all i, j.
    g0 = hi0[None, :] - lo0[:, None]
    gs = slope[None, :] - slope[:, None]
    scale = 1.0
    neg = gs < 0
    if neg.any():
        scale = float(np.clip(np.where(neg, -g0 / np.where(neg, gs, 1.0), np.inf).min(), 0, 1))
    v_f = v * scale
    lo = float((lo0 + slope * scale).max())
    hi = float((hi0 + slope * scale).min())
    w_f = 0.5 * (lo + hi) if lo > hi else min(max(w, lo), hi)
    changed = scale < 1.0 or abs(w_f - w) > 1e-12
    return v_f, w_f, changed


def segment_errors(
    pose: FloatArray, a_xy: FloatArray, b_xy: FloatArray, heading_rad: float, direction: int
) -> tuple[float, float, float]:
    """Return the tracking errors of a straight segment ``a -> b`` driven at ``heading``.

    Returns:
        ``left_m`` the distance left along the segment, ``y_m`` the lateral error (left of the
        heading axis positive) and ``e_h`` the heading error ``wrap(phi - heading)``.
    """
    u = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    rel_b = b_xy - pose[:2]
    left = direction * float(rel_b @ u)
    rel_a = pose[:2] - a_xy
    y = float(u[0] * rel_a[1] - u[1] * rel_a[0])
    e_h = float(wrap_angle(pose[2] - heading_rad))
    return left, y, e_h


def track_command(
    left_m: float, y_m: float, e_h: float, direction: int, v_cap: float, params: HybridParams
) -> tuple[float, float]:
    """Return the segment-tracking command (see the module docstring, TRACK)."""
    speed = min(v_cap, max(params.k_s_per_s * left_m, min(params.v_min_mps, v_cap)))
    v = direction * speed
    w = -params.k_y_per_m2 * v * y_m - params.k_h_per_m * abs(v) * math.sin(e_h)
    return v, w


def straight_plan(goal_T_robot_xyt: ArrayLike) -> FovPlan:
    """Return the one-segment plan of a leg on the estimate: straight to the goal position.

    The segment is driven forwards or backwards, whichever turns less in all (the rotation
    in place to the segment heading plus the one from it to the goal heading). No feature
    constrains it: it is not FOV-feasible by construction (``servo`` False).

    Args:
        goal_T_robot_xyt: (3,) robot pose in the goal frame.
    """
    p = np.asarray(goal_T_robot_xyt, np.float64).reshape(3)
    dist = math.hypot(p[0], p[1])
    heading, direction = float(p[2]), 1
    if dist > 1e-9:
        h = math.atan2(-p[1], -p[0])
        costs = []
        for hh, s in ((h, 1), (float(wrap_angle(h + math.pi)), -1)):
            costs.append((abs(float(wrap_angle(hh - p[2]))) + abs(float(wrap_angle(hh))), hh, s))
        _, heading, direction = min(costs)
    return FovPlan(
        waypoints_xy=np.array([p[:2], [0.0, 0.0]]),
        headings_rad=np.array([heading]),
        directions=np.array([direction], dtype=np.int64),
        length_m=dist,
    )


__all__ = [
    "certain_enough",
    "covariance_speed_scale",
    "fov_filter",
    "position_std_m",
    "rate_limit",
    "saturate_command",
    "segment_errors",
    "straight_plan",
    "track_command",
]
