"""The team smoother: several robots in one graph, against each robot alone (synthetic).

A small planar world (range-bearing landmarks, robots on circles, noisy velocity odometry,
robot-to-robot sightings) fed through :func:`vslam_fg.pipeline.team.run_team`: the joint
graph beats each robot alone, wrong sightings are rejected by the robust loss, and an
unknown start is found from the shared landmarks.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from vslam_fg.estimation.base import RangeBearingObservations
from vslam_fg.estimation.graph import GraphParams
from vslam_fg.estimation.isam2 import Isam2Estimator, Isam2Params
from vslam_fg.estimation.team import MemberSpec, TeamEstimator, TeamParams
from vslam_fg.eval.metrics import ate
from vslam_fg.geometry.camera import CameraMount
from vslam_fg.geometry.se2 import compose, wrap_angle
from vslam_fg.models.odometry import OdometrySteps
from vslam_fg.models.unicycle import WheelParams
from vslam_fg.pipeline.replay import run_estimator
from vslam_fg.pipeline.team import Sighting, TeamInput, run_team, wrong_sightings
from vslam_fg.records import OdometryStream, RobotCalibration, RobotData, Trajectory

#: a robot's smoothed trajectory error, metres: joint graph against a robot alone
DT_S = 0.1
DURATION_S = 30.0
RANGE_STD = 0.05
BEARING_STD = 0.01
PARAMS = Isam2Params(
    graph=GraphParams(range_std_m=RANGE_STD, bearing_std_rad=BEARING_STD),
    final_iterations=10,
)


def _world(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(-6.0, 6.0, (40, 2))


def _robot(
    rng: np.random.Generator, name: str, centre: tuple[float, float], phase: float, lm: np.ndarray
) -> tuple[TeamInput, Trajectory]:
    """A robot driving a 3 m circle, odometry 10 % noisy, landmark sightings at 2 Hz."""
    n = round(DURATION_S / DT_S) + 1
    t = (np.arange(n) * DT_S * 1e9).astype(np.int64) + 10**9
    v, w = 0.3, 0.1
    th = phase + w * np.arange(n) * DT_S + math.pi / 2
    x = centre[0] + 3.0 * np.cos(th - math.pi / 2)
    y = centre[1] + 3.0 * np.sin(th - math.pi / 2)
    truth = np.stack([x, y, wrap_angle(th)], axis=1)
    ds = v * DT_S * (1 + 0.05 * rng.normal(size=n - 1))
    dth = w * DT_S + 0.02 * DT_S * rng.normal(size=n - 1)
    cov = np.zeros((n - 1, 2, 2))
    cov[:, 0, 0] = (0.1 * v * DT_S) ** 2
    cov[:, 1, 1] = (0.05 * DT_S) ** 2
    steps = OdometrySteps(t0_ns=t[:-1], t1_ns=t[1:], ds_m=ds, dtheta_rad=dth, cov=cov)
    obs = []
    for k in range(0, n, 5):
        d = lm - truth[k, :2]
        r = np.hypot(*d.T)
        b = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - truth[k, 2])
        vis = np.flatnonzero((r < 5.0) & (np.abs(b) < 0.8))
        if vis.shape[0] == 0:
            continue
        obs.append(
            RangeBearingObservations(
                t_ns=int(t[k]),
                landmark_id=vis.astype(np.int64) + 100,
                range_m=r[vis] + RANGE_STD * rng.normal(size=vis.shape[0]),
                bearing_rad=b[vis] + BEARING_STD * rng.normal(size=vis.shape[0]),
            )
        )
    gt = Trajectory(t_ns=t, pose_xyt=truth)
    rd = RobotData(
        name=name,
        calibration=RobotCalibration(
            camera=None,
            mount=CameraMount(),
            wheels=WheelParams(wheel_radius_m=0.03, axle_length_m=0.2),
        ),
        odometry=OdometryStream(t_ns=t, kind="velocity", values=np.zeros((n, 2))),
        groundtruth=gt,
    )
    return TeamInput(robot=rd, steps=steps, observations=obs, start_xyt=truth[0].copy()), gt


def _sightings(
    rng: np.random.Generator, truths: list[Trajectory], every: int = 10
) -> list[Sighting]:
    out = []
    n = truths[0].t_ns.shape[0]
    for k in range(3, n, every):
        for a, ta in enumerate(truths):
            for b, tb in enumerate(truths):
                if a == b:
                    continue
                d = tb.pose_xyt[k, :2] - ta.pose_xyt[k, :2]
                r = float(np.hypot(*d))
                brg = float(wrap_angle(math.atan2(d[1], d[0]) - ta.pose_xyt[k, 2]))
                if r < 6.0:
                    out.append(
                        Sighting(
                            t_ns=int(ta.t_ns[k]) + 5_000_000,
                            observer=a,
                            target=b,
                            range_m=r + RANGE_STD * float(rng.normal()),
                            bearing_rad=brg + BEARING_STD * float(rng.normal()),
                        )
                    )
    return out


@pytest.fixture(scope="module")
def team3() -> tuple[list[TeamInput], list[Trajectory], list[Sighting]]:
    rng = np.random.default_rng(7)
    lm = _world(rng)
    made = [
        _robot(rng, f"r{i}", c, ph, lm)
        for i, (c, ph) in enumerate([((-1.5, 0.0), 0.0), ((1.5, 0.0), 2.0), ((0.0, 1.5), 4.0)])
    ]
    inputs = [m[0] for m in made]
    truths = [m[1] for m in made]
    return inputs, truths, _sightings(rng, truths)


def _ate(rec_smoothed: Trajectory | None, gt: Trajectory) -> float:
    assert rec_smoothed is not None
    return ate(rec_smoothed, gt, align=True).rmse_m


def _single(inp: TeamInput) -> float:
    est = Isam2Estimator(camera=None, mount=CameraMount(), params=PARAMS, start_xyt=inp.start_xyt)
    rec = run_estimator(est, inp.robot.name, inp.steps, inp.observations)
    assert inp.robot.groundtruth is not None
    return _ate(rec.smoothed, inp.robot.groundtruth)


def test_a_team_of_one_is_the_single_robot_smoother(team3) -> None:  # type: ignore[no-untyped-def]
    inputs, truths, _ = team3
    res = run_team(inputs[:1], [], params=TeamParams(isam2=PARAMS))
    assert _ate(res.records[0].smoothed, truths[0]) == pytest.approx(_single(inputs[0]), abs=1e-9)


@pytest.fixture(scope="module")
def with_sightings(team3):  # type: ignore[no-untyped-def]
    inputs, _, sight = team3
    return run_team(inputs, sight, params=TeamParams(isam2=PARAMS))


def test_the_joint_graph_beats_every_robot_alone(team3, with_sightings) -> None:  # type: ignore[no-untyped-def]
    inputs, truths, _ = team3
    single = [_single(i) for i in inputs]
    joint = run_team(inputs, [], params=TeamParams(isam2=PARAMS))
    e_joint = [_ate(r.smoothed, g) for r, g in zip(joint.records, truths, strict=True)]
    e_sight = [_ate(r.smoothed, g) for r, g in zip(with_sightings.records, truths, strict=True)]
    assert np.mean(e_joint) < np.mean(single)
    assert np.mean(e_sight) < np.mean(e_joint)
    assert all(s.in_graph for s in with_sightings.sightings)
    assert joint.rebuilds == 0 and with_sightings.rebuilds == 0


def test_wrong_sightings_are_rejected_by_the_robust_loss(team3, with_sightings) -> None:  # type: ignore[no-untyped-def]
    inputs, truths, sight = team3
    bad_s, bad = wrong_sightings(sight, 0.2, 3, np.random.default_rng(3))
    res = run_team(inputs, bad_s, params=TeamParams(isam2=PARAMS))
    e_good = np.mean(
        [_ate(r.smoothed, g) for r, g in zip(with_sightings.records, truths, strict=True)]
    )
    e_bad = np.mean([_ate(r.smoothed, g) for r, g in zip(res.records, truths, strict=True)])
    assert e_bad <= 1.10 * e_good
    recs = {(s.t_ns, s.observer, s.target): s for s in res.sightings}
    flagged = np.array(
        [
            recs[(s.t_ns, s.observer, s.target)].rejected
            or recs[(s.t_ns, s.observer, s.target)].gated
            for s in bad_s
        ]
    )
    # most wrong sightings stand out (gated out on arrival, or rejected by the loss); the
    # others happen to fit the geometry (harmless)
    clean = np.mean([s.rejected or s.gated for s in with_sightings.sightings])
    assert flagged[bad].mean() >= 0.7
    assert flagged[~bad].mean() <= clean + 0.15
    # a Gaussian loss with no gate lets them in
    no_gate = replace(TeamParams().sightings, loss="none", gate_chi2=math.inf)
    gauss = TeamParams(isam2=PARAMS, sightings=no_gate)
    res_g = run_team(inputs, bad_s, params=gauss)
    e_gauss = np.mean([_ate(r.smoothed, g) for r, g in zip(res_g.records, truths, strict=True)])
    assert e_gauss > 1.5 * e_bad


def test_an_unknown_start_is_found_from_shared_landmarks(team3) -> None:  # type: ignore[no-untyped-def]
    inputs, truths, sight = team3
    unknown = [inputs[0], replace(inputs[1], start_xyt=None), replace(inputs[2], start_xyt=None)]
    res = run_team(unknown, sight, params=TeamParams(isam2=PARAMS), rng=np.random.default_rng(0))
    assert res.unaligned == []
    for i in (1, 2):
        # the robot's own frame starts at its true start pose: that is world_T_robotframe
        got = res.frames[f"r{i}"]
        want = truths[i].pose_xyt[0]
        assert np.hypot(*(got[:2] - want[:2])) < 0.1
        assert abs(float(wrap_angle(got[2] - want[2]))) < math.radians(2.0)
        assert _ate(res.records[i].smoothed, truths[i]) < 0.1
        # its smoothed trajectory is in the team frame: raw (unaligned) error is small too
        sm = res.records[i].smoothed
        assert sm is not None
        raw = ate(sm, truths[i], align=False).rmse_m
        assert raw < 0.15


def test_no_aligner_for_an_unknown_start_is_refused() -> None:
    from vslam_fg.errors import ConfigError

    m = [
        MemberSpec(name="a", camera=None, mount=CameraMount(), start_xyt=np.zeros(3)),
        MemberSpec(name="b", camera=None, mount=CameraMount(), start_xyt=None),
    ]
    with pytest.raises(ConfigError, match="aligner"):
        TeamEstimator(m)
    # every start unknown: the first robot's frame is the team's
    both = [replace(m[0], start_xyt=None), m[1]]
    team = TeamEstimator(both, aligner=lambda a, b: None)
    assert team.in_team(0) and not team.in_team(1)
    assert np.allclose(compose(team.frames[0], np.zeros(3)), 0.0)


def test_range_bearing_bias_jacobians_match_finite_differences() -> None:
    import gtsam
    from gtsam.utils.numerical_derivative import (
        numericalDerivative31,
        numericalDerivative32,
        numericalDerivative33,
    )

    from vslam_fg.estimation.team import range_bearing_bias_error

    pose = gtsam.Pose2(0.4, -0.3, 0.7)
    point = np.array([2.1, 1.4])
    bias = np.array([0.01, -0.03])

    def f(p: gtsam.Pose2, lm: np.ndarray, c: np.ndarray) -> np.ndarray:
        return range_bearing_bias_error(np.array([p.x(), p.y(), p.theta()]), lm, c, 0.3, 1.9)[0]

    _, hp, hl, hb = range_bearing_bias_error(
        np.array([pose.x(), pose.y(), pose.theta()]), point, bias, 0.3, 1.9
    )
    np.testing.assert_allclose(hp, numericalDerivative31(f, pose, point, bias), atol=1e-7)
    np.testing.assert_allclose(hl, numericalDerivative32(f, pose, point, bias), atol=1e-7)
    np.testing.assert_allclose(hb, numericalDerivative33(f, pose, point, bias), atol=1e-7)
    # with zero offsets it is gtsam's own bearing-range residual
    noise = gtsam.noiseModel.Unit.Create(2)
    native = gtsam.BearingRangeFactor2D(1, 2, gtsam.Rot2(0.3), 1.9, noise)
    v = gtsam.Values()
    v.insert(1, pose)
    v.insert(2, point)
    e0 = range_bearing_bias_error(
        np.array([pose.x(), pose.y(), pose.theta()]), point, np.zeros(2), 0.3, 1.9
    )[0]
    np.testing.assert_allclose(native.unwhitenedError(v), e0, atol=1e-12)


def test_sensor_offsets_are_found_in_the_team(team3) -> None:  # type: ignore[no-untyped-def]
    """One robot's ranges read 8 cm long and its bearings 1 deg left: the team finds both."""
    inputs, truths, _ = team3
    biased = [
        RangeBearingObservations(
            t_ns=o.t_ns,
            landmark_id=o.landmark_id,
            range_m=o.range_m + 0.08,
            bearing_rad=o.bearing_rad + math.radians(1.0),
        )
        for o in inputs[2].observations
    ]
    team = [inputs[0], inputs[1], replace(inputs[2], observations=biased)]
    plain = run_team(team, [], params=TeamParams(isam2=PARAMS))
    cal = run_team(team, [], params=TeamParams(isam2=PARAMS, calibrate_sensors=True))
    e_plain = _ate(plain.records[2].smoothed, truths[2])
    e_cal = _ate(cal.records[2].smoothed, truths[2])
    assert e_cal < e_plain
    assert cal.calibrations["r2"][1] == pytest.approx(0.08, abs=0.03)
    assert cal.calibrations["r2"][0] == pytest.approx(math.radians(1.0), abs=math.radians(0.4))


def test_sighting_gate_known_answers() -> None:
    """The gate's Mahalanobis distance: with exact poses it is the whitened residual; an
    uncertainty of the seen robot along the line of sight adds to the range variance only."""
    import gtsam

    from vslam_fg.estimation.team_geometry import sighting_gate_d2

    a = gtsam.Pose2(1.0, 2.0, 0.3)
    # robot c 4 m ahead of a, along a's heading, itself turned 90 deg
    c = gtsam.Pose2(1.0 + 4 * math.cos(0.3), 2.0 + 4 * math.sin(0.3), 0.3 + math.pi / 2)
    sb, sr = 0.02, 0.15
    r_cov = np.diag([sb**2, sr**2])
    zero = np.zeros((3, 3))
    d2 = sighting_gate_d2(a, c, zero, zero, 0.01, 4.3, r_cov)
    assert d2 == pytest.approx((0.01 / sb) ** 2 + (0.3 / sr) ** 2, rel=1e-6)
    # c's body y axis points back along the line of sight (it is turned 90 deg): a variance
    # v along it is a range variance v
    v = 0.04
    cov_c = np.diag([0.0, v, 0.0])
    d2 = sighting_gate_d2(a, c, zero, cov_c, 0.0, 4.3, r_cov)
    assert d2 == pytest.approx(0.3**2 / (sr**2 + v), rel=1e-5)
    # a's heading uncertainty is a bearing variance
    cov_a = np.diag([0.0, 0.0, 0.01**2])
    d2 = sighting_gate_d2(a, c, cov_a, zero, 0.05, 4.0, r_cov)
    assert d2 == pytest.approx(0.05**2 / (sb**2 + 0.01**2), rel=1e-5)


def test_range_model_jacobians_match_finite_differences() -> None:
    import gtsam
    from gtsam.utils.numerical_derivative import (
        numericalDerivative31,
        numericalDerivative32,
        numericalDerivative33,
    )

    from vslam_fg.estimation.team import range_model_error

    pose = gtsam.Pose2(0.4, -0.3, 0.7)
    point = np.array([2.1, 1.4])
    calib = np.array([0.01, -0.02, -0.45])

    def f(p: gtsam.Pose2, lm: np.ndarray, c: np.ndarray) -> np.ndarray:
        return range_model_error(np.array([p.x(), p.y(), p.theta()]), lm, c, 0.3, 1.9, 0.25)[0]

    _, hp, hl, hc = range_model_error(
        np.array([pose.x(), pose.y(), pose.theta()]), point, calib, 0.3, 1.9, 0.25
    )
    np.testing.assert_allclose(hp, numericalDerivative31(f, pose, point, calib), atol=1e-7)
    np.testing.assert_allclose(hl, numericalDerivative32(f, pose, point, calib), atol=1e-7)
    np.testing.assert_allclose(hc, numericalDerivative33(f, pose, point, calib), atol=1e-7)
    # with a zero calibration it is gtsam's own bearing-range residual
    noise = gtsam.noiseModel.Unit.Create(2)
    native = gtsam.BearingRangeFactor2D(1, 2, gtsam.Rot2(0.3), 1.9, noise)
    v = gtsam.Values()
    v.insert(1, pose)
    v.insert(2, point)
    e0 = range_model_error(
        np.array([pose.x(), pose.y(), pose.theta()]), point, np.zeros(3), 0.3, 1.9, 0.25
    )[0]
    np.testing.assert_allclose(native.unwhitenedError(v), e0, atol=1e-12)


#: the depth-like range of a camera: range * (1 - 0.5 (b^2 - b_ref^2)), b_ref = REF_BEARING
DEPTH_QUADRATIC = -0.5
REF_BEARING = 0.3
#: how close the team must find each robot's quadratic coefficient, per rad^2
QUADRATIC_TOL = 0.05
#: ... and its range scale offset (the truth is 0)
SCALE_TOL = 0.01
#: ... and a bearing offset of 1 deg, radians
BEARING_OFFSET_TOL = math.radians(0.3)


def test_a_bearing_dependent_range_error_is_found_in_the_team(team3) -> None:  # type: ignore[no-untyped-def]
    """Every robot's ranges read like a camera's depth (short off-axis), robot r1's bearings
    1 deg left: the team's range model finds the coefficient, the scale and the offset, and
    every robot's trajectory is better than in the team graph without the model."""
    from vslam_fg.estimation.team import RangeModelParams

    inputs, truths, _ = team3
    biased_inputs = []
    for i, inp in enumerate(inputs):
        off = math.radians(1.0) if i == 1 else 0.0
        obs = [
            RangeBearingObservations(
                t_ns=o.t_ns,
                landmark_id=o.landmark_id,
                range_m=o.range_m * (1 + DEPTH_QUADRATIC * (o.bearing_rad**2 - REF_BEARING**2)),
                bearing_rad=o.bearing_rad + off,
            )
            for o in inp.observations
        ]
        biased_inputs.append(replace(inp, observations=obs))
    plain = run_team(biased_inputs, [], params=TeamParams(isam2=PARAMS))
    model = RangeModelParams(enabled=True, ref_bearing_rad=REF_BEARING)
    fitted = run_team(biased_inputs, [], params=TeamParams(isam2=PARAMS, range_model=model))
    assert fitted.rebuilds == 0
    for i, name in enumerate(["r0", "r1", "r2"]):
        c = fitted.calibrations[name]
        assert c.shape == (3,)
        assert c[2] == pytest.approx(DEPTH_QUADRATIC, abs=QUADRATIC_TOL)
        assert c[1] == pytest.approx(0.0, abs=SCALE_TOL)
        # the prediction adds c0 to the true bearing: a reading 1 deg left is c0 = +1 deg
        want = math.radians(1.0) if i == 1 else 0.0
        assert c[0] == pytest.approx(want, abs=BEARING_OFFSET_TOL)
        e_plain = _ate(plain.records[i].smoothed, truths[i])
        e_fit = _ate(fitted.records[i].smoothed, truths[i])
        assert e_fit < e_plain


def test_the_range_model_and_the_offsets_exclude_each_other() -> None:
    from vslam_fg.errors import ConfigError
    from vslam_fg.estimation.team import RangeModelParams

    with pytest.raises(ConfigError, match="exclude each other"):
        TeamParams(calibrate_sensors=True, range_model=RangeModelParams(enabled=True))
    with pytest.raises(ConfigError, match="prior_std_scale"):
        RangeModelParams(prior_std_scale=0.0)
