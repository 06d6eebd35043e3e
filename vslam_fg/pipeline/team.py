"""A team of recorded robots through one team smoother, in one global time order.

:func:`run_team` is the multi-robot form of the one loop (:mod:`vslam_fg.pipeline.loop`) for
recorded robots: every robot's odometry arcs and observations (split at its observation and
sighting times, :func:`~vslam_fg.pipeline.events.merge_events`) and the robot-to-robot
sightings go, in one time order, to a :class:`~vslam_fg.estimation.team.TeamEstimator`; each
robot's newest-pose estimate after each of its events goes to its
:class:`~vslam_fg.pipeline.recorders.OnlineRecorder` as a :class:`~vslam_fg.pipeline.loop.Tick`,
so the records, metrics and figures of a single-robot replay apply to every team member.

Ordering at one time: odometry arcs ending there first, then observations, then sightings
(both robots of a sighting have been moved to its time). Groundtruth is never read here;
with known starts the caller gives each robot its start pose (and says so in its output).

This module holds the recorded teams (:func:`run_team` and its inputs). The simulated teams
are in ``pipeline/team_sim.py`` (mapping and sharing), ``pipeline/team_targets.py`` (targets
named by one robot for another) and ``pipeline/team_processes.py`` (one process per robot);
their public names are re-exported here, so ``vslam_fg.pipeline.team`` stays the entry point.
"""

from __future__ import annotations

import dataclasses
import heapq
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vslam_fg.errors import ConfigError
from vslam_fg.estimation.base import (
    LandmarkEstimates,
    Observations,
    RangeBearingObservations,
)
from vslam_fg.estimation.team import (
    MemberSpec,
    SightingRecord,
    TeamEstimator,
    TeamParams,
)
from vslam_fg.io.mrclam import MrclamReport
from vslam_fg.models.odometry import OdometrySteps
from vslam_fg.multirobot.align import AlignParams, make_point_aligner
from vslam_fg.pipeline.events import Event, OdometryEvent, merge_events
from vslam_fg.pipeline.loop import Tick
from vslam_fg.pipeline.recorders import OnlineRecorder
from vslam_fg.pipeline.replay import RunRecord
from vslam_fg.pipeline.setup import (
    ReplayConfig,
    observations,
    odometry_steps,
    start_pose,
    truncate,
)
from vslam_fg.pipeline.team_processes import (
    free_tcp_ports,
    run_team_processes,
    team_node_main,
)
from vslam_fg.pipeline.team_sim import (
    MapSnapshots,
    RobotMapping,
    ShareResult,
    SimTeamParams,
    map_robot,
    max_window_rate_bps,
    refresh_maps,
    share_team,
    team_scenario,
)
from vslam_fg.pipeline.team_targets import (
    TargetParams,
    deliver_targets,
    name_targets,
    only_mapped_by,
    target_reached,
)
from vslam_fg.records import Dataset, RobotData, Trajectory

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

log = logging.getLogger(__name__)

Progress = Callable[[float], None]


@dataclass(frozen=True, kw_only=True)
class Sighting:
    """One robot's range-bearing measurement of another robot.

    Attributes:
        t_ns: time.
        observer: index of the robot that measured (in the team's robot list).
        target: index of the robot measured.
        range_m: range, metres.
        bearing_rad: bearing, counter-clockwise in the observer's frame, radians.
    """

    t_ns: int
    observer: int
    target: int
    range_m: float
    bearing_rad: float


@dataclass(frozen=True, kw_only=True)
class TeamInput:
    """One robot of a recorded team.

    Attributes:
        robot: its recorded streams (groundtruth only for scoring, never read here).
        steps: its odometry arcs.
        observations: its observation records, sorted by time.
        start_xyt: (3,) its known start in the common frame, or None (unknown start).
    """

    robot: RobotData
    steps: OdometrySteps
    observations: list[Observations]
    start_xyt: FloatArray | None


@dataclass(frozen=True, kw_only=True)
class TeamRunRecord:
    """What one team run produced.

    Attributes:
        records: per robot (in input order), its record as a single-robot replay gives it
            (``landmarks``: the team's estimates of the landmarks this robot observed).
        landmarks: every landmark of the team, one estimate each.
        sightings: every sighting given, with its final residual and decision.
        frames: robot name -> ``world_T_robotframe`` used (unknown starts: the alignment).
        admitted_t_ns: robot name -> data time at which it joined the team graph (-1: from
            the start).
        align_log: the accepted alignments.
        unaligned: robots never placed in the team frame.
        rebuilds: iSAM2 rebuilds after failed updates.
        calibrations: robot name -> its estimated sensor calibration, when the team
            estimates one: offsets (bearing rad, range m; ``TeamParams.calibrate_sensors``)
            or the range model (bearing rad, range scale, per rad^2;
            ``TeamParams.range_model``).
        step_times_s: solve times, seconds.
        wall_s: wall time of the run, seconds.
        duration_s: span of the data, seconds.
    """

    records: list[RunRecord]
    landmarks: LandmarkEstimates
    sightings: list[SightingRecord]
    frames: dict[str, FloatArray]
    admitted_t_ns: dict[str, int]
    align_log: list[dict[str, Any]]
    unaligned: list[str]
    rebuilds: int
    calibrations: dict[str, FloatArray]
    step_times_s: FloatArray
    wall_s: float
    duration_s: float


# --------------------------------------------------------------------------- inputs
def team_inputs(
    dataset: Dataset,
    names: Sequence[str],
    config: ReplayConfig,
    *,
    unknown_starts: bool = False,
    max_seconds: float | None = None,
) -> list[TeamInput]:
    """Prepare the robots of a recorded dataset for :func:`run_team`.

    Args:
        dataset: the recording.
        names: the robots, in team order (index 0 is ``names[0]``).
        config: the replay configuration (odometry noise; ``known_start``).
        unknown_starts: every robot's start is unknown (the first robot's frame becomes the
            team frame); else each starts at :func:`~vslam_fg.pipeline.setup.start_pose`
            (the first groundtruth pose with ``config.known_start``).
        max_seconds: keep only the first seconds of each robot.
    """
    missing = [n for n in names if n not in dataset.robots]
    if missing:
        raise ConfigError(f"no robot(s) {missing} in {dataset.name}")
    out = []
    for n in names:
        rd = dataset.robots[n]
        if max_seconds is not None:
            rd = truncate(rd, max_seconds)
        out.append(
            TeamInput(
                robot=rd,
                steps=odometry_steps(rd, config),
                observations=observations(rd),
                start_xyt=None if unknown_starts else start_pose(rd, config),
            )
        )
    return out


def mrclam_sightings(report: MrclamReport, names: Sequence[str]) -> list[Sighting]:
    """Return the MR.CLAM robot-to-robot sightings among ``names``, sorted by time.

    The reader keeps a robot's sightings of robot subject ``s`` as ``landmark_id = s``;
    robot subject ``s`` is ``robot<s>``. Sightings of robots outside ``names`` are dropped.
    """
    index = {n: i for i, n in enumerate(names)}
    out: list[Sighting] = []
    for obs_name in names:
        rep = report.robots.get(obs_name)
        if rep is None:
            continue
        rs = rep.robot_sightings
        for t, s, r, b in zip(
            rs.t_ns.tolist(),
            rs.landmark_id.tolist(),
            rs.range_m.tolist(),
            rs.bearing_rad.tolist(),
            strict=True,
        ):
            tgt = index.get(f"robot{int(s)}")
            if tgt is None or tgt == index[obs_name]:
                continue
            out.append(
                Sighting(
                    t_ns=int(t),
                    observer=index[obs_name],
                    target=tgt,
                    range_m=float(r),
                    bearing_rad=float(b),
                )
            )
    out.sort(key=lambda s: (s.t_ns, s.observer, s.target))
    return out


def within_spans(sightings: Sequence[Sighting], inputs: Sequence[TeamInput]) -> list[Sighting]:
    """Keep the sightings inside both robots' odometry spans (where both have a pose)."""
    spans = [
        (int(i.steps.t0_ns[0]), int(i.steps.t1_ns[-1])) if len(i.steps) else (0, -1) for i in inputs
    ]

    def inside(t: int, r: int) -> bool:
        return spans[r][0] < t <= spans[r][1]

    return [s for s in sightings if inside(s.t_ns, s.observer) and inside(s.t_ns, s.target)]


def wrong_sightings(
    sightings: Sequence[Sighting], fraction: float, n_robots: int, rng: np.random.Generator
) -> tuple[list[Sighting], NDArray[np.bool_]]:
    """Replace a share of the sightings by wrong ones: a misread robot id (an outlier test).

    Each chosen sighting keeps its time, observer, range and bearing but names another robot
    (drawn uniformly among the robots that are neither the observer nor the true target):
    the failure of a barcode reader, which the measurement itself cannot reveal.

    Args:
        sightings: the sightings.
        fraction: the share to corrupt, in [0, 1].
        n_robots: team size (at least 3 for a wrong robot to exist).
        rng: draws which sightings and which wrong robot.

    Returns:
        The sightings (same order) and the (N,) mask of the corrupted ones.
    """
    if not 0.0 <= fraction <= 1.0:
        raise ConfigError(f"the wrong-sighting fraction must be in [0, 1], got {fraction}")
    n = len(sightings)
    bad = np.zeros(n, dtype=bool)
    if n == 0 or fraction == 0.0:
        return list(sightings), bad
    if n_robots < 3:
        raise ConfigError("wrong sightings need at least 3 robots (a third robot to name)")
    pick = rng.choice(n, size=round(fraction * n), replace=False)
    bad[pick] = True
    out = []
    for i, s in enumerate(sightings):
        if bad[i]:
            others = [r for r in range(n_robots) if r not in (s.observer, s.target)]
            s = dataclasses.replace(s, target=int(others[int(rng.integers(len(others)))]))
        out.append(s)
    return out, bad


# --------------------------------------------------------------------------- the loop
_ODO, _OBS, _SIGHT = 0, 1, 2


def _robot_events(inp: TeamInput, marks: IntArray) -> Iterator[tuple[int, int, Event]]:
    """One robot's events keyed by (time, kind): arcs split at observations and ``marks``."""
    obs: list[Observations] = list(inp.observations)
    if marks.shape[0]:
        empty_i = np.zeros(0, np.int64)
        empty_f = np.zeros(0)
        obs += [
            RangeBearingObservations(
                t_ns=int(t), landmark_id=empty_i, range_m=empty_f, bearing_rad=empty_f
            )
            for t in np.unique(marks).tolist()
        ]
        obs.sort(key=lambda o: o.t_ns)
    for ev in merge_events(inp.steps, obs):
        if isinstance(ev, OdometryEvent):
            yield ev.t1_ns, _ODO, ev
        elif isinstance(ev, RangeBearingObservations) and ev.landmark_id.shape[0] == 0:
            continue  # a split mark only
        else:
            yield ev.t_ns, _OBS, ev


def team_events(
    inputs: Sequence[TeamInput], sightings: Sequence[Sighting]
) -> Iterator[tuple[int, Event | Sighting]]:
    """Yield ``(robot, event)`` (robot -1 for a sighting) in one global time order.

    At one time: arcs ending there, then observations, then sightings; ties between robots
    go by robot index.
    """
    marks: list[list[int]] = [[] for _ in inputs]
    for s in sightings:
        marks[s.observer].append(s.t_ns)
        marks[s.target].append(s.t_ns)

    def keyed(r: int) -> Iterator[tuple[int, int, int, int, Event | Sighting]]:
        for n, (t, kind, ev) in enumerate(_robot_events(inputs[r], np.asarray(marks[r], np.int64))):
            yield t, kind, r, n, ev

    def sight() -> Iterator[tuple[int, int, int, int, Event | Sighting]]:
        for n, s in enumerate(sorted(sightings, key=lambda s: s.t_ns)):
            yield s.t_ns, _SIGHT, -1, n, s

    streams = [keyed(r) for r in range(len(inputs))] + [sight()]
    for _, _, r, _, ev in heapq.merge(*streams, key=lambda x: (x[0], x[1], x[2], x[3])):
        yield r, ev


def run_team(
    inputs: Sequence[TeamInput],
    sightings: Sequence[Sighting],
    *,
    params: TeamParams | None = None,
    rng: np.random.Generator | None = None,
    align: AlignParams | None = None,
    progress: Progress | None = None,
) -> TeamRunRecord:
    """Run a recorded team through one team smoother (see the module docstring).

    Args:
        inputs: the robots (:func:`team_inputs`).
        sightings: robot-to-robot sightings (indices into ``inputs``); with
            ``params.use_sightings`` False they only help the unknown-start alignment.
        params: the team smoother's parameters.
        rng: the unknown-start alignment's RANSAC draws (needed for unknown starts).
        align: the alignment's thresholds (default: :func:`make_point_aligner`'s).
        progress: called with the fraction of events done.

    Returns:
        The records of every robot and of the team.
    """
    members = [
        MemberSpec(
            name=i.robot.name,
            camera=i.robot.calibration.camera,
            mount=i.robot.calibration.mount,
            start_xyt=i.start_xyt,
        )
        for i in inputs
    ]
    unknown = any(m.start_xyt is None for m in members)
    if unknown and rng is None:
        raise ConfigError("unknown starts need a random generator for the alignment")
    aligner = make_point_aligner(rng, align) if unknown and rng is not None else None
    team = TeamEstimator(members, params=params, aligner=aligner)
    sight = within_spans(sightings, inputs)
    if len(sight) < len(sightings):
        log.info("%d sightings outside the robots' data spans dropped", len(sightings) - len(sight))
    online = [OnlineRecorder() for _ in inputs]
    for r, rec in enumerate(online):
        rec.start(team.member(r), team.pose(r))
    walls: list[list[float]] = [[] for _ in inputs]
    n_total = sum(len(i.steps) + len(i.observations) for i in inputs) + len(sight)
    wall0 = time.perf_counter()
    k = 0
    for r, ev in team_events(inputs, sight):
        c0, w0 = time.process_time(), time.perf_counter()
        if isinstance(ev, Sighting):
            team.add_sighting(ev.t_ns, ev.observer, ev.target, ev.range_m, ev.bearing_rad)
            continue
        if isinstance(ev, OdometryEvent):
            team.add_odometry(r, ev.t0_ns, ev.t1_ns, ev.ds_m, ev.dtheta_rad, ev.cov)
        else:
            team.add_observations(r, ev)
        est = team.pose(r)
        wall = time.perf_counter() - w0
        walls[r].append(wall)
        online[r].record(
            Tick(
                index=k,
                events=(ev,),
                wall_s=(wall,),
                cpu_s=(time.process_time() - c0,),
                frontend_s=0.0,
                estimate=est,
                command=None,
                truth_xyt=None,
            )
        )
        k += 1
        if progress is not None and k % 5000 == 0:
            progress(min(1.0, k / max(1, n_total)))
    # every robot still waiting gets a last chance with everything it has seen
    for r in team.pending_robots:
        team.try_align(r)
    loop_s = time.perf_counter() - wall0
    team.refine()  # the final smoothing, before the landmarks and trajectories are read
    lms = team.landmarks()
    sight_recs = team.sightings()
    records = []
    for r, inp in enumerate(inputs):
        rec_online = online[r]
        if len(inp.steps):
            rec_online.set_first_time(int(inp.steps.t0_ns[0]))
        traj, cov = rec_online.trajectory()
        sm = team.smoothed_trajectory(r)
        mine = np.isin(lms.id, team.observed_landmark_ids(r))
        records.append(
            RunRecord(
                estimator="team_isam2",
                robot=inp.robot.name,
                online=traj,
                online_cov=cov,
                smoothed=None if sm is None else Trajectory(t_ns=sm[0], pose_xyt=sm[1]),
                landmarks=LandmarkEstimates(
                    id=lms.id[mine], xyz_m=lms.xyz_m[mine], cov=lms.cov[mine]
                ),
                obs_step_s=np.asarray(rec_online.obs_wall_s),
                odo_step_s=np.asarray(rec_online.odo_wall_s),
                wall_s=float(np.sum(walls[r])),
                duration_s=(
                    float((inp.steps.t1_ns[-1] - inp.steps.t0_ns[0]) * 1e-9)
                    if len(inp.steps)
                    else 0.0
                ),
            )
        )
    if progress is not None:
        progress(1.0)
    names = [i.robot.name for i in inputs]
    t_lo = min((int(i.steps.t0_ns[0]) for i in inputs if len(i.steps)), default=0)
    t_hi = max((int(i.steps.t1_ns[-1]) for i in inputs if len(i.steps)), default=0)
    return TeamRunRecord(
        records=records,
        landmarks=lms,
        sightings=sight_recs,
        frames={names[r]: f.copy() for r, f in team.frames.items()},
        admitted_t_ns={names[r]: t for r, t in team.admitted_t_ns.items()},
        align_log=team.align_log,
        unaligned=[names[r] for r in team.pending_robots],
        rebuilds=team.rebuilds,
        calibrations={names[r]: c for r, c in team.calibrations().items()},
        step_times_s=np.asarray(team.step_times_s),
        wall_s=loop_s,
        duration_s=(t_hi - t_lo) * 1e-9,
    )


__all__ = [
    "MapSnapshots",
    "Progress",
    "RobotMapping",
    "ShareResult",
    "Sighting",
    "SimTeamParams",
    "TargetParams",
    "TeamInput",
    "TeamRunRecord",
    "deliver_targets",
    "free_tcp_ports",
    "map_robot",
    "max_window_rate_bps",
    "mrclam_sightings",
    "name_targets",
    "only_mapped_by",
    "refresh_maps",
    "run_team",
    "run_team_processes",
    "share_team",
    "target_reached",
    "team_events",
    "team_inputs",
    "team_node_main",
    "team_scenario",
    "within_spans",
    "wrong_sightings",
]
