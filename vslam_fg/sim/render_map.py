"""A landmark map with appearance from rendered views, and the truth of keypoints (for scoring).

:func:`map_from_views` builds what a mapping run leaves for re-identification, the cheap way:
the landmarks drawn in a drive's rendered views, each at its world position plus seeded noise
of ``xyz_std_m`` (with that covariance), and each with the ORB descriptor computed **in a
rendered image** at its projection (:func:`~vslam_fg.perception.describe.orb_descriptors`):
the view whose drawn radius is the median of the landmark's views. The descriptors come
from pixels, not from the renderer's texture ids; the positions come from the world (the
mapping's geometry is not what is tested here).

:func:`keypoint_truth` labels keypoints with the landmark they lie on (the renderer's ids,
for scoring only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vslam_fg.geometry.camera import CameraMount, PinholeCamera
from vslam_fg.perception.describe import DESCRIPTOR_BYTES, DescriptorParams, orb_descriptors
from vslam_fg.sim.render_core import RenderedFrame, render_frame
from vslam_fg.sim.world import World

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
UInt8Array = NDArray[np.uint8]


@dataclass(frozen=True, kw_only=True)
class ViewMap:
    """Landmarks with appearance, as a feature map holds them.

    Attributes:
        landmark_id: (K,) the world's landmark ids.
        xyz_m: (K, 3) noisy world positions, metres.
        cov: (K, 3, 3) their covariances, square metres.
        descriptors: (K, 32) uint8 ORB descriptors from the rendered views.
        n_views: (K,) views each landmark was drawn in.
    """

    landmark_id: IntArray
    xyz_m: FloatArray
    cov: FloatArray
    descriptors: UInt8Array
    n_views: IntArray


def map_from_views(
    world: World,
    camera: PinholeCamera,
    mount: CameraMount,
    poses_xyt: ArrayLike,
    *,
    rng: np.random.Generator,
    xyz_std_m: float = 0.01,
    velocity_vw: ArrayLike | None = None,
    max_incidence_deg: float = 80.0,
    descriptor: DescriptorParams | None = None,
) -> ViewMap:
    """Render a drive and describe each landmark drawn in it (module docstring).

    Args:
        world: the world.
        camera: intrinsics.
        mount: camera mount.
        poses_xyt: (F, 3) ``world_T_robot`` of the views.
        rng: generator of the position noise.
        xyz_std_m: standard deviation of the position noise (and of the stored covariance).
        velocity_vw: (F, 2) motion at the views, for the motion blur (None: no blur).
        max_incidence_deg: the feature sensor's facing limit.
        descriptor: ORB parameters (default :class:`DescriptorParams`).

    Returns:
        The landmarks that could be described, ids increasing.
    """
    poses = np.asarray(poses_xyt, dtype=np.float64).reshape(-1, 3)
    vel = None if velocity_vw is None else np.asarray(velocity_vw, dtype=np.float64)
    dp = descriptor if descriptor is not None else DescriptorParams()
    views: dict[int, list[tuple[int, FloatArray, float]]] = {}
    images: list[UInt8Array] = []
    for k in range(poses.shape[0]):
        f = render_frame(
            world,
            camera,
            mount,
            poses[k],
            velocity_vw=None if vel is None else vel[k],
            max_incidence_deg=max_incidence_deg,
        )
        images.append(f.gray)
        for j, idx in enumerate(f.landmark_idx.tolist()):
            views.setdefault(int(idx), []).append((k, f.uv_px[j], float(f.radius_px[j])))
    rows: list[int] = []
    desc: list[UInt8Array] = []
    counts: list[int] = []
    for idx in sorted(views):
        vs = views[idx]
        radii = np.array([r for _, _, r in vs])
        k, uv, _ = vs[int(np.argsort(radii, kind="stable")[len(vs) // 2])]
        d, ok = orb_descriptors(images[k], uv.reshape(1, 2), dp)
        if ok[0]:
            rows.append(idx)
            desc.append(d[0])
            counts.append(len(vs))
    r = np.array(rows, dtype=np.int64)
    xyz = world.xyz_m[r] + rng.normal(0.0, xyz_std_m, size=(r.shape[0], 3))
    return ViewMap(
        landmark_id=world.feature_id[r].astype(np.int64),
        xyz_m=np.asarray(xyz, dtype=np.float64),
        cov=np.broadcast_to(xyz_std_m**2 * np.eye(3), (r.shape[0], 3, 3)).copy(),
        descriptors=np.array(desc, dtype=np.uint8).reshape(-1, DESCRIPTOR_BYTES),
        n_views=np.array(counts, dtype=np.int64),
    )


def keypoint_truth(
    world: World, frame: RenderedFrame, uv_px: ArrayLike, *, truth_px: float
) -> IntArray:
    """Label keypoints with the landmark drawn nearest them (renderer ids; scoring only).

    Args:
        world: the world (its landmark ids).
        frame: the rendered frame the keypoints were found in.
        uv_px: (N, 2) keypoints, pixels.
        truth_px: a keypoint is on a landmark within this distance of its projection.

    Returns:
        (N,) landmark ids, -1 for keypoints on no landmark.
    """
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    out = np.full(uv.shape[0], -1, dtype=np.int64)
    if not uv.shape[0] or not frame.uv_px.shape[0]:
        return out
    d = np.linalg.norm(uv[:, None, :] - frame.uv_px[None, :, :], axis=2)
    j = np.argmin(d, axis=1)
    near = d[np.arange(uv.shape[0]), j] <= truth_px
    out[near] = world.feature_id[frame.landmark_idx[j[near]]]
    return out
