"""Group laws of batched SE(2), checked on seeded random poses."""

from __future__ import annotations

import numpy as np
import pytest

from vslam_fg.geometry import se2

TOL = 1e-12


@pytest.fixture
def poses() -> np.ndarray:
    rng = np.random.default_rng(7)
    p = rng.uniform(-5, 5, size=(64, 3))
    p[:, 2] = rng.uniform(-np.pi, np.pi, size=64)
    return p


def _pose_close(a: np.ndarray, b: np.ndarray, tol: float = TOL) -> bool:
    d = np.asarray(a) - np.asarray(b)
    d[..., 2] = se2.wrap_angle(d[..., 2])
    return bool(np.all(np.abs(d) < tol))


def test_wrap_angle_range_and_identity() -> None:
    a = np.linspace(-20, 20, 1001)
    w = se2.wrap_angle(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    assert np.allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert np.allclose(np.cos(w), np.cos(a), atol=1e-12)


def test_inverse_composes_to_identity(poses: np.ndarray) -> None:
    ident = se2.compose(poses, se2.inverse(poses))
    assert _pose_close(ident, np.zeros_like(poses))
    ident2 = se2.compose(se2.inverse(poses), poses)
    assert _pose_close(ident2, np.zeros_like(poses))


def test_associativity(poses: np.ndarray) -> None:
    a, b, c = poses[:20], poses[20:40], poses[40:60]
    lhs = se2.compose(se2.compose(a, b), c)
    rhs = se2.compose(a, se2.compose(b, c))
    assert _pose_close(lhs, rhs, 1e-11)


def test_between_recovers_relative(poses: np.ndarray) -> None:
    a, b = poses[:32], poses[32:]
    rel = se2.between(a, b)
    assert _pose_close(se2.compose(a, rel), b, 1e-11)


def test_transform_points_matches_compose(poses: np.ndarray) -> None:
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(64, 2))
    as_pose = np.concatenate([pts, np.zeros((64, 1))], axis=1)
    via_compose = se2.compose(poses, as_pose)[:, :2]
    assert np.allclose(se2.transform_points(poses, pts), via_compose, atol=TOL)
    single = se2.transform_points(poses[0], pts)
    assert np.allclose(single, se2.compose(poses[0], as_pose)[:, :2], atol=TOL)


def test_adjoint_moves_perturbation(poses: np.ndarray) -> None:
    """a_T_b * Exp(xi) == Exp(Ad xi) * a_T_b to first order."""
    rng = np.random.default_rng(11)
    eps = 1e-6
    for p in poses[:10]:
        xi = rng.normal(size=3) * eps
        lhs = se2.compose(p, xi)  # Exp(xi) ~ xi for small xi
        rhs = se2.compose(se2.adjoint(p) @ xi, p)
        assert _pose_close(lhs, rhs, 1e-11)


def test_log_exp_round_trip_and_match_gtsam(poses: np.ndarray) -> None:
    gtsam = pytest.importorskip("gtsam")
    xi = se2.log(poses)
    assert _pose_close(se2.exp(xi), poses, 1e-10)
    for p, v in zip(poses[:10], xi[:10], strict=True):
        ref = gtsam.Pose2.Logmap(gtsam.Pose2(*p))
        assert np.allclose(v, ref, atol=1e-10)


def test_single_pose_path_gives_the_numbers_of_the_array_path() -> None:
    """compose / inverse / between on one (3,) pose take a float path: the same numbers."""
    rng = np.random.default_rng(11)
    a = np.c_[rng.normal(0, 5, (500, 2)), rng.uniform(-7, 7, 500)]
    b = np.c_[rng.normal(0, 5, (500, 2)), rng.uniform(-7, 7, 500)]
    many_c, many_i, many_b = se2.compose(a, b), se2.inverse(a), se2.between(a, b)
    for k in range(a.shape[0]):
        np.testing.assert_array_equal(se2.compose(a[k], b[k]), many_c[k])
        np.testing.assert_array_equal(se2.inverse(a[k]), many_i[k])
        np.testing.assert_array_equal(se2.between(a[k], b[k]), many_b[k])
