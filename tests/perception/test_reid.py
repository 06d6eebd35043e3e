"""Re-identification against a map, on rendered drives scored with the renderer's ids.

The map is built the cheap, honest way (:func:`vslam_fg.sim.render_map.map_from_views`): the
landmarks drawn along a mapping drive through the office's north-west room, at their world
positions plus 1 cm of seeded noise, each described by ORB in a rendered image. The revisit
drives the same stretch 8 cm to the left and 3 deg turned (a different path, fresh renders),
and the keypoints of each frame are fresh Shi-Tomasi corners with their ORB descriptors. The
renderer's landmark ids are the truth, used only to score.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest

from vslam_fg.errors import ConfigError
from vslam_fg.estimation.base import PoseEstimate
from vslam_fg.geometry import se2
from vslam_fg.perception.evaluate import ReIdScore
from vslam_fg.perception.reid import Association, ReIdentifier, ReIdParams, hamming_matrix
from vslam_fg.perception.tracker import Tracker
from vslam_fg.records import RobotData
from vslam_fg.sim.render import CameraFrames, camera_frames, render_frame
from vslam_fg.sim.render_map import (
    RevisitFrame,
    ViewMap,
    map_from_views,
    pose_error,
    revisit_frames,
    score_revisit,
)
from vslam_fg.sim.scenario import Scenario, load_scenario
from vslam_fg.sim.simulator import simulate

#: a keypoint is on a landmark within this distance of its projection (corners on the blurred
#: X-junctions are found up to 4 px off the centre)
TRUTH_PX = 5.0
#: the mapping drive and the revisit: the office tour from 16 s to 40 s (the corridor, the
#: turn into the north-west room's door, into the room and round its table)
SPAN_S = (16.0, 40.0)
#: the revisit's offset from the mapping drive, in the robot frame (x, y, theta)
REVISIT_OFFSET_XYT = (0.0, 0.08, math.radians(3.0))
#: the pose estimate given to the gated matching: the truth perturbed by a draw of this std
PRIOR_STD_XYT = (0.05, 0.05, math.radians(2.0))


@dataclass(frozen=True, kw_only=True)
class Room:
    """The simulated tour and the map of the room."""

    scenario: Scenario
    robot: RobotData
    map: ViewMap


def _frames(robot: RobotData, span_s: tuple[float, float], every: int) -> CameraFrames:
    assert robot.groundtruth is not None
    t = robot.groundtruth.t_ns[0] + np.arange(
        int(span_s[0] * 1e9), int(span_s[1] * 1e9), round(every * 1e9 / 15.0), dtype=np.int64
    )
    return camera_frames(robot, t)


@pytest.fixture(scope="module")
def room() -> Room:
    """The office tour to 41 s and the map of its mapping drive (views at 5 Hz)."""
    sc = dataclasses.replace(load_scenario("office"), max_duration_s=SPAN_S[1] + 1.0)
    rd = sc.robots[0]
    robot = simulate(sc).robots[rd.name]
    fr = _frames(robot, SPAN_S, 3)
    vm = map_from_views(
        sc.world,
        rd.camera,
        rd.mount,
        fr.pose_xyt,
        rng=np.random.default_rng(1),
        velocity_vw=fr.velocity_vw,
        max_incidence_deg=sc.features.max_incidence_deg,
    )
    return Room(scenario=sc, robot=robot, map=vm)


def _reid(room: Room, vm: ViewMap | None = None, params: ReIdParams | None = None) -> ReIdentifier:
    m = vm if vm is not None else room.map
    rd = room.scenario.robots[0]
    return ReIdentifier(
        landmark_id=m.landmark_id,
        xyz_m=m.xyz_m,
        cov=m.cov,
        descriptors=m.descriptors,
        camera=rd.camera,
        mount=rd.mount,
        params=params,
        rng=np.random.default_rng(0),
    )


def _revisit(room: Room, every: int) -> list[RevisitFrame]:
    """Render the revisit every ``every``-th camera frame, with fresh keypoints in each."""
    rd = room.scenario.robots[0]
    fr = _frames(room.robot, SPAN_S, every)
    return revisit_frames(
        room.scenario.world,
        rd.camera,
        rd.mount,
        se2.compose(fr.pose_xyt, np.array(REVISIT_OFFSET_XYT)),
        velocity_vw=fr.velocity_vw,
        max_incidence_deg=room.scenario.features.max_incidence_deg,
    )


@pytest.fixture(scope="module")
def revisit(room: Room) -> list[RevisitFrame]:
    """The revisit at 3.75 Hz (90 frames)."""
    return _revisit(room, 4)


def _score(
    room: Room,
    reid: ReIdentifier,
    frames: list[RevisitFrame],
    prior_std: tuple[float, float, float] | None,
    rng: np.random.Generator,
) -> tuple[ReIdScore, list[Association], np.ndarray]:
    return score_revisit(
        room.scenario.world,
        reid,
        frames,
        mapped_id=room.map.landmark_id,
        prior_std_xyt=prior_std,
        rng=rng,
        truth_px=TRUTH_PX,
    )


#: measured on the 90-frame revisit (seeded; see the test docstrings), with a margin
MIN_RATE_ACCEPTED = 0.84
MIN_RATE_DETECTED = 0.65
MIN_PRECISION = 0.99  # the target
MIN_FRAMES_ACCEPTED = 48
#: the accepted fixes' pose error (1 cm map noise): position, heading
MAX_FIX_ERROR_M = 0.05
MAX_FIX_ERROR_RAD = math.radians(2.0)


def test_params_are_checked() -> None:
    with pytest.raises(ConfigError, match="min_inliers"):
        ReIdParams(min_inliers=3)
    with pytest.raises(ConfigError, match="ratio"):
        ReIdParams(ratio=1.5)
    with pytest.raises(ConfigError, match="guided_max_bits"):
        ReIdParams(guided_max_bits=300)


def test_hamming_matrix_counts_bits() -> None:
    a = np.zeros((2, 32), np.uint8)
    b = np.zeros((3, 32), np.uint8)
    a[1, 0] = 0xFF
    b[2, :] = 0x01
    assert hamming_matrix(a, b).tolist() == [[0, 0, 32], [8, 8, 38]]


def test_revisit_with_a_prior_reidentifies_the_room(
    room: Room, revisit: list[RevisitFrame]
) -> None:
    """The gated matching on the revisit, the prior drawn from (5 cm, 5 cm, 2 deg).

    Measured (seeds 1, 2; 49 mapped landmarks; 90 frames): 53 frames accepted; of the mapped
    landmarks with a keypoint on them (within 5 px), 88.2 % re-identified in the accepted
    frames and 69.6 % over all frames (62.3 % of those drawn in view); precision 99.84 %
    (1 of 643 wrong). The frames not accepted see too few mapped landmarks with a keypoint
    for N = 8 inliers; most misses elsewhere are descriptors changed by the viewpoint (median
    77 bits from the map's). Every fix within 4.5 cm and 0.46 deg (median 1.75 cm).
    """
    s, _, errs = _score(room, _reid(room), revisit, PRIOR_STD_XYT, np.random.default_rng(2))
    assert s.frames_accepted >= MIN_FRAMES_ACCEPTED
    assert s.rate_accepted >= MIN_RATE_ACCEPTED
    assert s.rate_detected >= MIN_RATE_DETECTED
    assert s.precision >= MIN_PRECISION
    e = errs
    assert float(e[:, 0].max()) <= MAX_FIX_ERROR_M
    assert float(np.median(e[:, 0])) <= MAX_FIX_ERROR_M / 2
    assert float(e[:, 1].max()) <= MAX_FIX_ERROR_RAD


def test_guided_pass_reidentifies_more_and_stays_precise(
    room: Room, revisit: list[RevisitFrame]
) -> None:
    """``guided_max_bits = 80``: after each accepted fix, the unmatched landmarks are taken
    from the keypoints inside their ellipse projected from the fix.

    Measured on the revisit of the test above (same seeds): 45 guided matches in the 53
    accepted frames; the rate in the accepted frames rises from 88.2 % to 94.2 %, above the
    issue's 90 %, and the precision is 99.71 % (99.84 % without). Over seeds 0-4
    (experiments/frontend/reid.py, guided 80 bits): 92.6 % at 99.6 % precision.
    """
    base, _, _ = _score(room, _reid(room), revisit, PRIOR_STD_XYT, np.random.default_rng(2))
    guided = _reid(room, params=ReIdParams(guided_max_bits=80))
    s, assoc, errs = _score(room, guided, revisit, PRIOR_STD_XYT, np.random.default_rng(2))
    assert s.frames_accepted == base.frames_accepted  # the pass runs after acceptance only
    assert s.rate_accepted >= 0.90 > base.rate_accepted
    assert s.precision >= MIN_PRECISION
    assert sum(a.n_guided for a in assoc) > 0
    for a in assoc:  # keypoint rows stay increasing, one landmark per keypoint
        assert np.all(np.diff(a.keypoint_index) > 0)
        assert np.unique(a.landmark_id[a.inlier]).shape[0] == int(a.inlier.sum())
    assert float(errs[:, 0].max()) <= MAX_FIX_ERROR_M


def test_revisit_without_a_prior_relocalises(room: Room, revisit: list[RevisitFrame]) -> None:
    """The same revisit matched against every landmark (no pose given).

    Measured: 52 frames accepted; 86.9 % of the detected mapped landmarks re-identified in
    the accepted frames (67.9 % over all frames, 60.7 % of those in view); precision 100 %
    (626 associations); every fix within 4.0 cm and 0.44 deg of the truth.
    """
    s, assocs, errs = _score(room, _reid(room), revisit, None, np.random.default_rng(2))
    assert s.frames_accepted >= MIN_FRAMES_ACCEPTED - 1
    assert s.rate_accepted >= MIN_RATE_ACCEPTED
    assert s.rate_detected >= MIN_RATE_DETECTED
    assert s.precision >= MIN_PRECISION
    e = errs
    assert float(e[:, 0].max()) <= MAX_FIX_ERROR_M
    assert float(e[:, 1].max()) <= MAX_FIX_ERROR_RAD
    assert all(not a.with_prior and a.n_in_view == len(room.map.landmark_id) for a in assocs)


@pytest.mark.parametrize("which", ["positions", "descriptors"])
@pytest.mark.parametrize("with_prior", [True, False])
def test_a_wrong_map_is_refused(
    room: Room, revisit: list[RevisitFrame], which: str, with_prior: bool
) -> None:
    """A map whose landmarks are shuffled (positions, or appearances: another room's look)
    gives no accepted association in any of the 90 frames, with or without a prior."""
    vm = room.map
    perm = np.random.default_rng(5).permutation(vm.landmark_id.shape[0])
    wrong = (
        dataclasses.replace(vm, xyz_m=vm.xyz_m[perm])
        if which == "positions"
        else dataclasses.replace(vm, descriptors=vm.descriptors[perm])
    )
    prior = PRIOR_STD_XYT if with_prior else None
    s, assocs, _ = _score(room, _reid(room, wrong), revisit, prior, np.random.default_rng(2))
    assert s.accepted == 0 and s.frames_accepted == 0
    assert all(a.pose is None and a.n_accepted == 0 for a in assocs)
    # the refusals are counted where they happen
    assert sum(a.n_rejected_verification for a in assocs) == sum(a.n_matched for a in assocs)


#: the kidnapped start: when the robot wakes up (inside the room), and the issue's budget
KIDNAP_AT_S = 26.0
RELOCALISE_WITHIN_S = 2.0


def test_kidnapped_start_relocalises_within_two_seconds(room: Room) -> None:
    """No pose given: the tracker's tracks (15 Hz) matched against the whole map each frame.

    Measured: accepted in the first frame (0.0 s after waking), 2.8 cm and 0.28 deg off;
    every fix of the 2 s within 2.8 cm and 0.28 deg (tolerance 5 cm, 2 deg).
    """
    rd = room.scenario.robots[0]
    fr = _frames(room.robot, (KIDNAP_AT_S, KIDNAP_AT_S + RELOCALISE_WITHIN_S), 1)
    poses = se2.compose(fr.pose_xyt, np.array(REVISIT_OFFSET_XYT))
    tracker = Tracker(rd.camera, rd.mount, None, np.random.default_rng(0))
    reid = _reid(room)
    first: float | None = None
    errs = []
    for k in range(poses.shape[0]):
        f = render_frame(
            room.scenario.world,
            rd.camera,
            rd.mount,
            poses[k],
            velocity_vw=fr.velocity_vw[k],
            max_incidence_deg=room.scenario.features.max_incidence_deg,
        )
        arc = fr.arc[k]
        out = tracker.step(f.gray, int(fr.t_ns[k]), (float(arc[0]), float(arc[1])) if k else None)
        a = reid.match(out.observations.uv_px, out.descriptors, None)
        if a.pose is not None:
            first = (fr.t_ns[k] - fr.t_ns[0]) * 1e-9 if first is None else first
            errs.append(pose_error(a.pose, poses[k]))
    assert first is not None and first <= RELOCALISE_WITHIN_S
    e = np.array(errs)
    assert float(e[:, 0].max()) <= MAX_FIX_ERROR_M
    assert float(e[:, 1].max()) <= MAX_FIX_ERROR_RAD


def test_consistent_gates_associations_by_the_projected_covariance(
    room: Room, revisit: list[RevisitFrame]
) -> None:
    """The accepted pairs of a frame lie inside the 3-sigma gate of the truth (5 cm, 2 deg);
    the same pairs with the keypoints moved 60 px down (the heading std alone spreads the
    gate sideways by about 70 px), or an unknown landmark, do not."""
    reid = _reid(room)
    fr = revisit[10]
    a = reid.match(fr.uv_px, fr.descriptors, None)
    kp, lid = a.accepted_pairs()
    assert kp.size >= 8
    truth = PoseEstimate(t_ns=0, mean_xyt=fr.pose_xyt, cov=np.diag(np.square(PRIOR_STD_XYT)))
    assert reid.consistent(fr.uv_px[kp], lid, truth).all()
    moved = fr.uv_px[kp] + np.array([0.0, 60.0])
    assert not reid.consistent(moved, lid, truth).any()
    assert not reid.consistent(fr.uv_px[kp[:1]], np.array([10**9]), truth).any()
