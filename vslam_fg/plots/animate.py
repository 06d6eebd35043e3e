"""Animation of a drive: top view with the robot on the left, its camera view on the right.

Drawn with matplotlib by blitting the moving artists over a static background, and written
as a GIF with Pillow (which ships with matplotlib) through the one atomic writer; the frames
are a :class:`DriveFrames` record (assembled by :mod:`vslam_fg.jobs.demo`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

from vslam_fg.files import atomic_write_bytes
from vslam_fg.plots import servo as ps
from vslam_fg.sim.world import World


@dataclass(frozen=True, kw_only=True)
class DriveFrames:
    """The frames of the drive animation.

    Attributes:
        t_s: (F,) time of each frame since the navigation start, seconds.
        world_T_robot: (F, 3) true pose at each frame.
        goal_index: (F,) index of the goal being driven to.
        images: (F, h, w, 3) uint8 camera views (subsampled).
        path_xyt: (T, 3) the whole true path, for the background.
        path_index: (F,) index of each frame's pose in ``path_xyt``.
        goals_xyt: (G, 3) the goals.
        goal_mapped: (G,) which goals are keyframes.
    """

    t_s: NDArray[np.float64]
    world_T_robot: NDArray[np.float64]
    goal_index: NDArray[np.int64]
    images: NDArray[np.uint8]
    path_xyt: NDArray[np.float64]
    path_index: NDArray[np.int64]
    goals_xyt: NDArray[np.float64]
    goal_mapped: NDArray[np.bool_]


def gif_palette(frames: list[NDArray[np.uint8]], *, colors: int = 128, samples: int = 8) -> Any:
    """One palette for a whole GIF: median cut over a montage of evenly spaced frames.

    Quantising each frame to this palette (no dithering) costs a table look-up instead of a
    median cut per frame, and the colours do not flicker between frames.

    Args:
        frames: (H, W, 3) uint8 RGB frames, all of one size.
        colors: palette size.
        samples: frames the palette is built from.

    Returns:
        A PIL palette image (mode ``P``).
    """
    from PIL import Image

    pick = np.unique(np.linspace(0, len(frames) - 1, min(samples, len(frames))).round())
    montage = np.concatenate([frames[int(i)] for i in pick], axis=0)
    return Image.fromarray(montage).quantize(colors=colors, method=Image.Quantize.MEDIANCUT)


def save_drive_gif(
    path: Path,
    world: World,
    frames: DriveFrames,
    *,
    fps: int = 5,
    dpi: int = 100,
    progress: Callable[[float], None] | None = None,
) -> Path:
    """Save the drive as a GIF: top view (path so far, robot, goals) and the camera view.

    Args:
        path: GIF path.
        world: walls, boxes, landmarks.
        frames: the frames (poses, camera images, goals).
        fps: frame rate, frames per second (PillowWriter takes an integer).
        dpi: resolution.
        progress: called with the fraction of frames written.

    Returns:
        The path written.
    """
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image

    path = Path(path)
    fig = Figure(figsize=(9.6, 3.6), layout="constrained")
    canvas: Any = FigureCanvasAgg(fig)
    ax, axi = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.35, 1.0]})
    ps.draw_world(ax, world)
    ax.plot(*frames.path_xyt[:, :2].T, color="0.75", lw=1.0, zorder=3)
    ps.plot_goals(ax, frames.goals_xyt, list(frames.goal_mapped.tolist()), length_m=0.4)
    # zoom on the part of the world the drive covers
    lo = np.minimum(frames.path_xyt[:, :2].min(axis=0), frames.goals_xyt[:, :2].min(axis=0))
    hi = np.maximum(frames.path_xyt[:, :2].max(axis=0), frames.goals_xyt[:, :2].max(axis=0))
    pad = 1.5
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    (trail,) = ax.plot([], [], color="tab:red", lw=2.0, zorder=6, animated=True)
    robot = ps.plot_robot(ax, frames.world_T_robot[0], size_m=0.35, animated=True)
    im = axi.imshow(frames.images[0], interpolation="nearest", animated=True)
    axi.set_xticks([])
    axi.set_yticks([])
    axi.set_title("camera view (true pose)", fontsize=9)
    title = ax.text(
        0.5,
        1.02,
        "",
        transform=ax.transAxes,
        ha="center",
        va="bottom",
        fontsize=9,
        animated=True,
    )
    # lay out once, freeze it, and keep the static background: each frame then redraws only
    # the moving artists over it (blitting) instead of the whole figure
    fig.dpi = dpi
    canvas.draw()
    fig.set_layout_engine("none")
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    n = frames.t_s.shape[0]
    upto = frames.path_index
    images = []
    for k in range(n):
        canvas.restore_region(background)
        trail.set_data(frames.path_xyt[: upto[k] + 1, 0], frames.path_xyt[: upto[k] + 1, 1])
        robot.remove()
        robot = ps.plot_robot(ax, frames.world_T_robot[k], size_m=0.35, animated=True)
        im.set_data(frames.images[k])
        g = int(frames.goal_index[k])
        kind = "mapped" if bool(frames.goal_mapped[g]) else "unmapped"
        title.set_text(f"t = {frames.t_s[k]:5.1f} s, to goal {g + 1} ({kind})")
        for artist in (im, trail, robot, title):
            fig.draw_artist(artist)
        images.append(np.asarray(canvas.buffer_rgba())[..., :3].copy())
        if progress is not None and k % 10 == 0:
            progress(0.9 * k / n)
    palette = gif_palette(images)
    frames_p = [
        Image.fromarray(rgb).quantize(palette=palette, dither=Image.Dither.NONE) for rgb in images
    ]
    buf = io.BytesIO()
    frames_p[0].save(
        buf,
        format="GIF",
        save_all=True,
        append_images=frames_p[1:],
        duration=round(1000 / max(1, int(fps))),
        loop=0,
    )
    atomic_write_bytes(path, buf.getvalue())
    if progress is not None:
        progress(1.0)
    return path
