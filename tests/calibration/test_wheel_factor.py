"""The wheel odometry factor over (Pose2, Pose2, (R, L)) against gtsam's BetweenFactorPose2."""

from __future__ import annotations

import gtsam
import numpy as np

from vslam_fg.estimation.extrinsic import WHEELS_KEY, _pose_key, _wheel_factor
from vslam_fg.models.unicycle import increment

TOL = 1e-6


def test_wheel_factor_is_the_between_factor_of_its_arc() -> None:
    rng = np.random.default_rng(5)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.002, 0.005]))
    for _ in range(5):
        a = gtsam.Pose2(*rng.normal(size=3))
        w = np.array([0.04, 0.3]) * (1 + 0.05 * rng.normal(size=2))
        d_rl = rng.normal(size=2)
        R, L = w
        arc = increment(R * (d_rl[0] + d_rl[1]) / 2, R * (d_rl[0] - d_rl[1]) / L)
        # near the arc (as near the optimum), where gtsam's Jacobians of Logmap are exact
        b = a.compose(gtsam.Pose2(*arc)).compose(gtsam.Pose2(*(rng.normal(size=3) * 1e-3)))
        ref = gtsam.BetweenFactorPose2(_pose_key(0), _pose_key(1), gtsam.Pose2(*arc), noise)
        f = _wheel_factor(0, 1, d_rl, noise)
        v = gtsam.Values()
        v.insert(_pose_key(0), a)
        v.insert(_pose_key(1), b)
        v.insert(WHEELS_KEY, w)
        np.testing.assert_allclose(f.unwhitenedError(v), ref.unwhitenedError(v), atol=1e-12)
        A, _ = f.linearize(v).jacobian()
        A_ref, _ = ref.linearize(v).jacobian()
        np.testing.assert_allclose(A[:, :6], A_ref, atol=TOL * max(1.0, np.abs(A_ref).max()))

        # the wheel block against a central difference of the between factor's error
        def err(ww: np.ndarray, d_rl: np.ndarray = d_rl, v: gtsam.Values = v) -> np.ndarray:
            p = increment(ww[0] * (d_rl[0] + d_rl[1]) / 2, ww[0] * (d_rl[0] - d_rl[1]) / ww[1])
            g = gtsam.BetweenFactorPose2(_pose_key(0), _pose_key(1), gtsam.Pose2(*p), noise)
            return np.asarray(g.whitenedError(v))

        h = 1e-7
        num = np.stack([(err(w + h * e) - err(w - h * e)) / (2 * h) for e in np.eye(2)], axis=-1)
        np.testing.assert_allclose(A[:, 6:], num, rtol=1e-4, atol=1e-5 * np.abs(num).max())
