"""A landmark map with appearance from rendered views, and the truth of keypoints (for scoring).

:func:`map_from_views` builds what a mapping run leaves for re-identification, the cheap way:
the landmarks drawn in a drive's rendered views, each at its world position plus seeded noise
of ``xyz_std_m`` (with that covariance), and each with the ORB descriptor computed **in a
rendered image** at its projection (:func:`~vslam_fg.perception.describe.orb_descriptors`):
the view whose drawn radius is the median of the landmark's views. The descriptors come
from pixels, not from the renderer's texture ids; the positions come from the world (the
mapping's geometry is not what is tested here).

:func:`keypoint_truth` labels keypoints with the landmark they lie on (the renderer's ids,
for scoring only); :func:`revisit_frames` renders a revisit with fresh keypoints in each
frame and :func:`score_revisit` matches and scores it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vslam_fg.estimation.base import PoseEstimate
from vslam_fg.geometry import se2
from vslam_fg.geometry.camera import CameraMount, PinholeCamera
from vslam_fg.perception.describe import DESCRIPTOR_BYTES, DescriptorParams, orb_descriptors
from vslam_fg.perception.detect import DetectParams, detect_corners
from vslam_fg.perception.evaluate import ReIdScore, ReIdScorer
from vslam_fg.perception.reid import Association, ReIdentifier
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


@dataclass(frozen=True, kw_only=True)
class RevisitFrame:
    """A rendered frame of a revisit with its keypoints.

    Attributes:
        pose_xyt: (3,) the true ``world_T_robot``.
        render: the rendered frame (its landmarks are the truth).
        uv_px: (N, 2) keypoints: Shi-Tomasi corners (:func:`detect_corners`).
        descriptors: (N, 32) their ORB descriptors.
    """

    pose_xyt: FloatArray
    render: RenderedFrame
    uv_px: FloatArray
    descriptors: UInt8Array


def revisit_frames(
    world: World,
    camera: PinholeCamera,
    mount: CameraMount,
    poses_xyt: ArrayLike,
    *,
    velocity_vw: ArrayLike | None = None,
    max_incidence_deg: float = 80.0,
    detect: DetectParams | None = None,
    descriptor: DescriptorParams | None = None,
) -> list[RevisitFrame]:
    """Render views and find fresh keypoints (corners and their ORB descriptors) in each.

    Args:
        world: the world.
        camera: intrinsics.
        mount: camera mount.
        poses_xyt: (F, 3) ``world_T_robot``.
        velocity_vw: (F, 2) motion, for the blur (None: no blur).
        max_incidence_deg: the feature sensor's facing limit.
        detect: corner detection (default :class:`DetectParams`; ``max_features`` corners).
        descriptor: ORB parameters (default :class:`DescriptorParams`).

    Returns:
        The frames (keypoints that could not be described are dropped).
    """
    poses = np.asarray(poses_xyt, dtype=np.float64).reshape(-1, 3)
    vel = None if velocity_vw is None else np.asarray(velocity_vw, dtype=np.float64)
    dp = detect if detect is not None else DetectParams()
    op = descriptor if descriptor is not None else DescriptorParams()
    out = []
    for k in range(poses.shape[0]):
        f = render_frame(
            world,
            camera,
            mount,
            poses[k],
            velocity_vw=None if vel is None else vel[k],
            max_incidence_deg=max_incidence_deg,
        )
        uv = detect_corners(f.gray, np.zeros((0, 2)), dp.max_features, dp)
        desc, ok = orb_descriptors(f.gray, uv, op)
        out.append(RevisitFrame(pose_xyt=poses[k], render=f, uv_px=uv[ok], descriptors=desc[ok]))
    return out


def pose_error(est: PoseEstimate, truth_xyt: ArrayLike) -> FloatArray:
    """Return ``(position error m, |heading error| rad)`` of an estimate, (2,)."""
    d = est.mean_xyt - np.asarray(truth_xyt, dtype=np.float64).reshape(3)
    return np.array([float(np.hypot(d[0], d[1])), abs(se2.wrap_angle(float(d[2])))])


def score_revisit(
    world: World,
    reid: ReIdentifier,
    frames: list[RevisitFrame],
    *,
    mapped_id: ArrayLike,
    prior_std_xyt: tuple[float, float, float] | None,
    rng: np.random.Generator,
    truth_px: float,
) -> tuple[ReIdScore, list[Association], FloatArray]:
    """Match every frame of a revisit and score it with the renderer's ids.

    Args:
        world: the world (its landmark ids).
        reid: the re-identifier holding the map.
        frames: the revisit.
        mapped_id: the map's landmark ids (true ids).
        prior_std_xyt: with a prior: the body-frame std of the pose estimate, drawn around
            the truth at each frame (and given as its covariance); None: no prior.
        rng: generator of the prior draws.
        truth_px: a keypoint is on a landmark within this distance of its projection.

    Returns:
        The score, the associations, and the accepted fixes' errors (A, 2) (m, rad).
    """
    scorer = ReIdScorer(np.asarray(mapped_id, dtype=np.int64))
    P = None if prior_std_xyt is None else np.diag(np.asarray(prior_std_xyt) ** 2)
    assocs: list[Association] = []
    errs: list[FloatArray] = []
    for k, fr in enumerate(frames):
        prior = None
        if P is not None:
            xi = rng.multivariate_normal(np.zeros(3), P)
            prior = PoseEstimate(t_ns=k, mean_xyt=se2.compose(fr.pose_xyt, se2.exp(xi)), cov=P)
        a = reid.match(fr.uv_px, fr.descriptors, prior)
        kp, lid = a.accepted_pairs()
        truth = keypoint_truth(world, fr.render, fr.uv_px, truth_px=truth_px)
        scorer.add(truth, world.feature_id[fr.render.landmark_idx], kp, lid)
        assocs.append(a)
        if a.pose is not None:
            errs.append(pose_error(a.pose, fr.pose_xyt))
    e = np.array(errs, dtype=np.float64).reshape(-1, 2)
    return scorer.result(), assocs, e
