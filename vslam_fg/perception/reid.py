"""Re-identification of mapped landmarks in an image: descriptor matching, a gate, a check.

:class:`ReIdentifier` holds the feature map's landmarks (ids, world positions, covariances and
their 32-byte ORB descriptors) with the camera and its mount. :meth:`ReIdentifier.match` takes
the keypoints of one image (pixels and ORB descriptors, e.g. the tracker's tracks) and returns
an :class:`Association`: which keypoint is which mapped landmark, verified geometrically.

1. **Candidates.** With a pose estimate (the filter-equivalent marginal, body-frame
   covariance ``P``), each landmark is projected (eq. 1 after the mount,
   :func:`~vslam_fg.geometry.camera.world_to_pixels_jacobians`) and its pixel covariance
   ``S = H_pose P H_pose^T + H_point Sigma_l H_point^T + sigma_px^2 I`` propagated to first
   order. A landmark is *in view* when it lies in the depth range and its ``gate_sigma``
   ellipse overlaps the image. A keypoint may match a landmark in view only inside that
   ellipse (Mahalanobis distance ``<= gate_sigma``). Without a pose estimate (a kidnapped
   start, a relocalisation), every landmark is a candidate for every keypoint.
2. **Descriptors.** Among its candidates, a keypoint keeps its nearest landmark in Hamming
   distance if the distance is at most ``max_hamming_bits`` (``max_hamming_gated_bits``
   inside a pose gate, where the geometry already narrows the candidates) and passes Lowe's
   ratio test
   against the second nearest (D. Lowe, "Distinctive image features from scale-invariant
   keypoints", IJCV 2004). A landmark claimed by several keypoints keeps the nearest.
3. **Verification.** PnP-RANSAC (``cv2.solvePnPRansac``, AP3P minimal samples) on the
   tentative matches' 3D landmark positions, then the camera pose it finds is brought back
   to a planar robot pose and refined by Gauss-Newton on the reprojection errors of the
   inliers (the planar model of eq. 1, three degrees of freedom; each residual whitened by
   the landmark's projected covariance plus the keypoint noise), reclassifying the inliers
   at each round. With a pose estimate, the refinement is also started from it (on every
   gated match) and the solution with more inliers is kept. The association is accepted
   only when at least ``min_inliers`` matches reproject within ``gate_sigma`` standard
   deviations and, with a pose estimate, the verified pose agrees with it
   (``pose_gate_chi2``); otherwise nothing is accepted.

The verified pose's covariance is ``(J^T J)^-1`` of the last whitened Gauss-Newton step,
returned in the body frame (the convention of :class:`~vslam_fg.estimation.base.PoseEstimate`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vslam_fg.errors import ConfigError
from vslam_fg.estimation.base import PoseEstimate
from vslam_fg.geometry import se2
from vslam_fg.geometry.camera import CameraMount, PinholeCamera, world_to_pixels_jacobians
from vslam_fg.geometry.se2 import pose_cov_world_to_body, wrap_angle
from vslam_fg.perception.describe import DESCRIPTOR_BYTES

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
UInt8Array = NDArray[np.uint8]

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class ReIdParams:
    """Matching, gating and verification of the re-identification (module docstring).

    Attributes:
        max_hamming_bits: largest Hamming distance of an accepted descriptor match (of 256),
            without a pose estimate.
        max_hamming_gated_bits: the same inside the gate of a pose estimate.
        ratio: Lowe's ratio: the nearest candidate must be nearer than ``ratio`` times the
            second nearest (1.0: no ratio test).
        gate_sigma: half-size of the projected gate, in standard deviations (Mahalanobis
            distance; 3: the 3-sigma ellipse).
        pixel_std_px: pixel noise of a keypoint, added to the projected covariance and used
            for the verified pose's covariance.
        min_inliers: fewest verified matches for an accepted association (N).
        ransac_px: reprojection error of a PnP-RANSAC inlier, pixels (loose: the refinement
            decides the inliers by their Mahalanobis distance).
        ransac_iterations: PnP-RANSAC iterations.
        ransac_confidence: PnP-RANSAC confidence.
        refine_rounds: Gauss-Newton / inlier reclassification rounds of the planar refinement.
        pose_gate_chi2: with a pose estimate, the verified pose must lie within this squared
            Mahalanobis distance of it (3 degrees of freedom; 16.27: the 99.9 % bound), else
            nothing is accepted.
        guided_max_bits: after an accepted verification, the landmarks still unmatched are
            projected from the verified pose, and an unmatched keypoint inside a landmark's
            ``gate_sigma`` ellipse is taken as that landmark when its descriptor is within
            this Hamming distance (the nearest in the ellipse; one-to-one; no ratio test,
            the verified pose narrows the candidates). 0: no guided pass.
    """

    max_hamming_bits: int = 64
    max_hamming_gated_bits: int = 80
    ratio: float = 0.8
    gate_sigma: float = 3.0
    pixel_std_px: float = 1.0
    min_inliers: int = 8
    ransac_px: float = 8.0
    ransac_iterations: int = 300
    ransac_confidence: float = 0.999
    refine_rounds: int = 3
    pose_gate_chi2: float = 16.27
    guided_max_bits: int = 0

    def __post_init__(self) -> None:
        for name in ("max_hamming_bits", "max_hamming_gated_bits"):
            v = getattr(self, name)
            if not 0 < v <= 8 * DESCRIPTOR_BYTES:
                raise ConfigError(f"reid.{name} must be in (0, 256], got {v}")
        if not 0 < self.ratio <= 1:
            raise ConfigError(f"reid.ratio must be in (0, 1], got {self.ratio}")
        if not (self.gate_sigma > 0 and self.pixel_std_px > 0 and self.ransac_px > 0):
            raise ConfigError("reid: gate_sigma, pixel_std_px and ransac_px must be positive")
        if self.min_inliers < 4:
            raise ConfigError(f"reid.min_inliers must be >= 4, got {self.min_inliers}")
        if self.ransac_iterations < 1 or not 0 < self.ransac_confidence < 1:
            raise ConfigError("reid: need ransac_iterations >= 1 and 0 < ransac_confidence < 1")
        if not self.pose_gate_chi2 > 0:
            raise ConfigError(f"reid.pose_gate_chi2 must be > 0, got {self.pose_gate_chi2}")
        if self.refine_rounds < 1:
            raise ConfigError(f"reid.refine_rounds must be >= 1, got {self.refine_rounds}")
        if not 0 <= self.guided_max_bits <= 8 * DESCRIPTOR_BYTES:
            raise ConfigError(
                f"reid.guided_max_bits must be in [0, 256], got {self.guided_max_bits}"
            )


@dataclass(frozen=True, kw_only=True)
class Association:
    """The keypoints of one image matched to mapped landmarks.

    Attributes:
        keypoint_index: (M,) rows of the image's keypoints with a tentative match (passed
            the gate and the descriptor tests).
        landmark_id: (M,) the mapped landmark each matched.
        inlier: (M,) True for the matches the verification kept (all False when it failed).
        accepted: the verification found at least ``min_inliers`` inliers.
        pose: the verified pose (None when not accepted).
        with_prior: matched with a pose estimate (gated) or without (all landmarks).
        n_keypoints: keypoints given.
        n_in_view: landmarks predicted in view (without a prior: every landmark).
        n_rejected_gate: keypoints with no landmark inside their gate.
        n_rejected_descriptor: gated keypoints with no descriptor match (too far, ratio test,
            or a landmark claimed by a nearer keypoint).
        n_rejected_verification: tentative matches the verification rejected.
        n_guided: accepted matches added by the guided pass (``guided_max_bits``).
    """

    keypoint_index: IntArray
    landmark_id: IntArray
    inlier: BoolArray
    accepted: bool
    pose: PoseEstimate | None
    with_prior: bool
    n_keypoints: int
    n_in_view: int
    n_rejected_gate: int
    n_rejected_descriptor: int
    n_rejected_verification: int
    n_guided: int = 0

    @property
    def n_matched(self) -> int:
        """Tentative matches."""
        return int(self.keypoint_index.shape[0])

    @property
    def n_accepted(self) -> int:
        """Accepted matches (inliers of an accepted verification)."""
        return int(self.inlier.sum()) if self.accepted else 0

    def accepted_pairs(self) -> tuple[IntArray, IntArray]:
        """Return ``(keypoint_index, landmark_id)`` of the accepted matches, each (A,)."""
        if not self.accepted:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return self.keypoint_index[self.inlier], self.landmark_id[self.inlier]


@dataclass(frozen=True, kw_only=True)
class PlanarFix:
    """A planar pose verified against matches.

    Attributes:
        pose_xyt: (3,) ``world_T_robot``.
        cov_world: (3, 3) covariance, world-additive ``(x, y, theta)``.
        inlier: (M,) matches reprojecting within the threshold.
        rms_px: RMS whitened reprojection error of the inliers (standard deviations).
    """

    pose_xyt: FloatArray
    cov_world: FloatArray
    inlier: BoolArray
    rms_px: float


def hamming_matrix(a: UInt8Array, b: UInt8Array) -> NDArray[np.int64]:
    """Hamming distances between every row of ``a`` (N, 32) and of ``b`` (K, 32), (N, K) bits.

    With the bits as 0/1 vectors, ``|x xor y| = |x| + |y| - 2 x.y``: one matrix product
    (float32 holds these small integers exactly).
    """
    xa = np.unpackbits(np.asarray(a, np.uint8), axis=1).astype(np.float32)
    xb = np.unpackbits(np.asarray(b, np.uint8), axis=1).astype(np.float32)
    d = xa.sum(axis=1)[:, None] + xb.sum(axis=1)[None, :] - 2.0 * (xa @ xb.T)
    return np.asarray(np.rint(d), dtype=np.int64)


def projected_gate(
    camera: PinholeCamera,
    mount: CameraMount,
    prior: PoseEstimate,
    xyz_m: FloatArray,
    cov: FloatArray,
    pixel_std_px: float,
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Predict the landmarks' pixels and pixel covariances from a pose estimate.

    Args:
        camera: intrinsics.
        mount: camera mount.
        prior: the pose estimate (mean and body-frame covariance).
        xyz_m: (K, 3) landmark positions, world frame, metres.
        cov: (K, 3, 3) their covariances, square metres.
        pixel_std_px: keypoint noise added to the prediction.

    Returns:
        ``(uv_px (K, 2), S (K, 2, 2), in_depth (K,))``: predicted pixels, their covariances,
        and which landmarks lie in the camera's depth range (NaN rows behind the camera).
    """
    uv, Hp, Hl, depth = world_to_pixels_jacobians(
        camera, mount, prior.mean_xyt, xyz_m, pose_tangent="body"
    )
    P = np.asarray(prior.cov, dtype=np.float64).reshape(3, 3)
    S = (
        Hp @ P @ np.swapaxes(Hp, 1, 2)
        + Hl @ cov @ np.swapaxes(Hl, 1, 2)
        + pixel_std_px**2 * np.eye(2)
    )
    with np.errstate(invalid="ignore"):
        ok = (depth >= camera.min_depth_m) & (depth <= camera.max_depth_m)
    return uv, S, np.asarray(ok & np.isfinite(uv).all(axis=1), dtype=np.bool_)


def _robot_pose_from_pnp(rvec: FloatArray, tvec: FloatArray, mount: CameraMount) -> FloatArray:
    """Planar robot pose of a PnP camera pose (``cam_p = R world_p + t``), (3,)."""
    import cv2

    R, _ = cv2.Rodrigues(rvec)
    centre = -R.T @ tvec.reshape(3)
    z_axis = R[2, :]  # the optical axis in the world frame
    theta = math.atan2(float(z_axis[1]), float(z_axis[0]))
    d = mount.robot_T_cam()[:3, 3]
    c, s = math.cos(theta), math.sin(theta)
    x = float(centre[0]) - (c * d[0] - s * d[1])
    y = float(centre[1]) - (s * d[0] + c * d[1])
    return np.array([x, y, theta])


def _whitened(
    camera: PinholeCamera,
    mount: CameraMount,
    pose: FloatArray,
    world_p: FloatArray,
    world_cov: FloatArray,
    uv_px: FloatArray,
    pixel_std_px: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Whitened reprojection residuals and Jacobians of matches at a pose.

    Returns:
        ``(r (M, 2), J (M, 2, 3), d2 (M,), depth (M,))``: ``L^-1 (uv - pi)``, ``L^-1 H_pose``
        (world-additive tangent) and the squared Mahalanobis distance, with
        ``L L^T = H_point Sigma H_point^T + sigma_px^2 I``.
    """
    pred, Hp, Hl, depth = world_to_pixels_jacobians(camera, mount, pose, world_p)
    S = Hl @ world_cov @ np.swapaxes(Hl, 1, 2) + pixel_std_px**2 * np.eye(2)
    good: BoolArray = np.asarray(
        np.isfinite(S).all(axis=(1, 2)) & np.isfinite(pred).all(axis=1), dtype=np.bool_
    )
    S = np.where(good[:, None, None], S, np.eye(2))
    Linv = np.linalg.inv(np.linalg.cholesky(S))
    res = np.where(good[:, None], uv_px - pred, 1e6)
    r = np.einsum("mij,mj->mi", Linv, res)
    J = Linv @ np.where(good[:, None, None], Hp, 0.0)
    return r, J, np.sum(r**2, axis=1), depth


def refine_planar(
    camera: PinholeCamera,
    mount: CameraMount,
    pose_xyt: ArrayLike,
    world_p: FloatArray,
    world_cov: FloatArray,
    uv_px: FloatArray,
    params: ReIdParams,
    initial_inliers: BoolArray | None = None,
) -> PlanarFix:
    """Refine a planar pose on matches by Gauss-Newton, reclassifying the inliers each round.

    Each residual is whitened by its predicted covariance ``H_point Sigma H_point^T +
    sigma_px^2 I`` (the landmark's uncertainty seen from the pose, plus the keypoint noise);
    a match is an inlier when its Mahalanobis distance is at most ``gate_sigma`` and it lies
    in front of the camera. The Gauss-Newton steps are iteratively reweighted with the Cauchy
    kernel of scale ``gate_sigma``, so that an outlier inside the gate pulls little.

    Args:
        camera: intrinsics.
        mount: camera mount.
        pose_xyt: (3,) initial ``world_T_robot``.
        world_p: (M, 3) matched landmark positions, metres.
        world_cov: (M, 3, 3) their covariances, square metres.
        uv_px: (M, 2) their keypoints, pixels.
        params: thresholds (``gate_sigma``, ``refine_rounds``, ``pixel_std_px``).
        initial_inliers: (M,) the matches of the first round (None: those within the gate
            at the initial pose), e.g. every match when starting from a pose estimate whose
            own gate chose them.

    Returns:
        The refined pose, its world-frame covariance and the inliers.
    """
    pose = np.asarray(pose_xyt, dtype=np.float64).reshape(3).copy()
    m = world_p.shape[0]
    g2 = params.gate_sigma**2
    cov_w = np.full((3, 3), np.nan)
    inl = np.zeros(m, dtype=np.bool_)
    for rnd in range(params.refine_rounds):
        _, _, d2, depth = _whitened(
            camera, mount, pose, world_p, world_cov, uv_px, params.pixel_std_px
        )
        with np.errstate(invalid="ignore"):
            inl = np.asarray((depth > camera.min_depth_m) & (d2 <= g2), np.bool_)
        if rnd == 0 and initial_inliers is not None:
            inl = np.asarray(initial_inliers, dtype=np.bool_) & (depth > camera.min_depth_m)
        if int(inl.sum()) < 3:
            break
        for _gn in range(5):
            r, J, _, _ = _whitened(
                camera,
                mount,
                pose,
                world_p[inl],
                world_cov[inl],
                uv_px[inl],
                params.pixel_std_px,
            )
            # Cauchy weights (scale gate_sigma): an outlier that slipped in pulls little
            sw = np.sqrt(1.0 / (1.0 + np.sum(r**2, axis=1) / g2))
            Jm = (J * sw[:, None, None]).reshape(-1, 3)
            delta, *_ = np.linalg.lstsq(Jm, (r * sw[:, None]).reshape(-1), rcond=None)
            pose = pose + delta
            pose[2] = wrap_angle(float(pose[2]))
            if float(np.abs(delta).max()) < 1e-9:
                break
        cov_w = np.linalg.pinv(Jm.T @ Jm)
    _, _, d2, depth = _whitened(camera, mount, pose, world_p, world_cov, uv_px, params.pixel_std_px)
    with np.errstate(invalid="ignore"):
        inl = np.asarray((depth > camera.min_depth_m) & (d2 <= g2), np.bool_)
    rms = float(np.sqrt(np.mean(d2[inl]))) if inl.any() else math.nan
    return PlanarFix(pose_xyt=pose, cov_world=cov_w, inlier=inl, rms_px=rms)


def better_fix(a: PlanarFix | None, b: PlanarFix | None) -> PlanarFix | None:
    """Return the fix with more inliers (then the smaller whitened RMS); None if neither."""
    if a is None or b is None:
        return a if b is None else b
    na, nb = int(a.inlier.sum()), int(b.inlier.sum())
    if na != nb:
        return a if na > nb else b
    ra = a.rms_px if math.isfinite(a.rms_px) else math.inf
    rb = b.rms_px if math.isfinite(b.rms_px) else math.inf
    return a if ra <= rb else b


def verify_pnp(
    camera: PinholeCamera,
    mount: CameraMount,
    world_p: FloatArray,
    world_cov: FloatArray,
    uv_px: FloatArray,
    params: ReIdParams,
    rng: np.random.Generator,
) -> PlanarFix | None:
    """Verify matches by PnP-RANSAC and a planar refinement (module docstring, step 3).

    Args:
        camera: intrinsics.
        mount: camera mount.
        world_p: (M, 3) matched landmark positions, metres.
        world_cov: (M, 3, 3) their covariances, square metres.
        uv_px: (M, 2) their keypoints, pixels.
        params: thresholds.
        rng: seeds OpenCV's RANSAC (``cv2.setRNGSeed``) for a reproducible sample.

    Returns:
        The planar fix, or None when PnP finds no pose (fewer than 4 matches, or no model).
    """
    import cv2

    if world_p.shape[0] < 4:
        return None
    cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
    ok, rvec, tvec, _ = cv2.solvePnPRansac(
        world_p.astype(np.float64).reshape(-1, 1, 3),
        uv_px.astype(np.float64).reshape(-1, 1, 2),
        camera.matrix(),
        None,
        iterationsCount=params.ransac_iterations,
        reprojectionError=float(params.ransac_px),
        confidence=params.ransac_confidence,
        flags=cv2.SOLVEPNP_AP3P,
    )
    if not ok or rvec is None or tvec is None:
        return None
    start = _robot_pose_from_pnp(np.asarray(rvec, np.float64), np.asarray(tvec, np.float64), mount)
    if not np.all(np.isfinite(start)):
        return None
    return refine_planar(camera, mount, start, world_p, world_cov, uv_px, params)


def pose_consistent(prior: PoseEstimate, fix: PoseEstimate, chi2: float) -> bool:
    """Tell whether a verified pose agrees with the pose estimate it was gated with.

    The body-frame difference ``xi = Log(prior^-1 fix)`` against ``P_prior + P_fix`` (both
    body-frame; the fix's covariance is taken at the prior's tangent, to first order).
    """
    xi = se2.log(se2.between(prior.mean_xyt, fix.mean_xyt)).reshape(3)
    C = np.asarray(prior.cov, np.float64) + np.asarray(fix.cov, np.float64)
    try:
        m2 = float(xi @ np.linalg.solve(C, xi))
    except np.linalg.LinAlgError:
        return False
    return bool(np.isfinite(m2) and m2 <= chi2)


class ReIdentifier:
    """Match image keypoints to a feature map's landmarks (module docstring).

    Args:
        landmark_id: (K,) the map's landmark ids.
        xyz_m: (K, 3) their world positions, metres.
        cov: (K, 3, 3) their covariances, square metres.
        descriptors: (K, 32) uint8 ORB descriptors (the map's appearance column).
        camera: intrinsics.
        mount: camera mount.
        params: matching parameters (default :class:`ReIdParams`).
        rng: generator of the RANSAC seeds (default: seeded with 0).
    """

    def __init__(
        self,
        *,
        landmark_id: ArrayLike,
        xyz_m: ArrayLike,
        cov: ArrayLike,
        descriptors: ArrayLike,
        camera: PinholeCamera,
        mount: CameraMount,
        params: ReIdParams | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.landmark_id = np.asarray(landmark_id, dtype=np.int64).reshape(-1)
        k = self.landmark_id.shape[0]
        self.xyz_m = np.asarray(xyz_m, dtype=np.float64).reshape(k, 3)
        self.cov = np.asarray(cov, dtype=np.float64).reshape(k, 3, 3)
        self.descriptors = np.asarray(descriptors, dtype=np.uint8).reshape(k, DESCRIPTOR_BYTES)
        self.camera = camera
        self.mount = mount
        self.params = params if params is not None else ReIdParams()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        # a landmark with an all-zero descriptor has no appearance: it never matches
        self._described = np.asarray(self.descriptors.any(axis=1), dtype=np.bool_)

    def __len__(self) -> int:
        return int(self.landmark_id.shape[0])

    def rows_of(self, landmark_id: ArrayLike) -> IntArray:
        """Return the row of each landmark id, (M,), -1 where the id is not in the map."""
        q = np.asarray(landmark_id, dtype=np.int64).reshape(-1)
        order = np.argsort(self.landmark_id, kind="stable")
        sid = self.landmark_id[order]
        if sid.shape[0] == 0:
            return np.full(q.shape[0], -1, np.int64)
        pos = np.clip(np.searchsorted(sid, q), 0, sid.shape[0] - 1)
        return np.where(sid[pos] == q, order[pos], -1).astype(np.int64)

    def consistent(self, uv_px: ArrayLike, landmark_id: ArrayLike, pose: PoseEstimate) -> BoolArray:
        """Tell which (keypoint, landmark) pairs lie inside the gate of a pose estimate.

        The pair is kept when the landmark is in the map, in the depth range, and the
        keypoint lies within ``gate_sigma`` of its predicted pixel under the projected
        covariance (pose, landmark and keypoint noise; :func:`projected_gate`).

        Args:
            uv_px: (M, 2) keypoints, pixels.
            landmark_id: (M,) the landmarks they are associated with.
            pose: the pose estimate.

        Returns:
            (M,) booleans.
        """
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        rows = self.rows_of(landmark_id)
        known = rows >= 0
        r = np.where(known, rows, 0)
        pred, S, in_depth = projected_gate(
            self.camera, self.mount, pose, self.xyz_m[r], self.cov[r], self.params.pixel_std_px
        )
        ok = known & in_depth
        S = np.where(ok[:, None, None], S, np.eye(2))
        d = np.where(ok[:, None], uv - pred, 0.0)
        d2 = np.einsum("mi,mij,mj->m", d, np.linalg.inv(S), d)
        return np.asarray(ok & (d2 <= self.params.gate_sigma**2), dtype=np.bool_)

    def match(
        self, uv_px: ArrayLike, descriptors: ArrayLike, prior: PoseEstimate | None
    ) -> Association:
        """Match one image's keypoints to the map and verify the matches.

        Args:
            uv_px: (N, 2) keypoints, pixels.
            descriptors: (N, 32) uint8 their ORB descriptors (all-zero rows never match).
            prior: the current pose estimate (gated matching), or None (all landmarks).

        Returns:
            The association (see :class:`Association`).
        """
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        desc = np.asarray(descriptors, dtype=np.uint8).reshape(-1, DESCRIPTOR_BYTES)
        n = uv.shape[0]
        p = self.params
        allowed = np.broadcast_to(self._described, (n, len(self))).copy()
        kp_described = np.asarray(desc.any(axis=1), dtype=np.bool_)
        allowed &= kp_described[:, None]
        described = allowed.copy()
        if prior is not None:
            pred, S, in_depth = projected_gate(
                self.camera, self.mount, prior, self.xyz_m, self.cov, p.pixel_std_px
            )
            half = p.gate_sigma * np.sqrt(np.clip(np.stack([S[:, 0, 0], S[:, 1, 1]], 1), 0, None))
            with np.errstate(invalid="ignore"):
                overlap = (
                    (pred[:, 0] + half[:, 0] >= 0)
                    & (pred[:, 0] - half[:, 0] <= self.camera.width_px)
                    & (pred[:, 1] + half[:, 1] >= 0)
                    & (pred[:, 1] - half[:, 1] <= self.camera.height_px)
                )
            in_view = np.asarray(in_depth & overlap, dtype=np.bool_)
            cols = np.flatnonzero(in_view)
            r = uv[:, None, :] - pred[cols][None, :, :]
            d2 = np.einsum("nki,kij,nkj->nk", r, np.linalg.inv(S[cols]), r)
            gated = np.zeros((n, len(self)), dtype=np.bool_)
            gated[:, cols] = d2 <= p.gate_sigma**2
            allowed &= gated
            n_in_view = int(in_view.sum())
        else:
            n_in_view = len(self)
        has_cand = allowed.any(axis=1)
        n_rej_gate = int(n - has_cand.sum()) if prior is not None else 0
        max_bits = p.max_hamming_gated_bits if prior is not None else p.max_hamming_bits
        kp, lm = self._descriptor_matches(desc, allowed, described, max_bits)
        n_rej_desc = int(has_cand.sum()) - int(kp.shape[0])
        inlier = np.zeros(kp.shape[0], dtype=np.bool_)
        accepted = False
        pose: PoseEstimate | None = None
        fix = verify_pnp(self.camera, self.mount, self.xyz_m[lm], self.cov[lm], uv[kp], p, self.rng)
        if prior is not None and kp.shape[0] >= p.min_inliers:
            # a second hypothesis: the refinement from the pose estimate, on every gated match
            alt = refine_planar(
                self.camera,
                self.mount,
                prior.mean_xyt,
                self.xyz_m[lm],
                self.cov[lm],
                uv[kp],
                p,
                initial_inliers=np.ones(kp.shape[0], dtype=np.bool_),
            )
            fix = better_fix(fix, alt)
        if fix is not None:
            inlier = fix.inlier
            if int(inlier.sum()) >= p.min_inliers and np.all(np.isfinite(fix.cov_world)):
                pose = PoseEstimate(
                    t_ns=prior.t_ns if prior is not None else 0,
                    mean_xyt=fix.pose_xyt.copy(),
                    cov=pose_cov_world_to_body(fix.pose_xyt, fix.cov_world),
                )
                accepted = prior is None or pose_consistent(prior, pose, p.pose_gate_chi2)
                if not accepted:
                    pose = None
        n_rej_ver = int(kp.shape[0] - (inlier.sum() if accepted else 0))
        n_guided = 0
        if accepted and pose is not None and p.guided_max_bits > 0:
            gk, gl = self._guided_matches(uv, desc, kp_described, kp, lm, pose)
            n_guided = int(gk.shape[0])
            if n_guided:
                kp = np.concatenate([kp, gk])
                lm = np.concatenate([lm, gl])
                inlier = np.concatenate([inlier, np.ones(n_guided, dtype=np.bool_)])
                o = np.argsort(kp, kind="stable")  # keypoint rows increasing, as documented
                kp, lm, inlier = kp[o], lm[o], inlier[o]
        return Association(
            keypoint_index=kp,
            landmark_id=self.landmark_id[lm].copy(),
            inlier=inlier if accepted else np.zeros(kp.shape[0], dtype=np.bool_),
            accepted=accepted,
            pose=pose,
            with_prior=prior is not None,
            n_keypoints=n,
            n_in_view=n_in_view,
            n_rejected_gate=n_rej_gate,
            n_rejected_descriptor=n_rej_desc,
            n_rejected_verification=n_rej_ver,
            n_guided=n_guided,
        )

    def _guided_matches(
        self,
        uv: FloatArray,
        desc: UInt8Array,
        kp_described: BoolArray,
        kp: IntArray,
        lm: IntArray,
        pose: PoseEstimate,
    ) -> tuple[IntArray, IntArray]:
        """The guided pass (``ReIdParams.guided_max_bits``) from a verified pose.

        Returns:
            ``(keypoint rows (G,), landmark rows (G,))`` of the new matches.
        """
        p = self.params
        free_kp = kp_described.copy()
        free_kp[kp] = False
        free_lm = self._described.copy()
        free_lm[lm] = False
        pred, S, in_depth = projected_gate(
            self.camera, self.mount, pose, self.xyz_m, self.cov, p.pixel_std_px
        )
        rows, cols = np.flatnonzero(free_kp), np.flatnonzero(free_lm & in_depth)
        if rows.size == 0 or cols.size == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        r = uv[rows][:, None, :] - pred[cols][None, :, :]
        d2 = np.einsum("nki,kij,nkj->nk", r, np.linalg.inv(S[cols]), r)
        H = hamming_matrix(desc[rows], self.descriptors[cols])
        ok = (d2 <= p.gate_sigma**2) & (H <= p.guided_max_bits)
        cost = np.where(ok, d2, np.inf)
        out_k: list[int] = []
        out_l: list[int] = []
        # greedy one-to-one on the Mahalanobis distance: the nearest pairs first
        for flat in np.argsort(cost, axis=None, kind="stable").tolist():
            i, j = divmod(flat, cols.size)
            if not np.isfinite(cost[i, j]):
                break
            if i in out_k or j in out_l:
                continue
            out_k.append(i)
            out_l.append(j)
        return rows[out_k].astype(np.int64), cols[out_l].astype(np.int64)

    def _descriptor_matches(
        self, desc: UInt8Array, allowed: BoolArray, rivals: BoolArray, max_bits: int
    ) -> tuple[IntArray, IntArray]:
        """Nearest allowed landmark of each keypoint, with the threshold, ratio and one-to-one.

        The ratio test compares the nearest allowed landmark with the second nearest among
        ``rivals`` (every described landmark: a descriptor that is ambiguous in the map is
        ambiguous whatever the gate says).

        Returns:
            ``(keypoint rows (M,), landmark rows (M,))``, keypoint rows increasing.
        """
        n = desc.shape[0]
        if n == 0 or len(self) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        p = self.params
        big = 8 * DESCRIPTOR_BYTES + 1
        H = hamming_matrix(desc, self.descriptors)
        D = np.where(allowed, H, big)
        rows = np.arange(n)
        best = np.argmin(D, axis=1)
        d1 = D[rows, best]
        R = np.where(rivals, H, big)
        R[rows, best] = big
        d2 = R.min(axis=1)
        ok = (d1 <= max_bits) & (d1 < p.ratio * d2)
        kp = np.flatnonzero(ok)
        lm = best[kp]
        # one-to-one: a landmark claimed twice keeps its nearest keypoint
        if kp.size:
            o = np.lexsort((d1[kp], lm))
            first = np.ones(o.size, dtype=np.bool_)
            first[1:] = lm[o][1:] != lm[o][:-1]
            keep = np.sort(o[first])
            kp, lm = kp[keep], lm[keep]
        return kp.astype(np.int64), lm.astype(np.int64)
