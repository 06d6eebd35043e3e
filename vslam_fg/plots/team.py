"""The team's figure: the merged map, each robot's path and the arcs that join robots.

Plain arrays in (no pipeline, no jobs): landmark positions, one path per robot, and
cross-robot segments (robot-to-robot sightings in a recorded team, cross-robot arcs of the
merged topological map in a simulated one).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from numpy.typing import NDArray

from vslam_fg.plots.save import save_figure

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class RobotPath:
    """One robot's path for the team figure.

    Attributes:
        name: robot name (legend).
        xy_m: (N, 2) estimated positions, metres.
        truth_xy_m: (M, 2) groundtruth positions, or None.
    """

    name: str
    xy_m: FloatArray
    truth_xy_m: FloatArray | None = None


def plot_team_map(
    ax: Axes,
    landmarks_xy_m: FloatArray,
    paths: Sequence[RobotPath],
    cross_segments_m: FloatArray,
    *,
    truth_landmarks_xy_m: FloatArray | None = None,
    walls_xy_m: FloatArray | None = None,
    cross_label: str = "cross-robot arcs",
) -> dict[str, Any]:
    """Draw the merged map, each robot's path and the cross-robot arcs (top view).

    Args:
        ax: the axes (x, y metres, the team frame).
        landmarks_xy_m: (K, 2) merged landmark estimates.
        paths: one per robot, coloured in turn.
        cross_segments_m: (A, 2, 2) segments joining two robots' poses.
        truth_landmarks_xy_m: (T, 2) true landmark positions, or None.
        walls_xy_m: (W, 2, 2) wall segments, or None.
        cross_label: legend of the segments.

    Returns:
        The artists: ``landmarks``, ``paths`` (list), ``cross``, ``truth``.
    """
    out: dict[str, Any] = {"paths": []}
    if walls_xy_m is not None and len(walls_xy_m):
        walls = list(np.asarray(walls_xy_m, np.float64))
        ax.add_collection(LineCollection(walls, colors="0.2", linewidths=1.0))
    seg = np.asarray(cross_segments_m, np.float64).reshape(-1, 2, 2)
    cross = LineCollection(
        list(seg),
        colors="tab:purple",
        linewidths=0.5,
        alpha=0.35,
        zorder=2,
        label=f"{cross_label} ({seg.shape[0]})",
    )
    ax.add_collection(cross)
    out["cross"] = cross
    colours = [f"C{i % 10}" for i in range(len(paths))]
    for c, p in zip(colours, paths, strict=True):
        if p.truth_xy_m is not None and len(p.truth_xy_m):
            ax.plot(p.truth_xy_m[:, 0], p.truth_xy_m[:, 1], color=c, lw=0.6, ls=":", alpha=0.7)
        (line,) = ax.plot(p.xy_m[:, 0], p.xy_m[:, 1], color=c, lw=1.0, label=p.name)
        out["paths"].append(line)
    if truth_landmarks_xy_m is not None and len(truth_landmarks_xy_m):
        out["truth"] = ax.scatter(
            truth_landmarks_xy_m[:, 0],
            truth_landmarks_xy_m[:, 1],
            marker="+",
            s=40,
            c="k",
            zorder=4,
            label="true landmarks",
        )
    lm = np.asarray(landmarks_xy_m, np.float64).reshape(-1, 2)
    out["landmarks"] = ax.scatter(
        lm[:, 0],
        lm[:, 1],
        s=12 if lm.shape[0] < 100 else 4,
        c="tab:red",
        zorder=5,
        label=f"merged landmarks ({lm.shape[0]})",
    )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.autoscale_view()
    ax.legend(loc="best", fontsize=7)
    return out


def save_team_figure(
    path: Path | str,
    landmarks_xy_m: FloatArray,
    paths: Sequence[RobotPath],
    cross_segments_m: FloatArray,
    *,
    truth_landmarks_xy_m: FloatArray | None = None,
    walls_xy_m: FloatArray | None = None,
    title: str = "",
    cross_label: str = "cross-robot arcs",
) -> Path:
    """Save :func:`plot_team_map` as one figure (format from the suffix)."""
    fig = Figure(figsize=(9, 6.5), layout="constrained")
    ax = fig.subplots()
    plot_team_map(
        ax,
        landmarks_xy_m,
        paths,
        cross_segments_m,
        truth_landmarks_xy_m=truth_landmarks_xy_m,
        walls_xy_m=walls_xy_m,
        cross_label=cross_label,
    )
    if title:
        ax.set_title(title, fontsize=9)
    return save_figure(fig, path)


def save_scale_figure(
    path: Path | str,
    robots: Sequence[int],
    bytes_per_robot_per_s: Sequence[float],
    merge_s: Sequence[float],
    *,
    bytes_per_own_landmark: Sequence[float] | None = None,
    title: str = "",
) -> Path:
    """Save the scale study: bytes per robot per second and merge time against team size.

    With ``bytes_per_own_landmark``, the bytes each robot sent per landmark of its own map
    are drawn against a second axis (dashed): the share of the traffic that is not content.
    """
    fig = Figure(figsize=(9, 3.6), layout="constrained")
    a, b = fig.subplots(1, 2)
    n = np.asarray(robots, np.float64)
    a.plot(n, bytes_per_robot_per_s, "o-", label="bytes per robot per s")
    a.set_xlabel("robots")
    a.set_ylabel("bytes sent per robot per second")
    a.set_ylim(bottom=0)
    a.grid(alpha=0.3)
    if bytes_per_own_landmark is not None:
        a2 = a.twinx()
        a2.plot(n, bytes_per_own_landmark, "s--", color="C1", label="bytes per own landmark")
        a2.set_ylabel("bytes sent per landmark of its own map", color="C1")
        a2.set_ylim(bottom=0)
        h1, l1 = a.get_legend_handles_labels()
        h2, l2 = a2.get_legend_handles_labels()
        a.legend(h1 + h2, l1 + l2, fontsize=7, loc="lower right")
    m = np.asarray(merge_s, np.float64)
    b.loglog(n, m, "o-", label="merge")
    if n.shape[0] >= 2 and m[0] > 0:
        b.loglog(n, m[0] * (n / n[0]), "k:", lw=0.8, label="linear")
        b.loglog(n, m[0] * (n / n[0]) ** 2, "k--", lw=0.8, label="quadratic")
    b.set_xlabel("robots")
    b.set_ylabel("merge time [s]")
    b.grid(alpha=0.3, which="both")
    b.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, path)
