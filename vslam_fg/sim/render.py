"""Camera images of a simulated world: a column ray-caster for walls and furniture, plus landmarks.

The forward camera's optical axis is horizontal (``geometry/camera.py``), so every vertical
face (wall piece or box side) projects to a vertical run of pixels in each image column.
:func:`render_frame` therefore casts one ray per image column against every face (vectorised,
columns x faces) and, per column, keeps the walls' nearest hit plus every box face in front of
it. A hit at depth ``z`` on a face rising from the floor to a top height ``h_top`` covers the
rows between, by eq. (1) (``v = cy + fy y / z`` with camera ``y = -(height - camera height)``),

* top row ``v_top = cy + fy (h_cam - h_top) / z``,
* bottom row (the floor line) ``v_bot = cy + fy h_cam / z``.

Faces are composited far to near (a painter's algorithm per column over a handful of layers):
walls are ``RenderStyle.wall_height_m`` tall and the ceiling sits at that height, so nothing
is visible behind a wall; a box face hides what is behind it only between its own rows, and
the back face of a box lower than the camera shows, above the front face, exactly the box's
top, which is shaded as a top. Pixels that no face covers show the floor (below the horizon)
or the ceiling (above it), at the depth where their ray meets that plane. Each face covers a
pixel by the share of the pixel's height lying between its two rows (exact box-filter
anti-aliasing of the face's top and bottom edges and of the skirting line); the class map and
the depth map take the face whose rows contain the pixel centre.

Shading (deterministic, no randomness besides generators seeded by ``texture_seed``):
a per-class grey level, a Lambertian factor from the face's orientation against a fixed
horizontal light, a per-face pattern of soft vertical stripes, darker bands at face ends
(door frames, box corners) and at the foot of walls (skirting), floor tiles and ceiling
panels that fade with depth, and fog towards ``fog_gray`` with distance.

Landmarks: every landmark in the image and depth range and facing the camera (the first two
tests of :func:`vslam_fg.sim.world.visible`) is drawn as a textured square *patch* lying on its
face (``RenderStyle.blob_pattern = "patch"``, the default), perspective-correct: each pixel's
ray is intersected with the face's plane and the texture is looked up at the hit, in metres
on the face, from a raster of the landmark's texture (a mip map of 128 down to 8 texels per
side, rasterised analytically with anti-aliasing at its texel size, memoised), blended between
the two levels around the pixel's footprint. The patch is ``2 patch_half_m`` wide, centred on
the landmark, and shows

* at its centre a disc of radius ``blob_radius_m`` split into four quadrants (an X-junction
  whose saddle point is the landmark, so the corner detector finds it exactly at its
  projection, eq. 1), fading smoothly over its outer half into a ring of radius
  ``blob_ring_ratio * blob_radius_m`` (so that no corner of the rim competes with the
  saddle), whose eight sectors are bright or mid-grey, a per-landmark code;
* around it a ``patch_cells x patch_cells`` grid of grey levels; the grid, the ring's code,
  the X-junction's polarity and the rotation of its axes on the face
  are drawn per landmark from a generator
  seeded by ``texture_seed`` (posters, sockets and picture frames differ in a real room),
  except for a fraction
  ``patch_repeat_fraction`` of the landmarks that wear the texture of another one
  (deliberate repeats, to test ambiguity; :func:`landmark_textures` tells which).

Patch pixels are depth-tested against the rendered faces (two-sided: a patch shows only on the
surface it lies on, so a nearer edge clips it and it never hangs past the end of its wall).
The frame reports as *drawn* the landmarks that :func:`~vslam_fg.sim.world.visible` accepts
(adding the line-of-sight test, the same as the feature sensor, so renderer and sensor agree):
``landmark_idx``, their projected centres ``uv_px`` (eq. 1) and disc radii. The legacy
patterns ``checker`` and ``ring`` draw image-space discs (a checker X-junction or a dark disc
in a bright ring) of a radius clipped to ``[blob_min_radius_px, blob_max_radius_px]``.

Camera effects, applied in this order (all optional through :class:`RenderStyle`):

* exposure: a gain per room of the world (``1 +- exposure_range``, seeded by
  ``texture_seed``), blended over ``exposure_blend_m`` across room borders at the eye;
* motion blur: given the robot's ``velocity_vw``, a horizontal box blur of
  ``|omega| exposure_time_s fx`` pixels (the image motion of a rotation; the forward-speed
  blur of an indoor robot, ``v t_exp`` over the depth, is far below a pixel and ignored);
* sensor noise: white Gaussian noise of ``noise_std_gray`` grey levels (a window of a cached
  noise field, at an offset drawn from the injected ``rng`` or, when none is given, from a
  generator seeded by ``noise_seed`` and the pose, so that a frame stays a pure function of
  its inputs).

Pixel convention: pixel ``(row j, column i)`` is centred on the image coordinates
``(u, v) = (i, j)`` (the OpenCV convention), so a landmark projected at ``(u, v)`` has its
X-junction's saddle at ``(u, v)``. Columns are sampled at their centres.

OpenCV (``cv2``) is only imported inside functions (patch sampling, motion blur, PNG files),
never at import.

This module is the entry point; the renderer lives in ``sim/render_style.py`` (the look:
:class:`RenderStyle`, the surface classes, the landmarks' textures and the camera effects),
``sim/render_surfaces.py`` (the column ray-caster: faces, floor and ceiling, compositing,
depth lookups), ``sim/render_patches.py`` (the landmarks' patches and the legacy discs),
``sim/render_core.py`` (a frame or view: :func:`render_frame`, :func:`render_view`,
:func:`render_view_rgb`) and ``sim/render_images.py`` (the images of a simulated dataset:
poses and motion at frame times, camera frames, PNG files, :func:`render_dataset_images` and
its worker processes); their public names are re-exported here.
"""

from __future__ import annotations

from vslam_fg.sim.render_core import RenderedFrame, render_frame, render_view, render_view_rgb
from vslam_fg.sim.render_images import (
    CameraFrames,
    StreamingRenderer,
    camera_frames,
    dead_reckoning,
    default_workers,
    poses_at_times,
    render_dataset_images,
    velocities_at_times,
    write_png,
)
from vslam_fg.sim.render_style import (
    BOX,
    BOX_TOP,
    CEILING,
    FLOOR,
    RING_SECTORS,
    WALL,
    LandmarkTextures,
    RenderStyle,
    landmark_textures,
)

__all__ = [
    "BOX",
    "BOX_TOP",
    "CEILING",
    "FLOOR",
    "RING_SECTORS",
    "WALL",
    "CameraFrames",
    "LandmarkTextures",
    "RenderStyle",
    "RenderedFrame",
    "StreamingRenderer",
    "camera_frames",
    "dead_reckoning",
    "default_workers",
    "landmark_textures",
    "poses_at_times",
    "render_dataset_images",
    "render_frame",
    "render_view",
    "render_view_rgb",
    "velocities_at_times",
    "write_png",
]
