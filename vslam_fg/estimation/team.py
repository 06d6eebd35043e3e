"""Several robots in one factor graph, solved by one iSAM2: the team smoother.

Each robot's keyframe poses get their own keys (``gtsam.LabeledSymbol(ord('x'), ord('a') +
robot, k)``, :class:`~vslam_fg.estimation.keys.KeyScheme` with ``robot=r``); the landmarks are
shared (plain ``L(j)`` / ``B(j)``, ``shared_landmarks=True``), so every robot's observation of
landmark ``j`` reaches the same variable. Each robot has its own
:class:`~vslam_fg.estimation.graph.GraphBuilder` (keyframe policy, odometry factors, gated
projection factors, range-bearing factors: the single-robot code), all writing to one
:class:`~vslam_fg.estimation.graph.LandmarkBook`. The caller feeds every robot's events in
one global time order; each step passes iSAM2 only the new factors and values of that step.

Robot-to-robot sightings (MR.CLAM: robot ``r`` measures range and bearing to robot ``s``'s
barcode) are ``BearingRangeFactorPose2(x_r(k), x_s(m), bearing, range)`` between the two
robots' poses at the sighting time (both get a keyframe there,
:meth:`GraphBuilder.keyframe_at` with ``force``), under a robust loss
(:class:`SightingParams`: Cauchy by default), so that a wrong sighting (a misread barcode)
is down-weighted instead of bending two trajectories. The caller must have fed both
robots' odometry up to the sighting time (split the arcs there).

Starts:

* **Known** (the paper's case): every robot maps in the common frame; its first keyframe
  carries a prior at its given start (``MemberSpec.start_xyt``).
* **Unknown** (``start_xyt=None``): the robot first maps alone, in its own frame, with a
  single-robot :class:`~vslam_fg.estimation.isam2.Isam2Estimator`, while its events are
  buffered. Every ``align_every_keyframes`` of its keyframes, the team builds point
  correspondences between its frame and the team's: landmarks both hold by id (MR.CLAM
  barcodes), and robot-to-robot sightings with a robot already in the team (the sighted
  robot's position in one frame against the sighting's end point in the other). An injected
  :data:`Aligner` (in practice the RANSAC SE(2) alignment of
  :mod:`vslam_fg.multirobot.align`, given by the pipeline: estimation does not import
  multirobot) returns ``world_T_robotframe`` or None. Once aligned, the robot is
  *admitted*: its buffered events are replayed into the team graph from the aligned start
  (a weak prior, ``unknown_prior_std_*``, keeps its chain determined; the shared landmarks and
  sightings fix it), and the sightings buffered meanwhile become factors. When no robot has a
  known start, the first robot's frame is the world. No groundtruth is read.

Sensor models: with ``range_model.enabled`` (:class:`RangeModelParams`) every robot's
range-bearing factors carry its own calibration variable (``c`` key: bearing offset, range
scale, range error growing with the bearing squared), estimated with the team; with
``calibrate_sensors``, a bearing and a range offset instead.

Robustness: as :class:`~vslam_fg.estimation.isam2.Isam2Estimator` (gated projection factors,
the team's bookkeeping graph and values, a rebuild when ``ISAM2.update`` raises, first with
and then without the step's landmark and sighting factors; counted in :attr:`rebuilds`).

The smoother is split by concept: ``estimation/team_types.py`` holds its parameters, inputs
and records, ``estimation/team_geometry.py`` the range-bearing factors with a sensor
calibration (offsets, or the range model) and the alignment's geometry. This module holds
:class:`TeamEstimator` and :class:`TeamMember` and re-exports the public names of the others,
so ``vslam_fg.estimation.team`` stays the entry point.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Sequence

import gtsam
import numpy as np

from vslam_fg.errors import ConfigError
from vslam_fg.estimation.base import (
    LandmarkEstimates,
    Observations,
    PixelObservations,
    PoseEstimate,
    RangeBearingObservations,
)
from vslam_fg.estimation.graph import (
    GraphBatch,
    GraphBuilder,
    LandmarkBook,
    pose2_from_xyt,
    xyt_from_pose2,
)
from vslam_fg.estimation.isam2 import (
    UPDATE_ERRORS,
    Isam2Estimator,
    Isam2Params,
    IsamEstimateView,
    landmarks_from_values,
    refine_to_optimum,
)
from vslam_fg.estimation.keys import KeyScheme
from vslam_fg.estimation.team_geometry import (
    interp_pose,
    range_bearing_bias_error,
    range_bearing_bias_factor,
    range_model_error,
    range_model_factor,
    sensor_calibration,
    sighting_end_point,
    sighting_gate_d2,
    sighting_residual,
)
from vslam_fg.estimation.team_types import (
    Aligner,
    BufferedOdometry,
    FloatArray,
    IntArray,
    MemberSpec,
    PendingRobot,
    RangeModelParams,
    Sighting,
    SightingMark,
    SightingParams,
    SightingRecord,
    TeamParams,
    sighting_counts,
)
from vslam_fg.geometry.se2 import compose
from vslam_fg.models.preintegration import Sym3, Xyt, sym3_from_matrix

log = logging.getLogger(__name__)

#: the keys of the shared landmarks (plain symbols whatever the robot)
_LANDMARK_KEYS = KeyScheme(robot=0, shared_landmarks=True)


class TeamEstimator:
    """One iSAM2 over several robots' graphs (see the module docstring).

    Attributes:
        members: the robots, by index.
        params: parameters.
        builders: the graph builder of every robot in the team graph (admitted robots).
        graph: bookkeeping graph of every committed factor of the team.
        values: initial guesses of every committed variable of the team.
        rebuilds: how many times iSAM2 was rebuilt after a failed update.
        step_times_s: wall time of each solve, seconds.
        frames: robot index -> its ``world_T_robotframe`` (identity for known starts, the
            alignment for admitted unknown-start robots; absent while not aligned).
        admitted_t_ns: robot index -> the data time at which it joined the team graph.
    """

    def __init__(
        self,
        members: Sequence[MemberSpec],
        *,
        params: TeamParams | None = None,
        aligner: Aligner | None = None,
    ) -> None:
        """Set up an empty team graph.

        Args:
            members: the robots (index = position; at most 26).
            params: parameters (defaults if None).
            aligner: the unknown-start alignment (needed when a start is unknown).

        Raises:
            ConfigError: no robots, too many, or an unknown start without an aligner.
        """
        if not members:
            raise ConfigError("a team needs at least one robot")
        if len(members) > 26:
            raise ConfigError(f"a team has at most 26 robots (key labels a-z), got {len(members)}")
        self.members = list(members)
        self.params = params if params is not None else TeamParams()
        self._aligner = aligner
        self._isam_params = self.params.isam2.to_gtsam()
        self._isam = gtsam.ISAM2(self._isam_params)
        self._view = IsamEstimateView(self._isam)
        self._full: gtsam.Values | None = None
        self._last_full = gtsam.Values()
        self._refined = False
        self.book = LandmarkBook()
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.builders: dict[int, GraphBuilder] = {}
        self._pending: dict[int, PendingRobot] = {}
        self._sightings: list[Sighting] = []
        self._cross = gtsam.NonlinearFactorGraph()  # this step's sighting factors
        self._cross_new: list[Sighting] = []
        self._core = gtsam.NonlinearFactorGraph()  # this step's calibration priors
        self._core_values = gtsam.Values()
        self._kf_cache: dict[int, tuple[int, Xyt, Sym3]] = {}
        self._sighting_noise = self.params.sightings.noise()
        sp = self.params.sightings
        self._sighting_cov = np.diag([sp.bearing_std_rad**2, sp.range_std_m**2])
        self.rebuilds = 0
        self.step_times_s: list[float] = []
        self.frames: dict[int, FloatArray] = {}
        self.admitted_t_ns: dict[int, int] = {}
        self.align_log: list[dict[str, object]] = []
        known = [i for i, m in enumerate(members) if m.start_xyt is not None]
        for i, m in enumerate(members):
            if m.start_xyt is not None:
                self._admit_known(i, np.asarray(m.start_xyt, np.float64).reshape(3))
            elif not known and i == 0:
                # no known start at all: the first robot's frame is the world
                self._admit_known(0, np.zeros(3))
            else:
                if aligner is None:
                    raise ConfigError(f"robot {m.name}: an unknown start needs an aligner")
                self._pending[i] = PendingRobot(
                    local=Isam2Estimator(
                        camera=m.camera,
                        mount=m.mount,
                        params=dataclasses.replace(self.params.isam2, final_iterations=0),
                        name=f"{m.name}-local",
                    )
                )

    # ------------------------------------------------------------------ set-up
    def _graph_params_for(self, known: bool) -> Isam2Params:
        if known:
            return self.params.isam2
        g = dataclasses.replace(
            self.params.isam2.graph,
            prior_std_xy_m=self.params.unknown_prior_std_xy_m,
            prior_std_theta_rad=self.params.unknown_prior_std_theta_rad,
        )
        return dataclasses.replace(self.params.isam2, graph=g)

    def _new_builder(self, robot: int, start_xyt: FloatArray, *, known: bool) -> GraphBuilder:
        m = self.members[robot]
        keys = KeyScheme(robot=robot, shared_landmarks=True)
        cal = sensor_calibration(self.params, keys.calibration())
        if cal is not None:
            self._core.add(cal.prior)
            self._core_values.insert(cal.key, cal.initial)
        return GraphBuilder(
            camera=m.camera,
            mount=m.mount,
            params=self._graph_params_for(known).graph,
            keys=keys,
            start_xyt=start_xyt,
            landmark_book=self.book,
            range_bearing_factor=None if cal is None else cal.factory,
        )

    def calibrations(self) -> dict[int, FloatArray]:
        """Return each robot's estimated sensor calibration, if the team estimates one.

        With ``calibrate_sensors``: (2,) bearing offset (rad) and range offset (m); with
        ``range_model.enabled``: (3,) bearing offset (rad), range scale offset and quadratic
        coefficient (per rad^2), :class:`RangeModelParams`.
        """
        p = self.params
        if not (p.calibrate_sensors or p.range_model.enabled) or self._isam.size() == 0:
            return {}
        values = self._estimate_values()
        out = {}
        for r, b in self.builders.items():
            k = b.keys.calibration()
            if values.exists(k):
                out[r] = np.asarray(values.atVector(k), np.float64).copy()
        return out

    def _admit_known(self, robot: int, start_xyt: FloatArray) -> None:
        self.builders[robot] = self._new_builder(robot, start_xyt, known=True)
        self.frames[robot] = np.zeros(3)
        self.admitted_t_ns[robot] = -1

    # ------------------------------------------------------------------ inputs
    def add_odometry(
        self, robot: int, t0_ns: int, t1_ns: int, ds_m: float, dtheta_rad: float, cov: FloatArray
    ) -> None:
        """Preintegrate one body-frame arc of robot ``robot`` (2x2 covariance of (ds, dtheta))."""
        pend = self._pending.get(robot)
        if pend is not None:
            pend.local.add_odometry(t0_ns, t1_ns, ds_m, dtheta_rad, cov)
            pend.events.append(
                BufferedOdometry(
                    t0_ns=t0_ns, t1_ns=t1_ns, ds_m=ds_m, dtheta_rad=dtheta_rad, cov=cov
                )
            )
            return
        self.builders[robot].add_odometry(t0_ns, t1_ns, ds_m, dtheta_rad, cov)
        self._flush()

    def add_observations(self, robot: int, obs: Observations) -> None:
        """Add robot ``robot``'s observations at ``obs.t_ns`` (its newest odometry time)."""
        pend = self._pending.get(robot)
        if pend is not None:
            pend.local.add_observations(obs)
            pend.events.append(obs)
            self._maybe_align(robot)
            return
        self._observe(self.builders[robot], obs)
        self._flush()

    def add_sighting(
        self, t_ns: int, observer: int, target: int, range_m: float, bearing_rad: float
    ) -> None:
        """Add one robot-to-robot sighting at ``t_ns`` (both robots' odometry fed up to it).

        The two robots get a keyframe at ``t_ns``; the factor enters now when both are in
        the team graph, else when the second one is admitted (until then the sighting only
        helps the alignment).
        """
        if observer == target or not (
            0 <= observer < len(self.members) and 0 <= target < len(self.members)
        ):
            log.debug("dropping a sighting of robot %d by robot %d", target, observer)
            return
        r, b = float(range_m), float(bearing_rad)
        if not (
            math.isfinite(r) and math.isfinite(b) and 0 < r <= self.params.sightings.max_range_m
        ):
            return
        s = Sighting(t_ns=int(t_ns), observer=observer, target=target, range_m=r, bearing_rad=b)
        self._sightings.append(s)
        for robot in (observer, target):
            pend = self._pending.get(robot)
            if pend is not None:
                pend.events.append(SightingMark(t_ns=int(t_ns)))
            else:
                self.builders[robot].keyframe_at(int(t_ns), self._view, force=True)
        if self.params.use_sightings and observer in self.builders and target in self.builders:
            self._flush()  # both keyframes at t_ns get an estimate and a marginal to gate on
            self._add_gated(s)
        self._flush()
        for robot in (observer, target):
            if robot in self._pending:
                self._maybe_align(robot)

    def _observe(self, builder: GraphBuilder, obs: Observations) -> None:
        if isinstance(obs, PixelObservations):
            builder.add_pixels(obs.t_ns, obs.track_id, obs.uv_px, self._view)
        elif isinstance(obs, RangeBearingObservations):
            builder.add_range_bearing(
                obs.t_ns, obs.landmark_id, obs.range_m, obs.bearing_rad, self._view
            )
        else:  # pragma: no cover - guarded by the type
            raise TypeError(f"unknown observation type {type(obs).__name__}")

    def _add_gated(self, s: Sighting) -> bool:
        """Add the sighting's factor unless its innovation fails the gate (``gate_chi2``)."""
        gate = self.params.sightings.gate_chi2
        if math.isfinite(gate):
            bo, bt = self.builders[s.observer], self.builders[s.target]
            ko, kt = bo.keyframe_index(s.t_ns), bt.keyframe_index(s.t_ns)
            keys = [] if ko is None or kt is None else [bo.keys.pose(ko), bt.keys.pose(kt)]
            if keys and all(self._isam.valueExists(k) for k in keys):
                d2 = sighting_gate_d2(
                    self._isam.calculateEstimatePose2(keys[0]),
                    self._isam.calculateEstimatePose2(keys[1]),
                    np.asarray(self._isam.marginalCovariance(keys[0])),
                    np.asarray(self._isam.marginalCovariance(keys[1])),
                    s.bearing_rad,
                    s.range_m,
                    self._sighting_cov,
                )
                if d2 > gate:
                    s.gated = True
                    log.debug("sighting at %d of robot %d gated out: d2 %.1f", s.t_ns, s.target, d2)
                    return False
        return self._add_sighting_factor(s)

    def _add_sighting_factor(self, s: Sighting) -> bool:
        bo, bt = self.builders[s.observer], self.builders[s.target]
        ko, kt = bo.keyframe_index(s.t_ns), bt.keyframe_index(s.t_ns)
        if ko is None or kt is None:
            log.debug("sighting at %d: no keyframe of both robots there", s.t_ns)
            return False
        self._cross.add(
            gtsam.BearingRangeFactorPose2(
                bo.keys.pose(ko),
                bt.keys.pose(kt),
                gtsam.Rot2(s.bearing_rad),
                s.range_m,
                self._sighting_noise,
            )
        )
        self._cross_new.append(s)
        return True

    # ------------------------------------------------------------------ unknown starts
    def _maybe_align(self, robot: int) -> None:
        pend = self._pending[robot]
        n_kf = pend.local.builder.num_keyframes
        if n_kf - pend.kf_at_last_try < self.params.align_every_keyframes:
            return
        pend.kf_at_last_try = n_kf
        self.try_align(robot)

    def correspondences(self, robot: int) -> tuple[FloatArray, FloatArray, list[str]]:
        """Return the point correspondences between a pending robot's frame and the team's.

        Landmarks both hold by id, and sightings between it and a robot already in the team
        graph (the sighted robot's position against the sighting's end point).

        Returns:
            team_xy (M, 2), robot_xy (M, 2) and M labels (``landmark <id>`` or
            ``sighting <t_ns>``).
        """
        pend = self._pending[robot]
        local = pend.local
        team_xy: list[FloatArray] = []
        own_xy: list[FloatArray] = []
        labels: list[str] = []
        if self.builders and self._isam.size() > 0:
            lm_team = self._team_landmarks_xy()
            lm_own = local.landmarks()
            for j, p in zip(lm_own.id.tolist(), lm_own.xyz_m, strict=True):
                q = lm_team.get(int(j))
                if q is not None:
                    team_xy.append(q)
                    own_xy.append(np.asarray(p[:2], np.float64))
                    labels.append(f"landmark {j}")
        traj = local.smoothed_trajectory() if local.builder.num_keyframes else None
        if traj is not None:
            t_kf, poses = traj
            for s in self._sightings:
                if s.observer == robot and s.target in self.builders:
                    other = self._team_pose_at(s.target, s.t_ns)
                    if other is None:
                        continue
                    team_xy.append(other[:2].copy())
                    own_xy.append(
                        sighting_end_point(
                            interp_pose(t_kf, poses, s.t_ns), s.range_m, s.bearing_rad
                        )
                    )
                    labels.append(f"sighting {s.t_ns}")
                elif s.target == robot and s.observer in self.builders:
                    other = self._team_pose_at(s.observer, s.t_ns)
                    if other is None:
                        continue
                    team_xy.append(sighting_end_point(other, s.range_m, s.bearing_rad))
                    own_xy.append(interp_pose(t_kf, poses, s.t_ns)[:2].copy())
                    labels.append(f"sighting {s.t_ns}")
        if not team_xy:
            return np.zeros((0, 2)), np.zeros((0, 2)), []
        return np.stack(team_xy), np.stack(own_xy), labels

    def try_align(self, robot: int) -> bool:
        """Try to place a pending robot now; admit it into the team graph on success."""
        if robot not in self._pending or self._aligner is None:
            return False
        pend = self._pending[robot]
        pend.tries += 1
        team_xy, own_xy, labels = self.correspondences(robot)
        if team_xy.shape[0] < self.params.min_align_points:
            return False
        out = self._aligner(team_xy, own_xy)
        if out is None:
            return False
        w_T_r, inliers = out
        w_T_r = np.asarray(w_T_r, np.float64).reshape(3)
        n_lm = sum(
            1 for lab, ok in zip(labels, inliers.tolist(), strict=True) if ok and lab[0] == "l"
        )
        self.align_log.append(
            {
                "robot": robot,
                "name": self.members[robot].name,
                "t_ns": int(pend.local.builder.newest_t_ns or 0),
                "world_T_robotframe": w_T_r.tolist(),
                "correspondences": int(team_xy.shape[0]),
                "inliers": int(np.count_nonzero(inliers)),
                "landmark_inliers": int(n_lm),
                "sighting_inliers": int(np.count_nonzero(inliers)) - int(n_lm),
                "tries": pend.tries,
            }
        )
        log.info(
            "robot %s aligned after %d tries: %d of %d correspondences agree",
            self.members[robot].name,
            pend.tries,
            int(np.count_nonzero(inliers)),
            team_xy.shape[0],
        )
        self._admit(robot, w_T_r)
        return True

    def _admit(self, robot: int, w_T_r: FloatArray) -> None:
        """Replay a pending robot's buffered events into the team graph from its aligned start."""
        pend = self._pending.pop(robot)
        local = pend.local
        est = local.estimate()
        lb = local.builder
        k0 = lb.keys.pose(0)
        start = compose(w_T_r, xyt_from_pose2(est.atPose2(k0))) if est.exists(k0) else w_T_r
        b = self._new_builder(robot, start, known=False)
        self.builders[robot] = b
        self.frames[robot] = w_T_r.copy()
        self.admitted_t_ns[robot] = int(lb.newest_t_ns or 0)
        # initial guesses: the local smoothed keyframes moved into the team frame
        traj = local.smoothed_trajectory()
        guide = None if traj is None else (traj[0], compose(w_T_r, traj[1]))
        # the first solve waits until the robot's chain is held by >= 2 landmarks the team
        # already has: a chain on its weak prior alone is too ill-conditioned to solve
        team_lm = set(self.book.points2) | set(self.book.points3)
        anchored = False
        for ev in pend.events:
            n_before = b.num_keyframes
            if isinstance(ev, BufferedOdometry):
                b.add_odometry(ev.t0_ns, ev.t1_ns, ev.ds_m, ev.dtheta_rad, ev.cov)
            elif isinstance(ev, SightingMark):
                b.keyframe_at(ev.t_ns, self._view, force=True)
            else:
                self._observe(b, ev)
            self._guide(b, guide, n_before)
            if not anchored:
                batch = b.pending()
                seen = set() if batch is None else {v[1] for v in batch.views2 + batch.views3}
                anchored = len(seen & team_lm) >= 2
            if anchored:
                self._flush()
        if self.params.use_sightings:
            self._flush()
            for s in self._sightings:
                if (
                    s.factor_index < 0
                    and robot in (s.observer, s.target)
                    and s.observer in self.builders
                    and s.target in self.builders
                ):
                    self._add_gated(s)
        self._flush()

    def _guide(
        self, b: GraphBuilder, guide: tuple[IntArray, FloatArray] | None, n_before: int
    ) -> None:
        """Replace the dead-reckoned guess of a just-created keyframe by the guide's pose."""
        if guide is None or b.num_keyframes == n_before:
            return
        batch = b.pending()
        if batch is None:
            return
        k = b.num_keyframes - 1
        key = b.keys.pose(k)
        if k == 0 or not batch.core_values.exists(key):
            return
        pose = interp_pose(guide[0], guide[1], b.keyframe_t_ns[k])
        batch.core_values.update(key, pose2_from_xyt(pose))

    # ------------------------------------------------------------------ queries
    @property
    def pending_robots(self) -> list[int]:
        """Robots of unknown start not yet placed in the team graph."""
        return sorted(self._pending)

    def in_team(self, robot: int) -> bool:
        """Tell whether a robot is in the team graph."""
        return robot in self.builders

    def pose(self, robot: int) -> PoseEstimate:
        """Return robot ``robot``'s newest pose and body-frame covariance.

        In the team frame once the robot is in the team graph; before its alignment, the
        pending robot's own-frame estimate.
        """
        pend = self._pending.get(robot)
        if pend is not None:
            return pend.local.pose()
        b = self.builders[robot]
        key = b.newest_key()
        t_ns = b.newest_t_ns if b.newest_t_ns is not None else 0
        cached = self._kf_cache.get(robot)
        if cached is None or cached[0] != key:
            if key is None or not self._isam.valueExists(key):
                return PoseEstimate(
                    t_ns=t_ns, mean_xyt=b.dead_reckoning_xyt, cov=b.dead_reckoning_cov
                )
            pose = self._view.atPose2(key)
            cov = sym3_from_matrix(self._isam.marginalCovariance(key))
            cached = (key, (pose.x(), pose.y(), pose.theta()), cov)
            self._kf_cache[robot] = cached
        mean, cov_newest = b.predict_newest_floats(cached[1], cached[2])
        return PoseEstimate(t_ns=t_ns, mean_xyt=mean, cov=cov_newest)

    def landmarks(self, with_cov: bool = False) -> LandmarkEstimates:
        """Return the team's landmarks (every robot's, one estimate each), in the team frame."""
        if not self.builders:
            return LandmarkEstimates.empty()
        b = next(iter(self.builders.values()))  # the book and keys are shared
        return landmarks_from_values(
            b,
            self._estimate_values(),
            (lambda key: np.asarray(self._isam.marginalCovariance(key))) if with_cov else None,
        )

    def observed_landmark_ids(self, robot: int) -> IntArray:
        """Return the ids of the landmarks robot ``robot`` observed (in the team graph)."""
        if robot in self.builders:
            return self.builders[robot].observed_landmark_ids()
        return self._pending[robot].local.builder.observed_landmark_ids()

    def smoothed_trajectory(self, robot: int) -> tuple[IntArray, FloatArray] | None:
        """Return (t_ns (N,), pose_xyt (N, 3)) of a robot's keyframes, after :meth:`refine`.

        A robot never aligned gives its own-frame trajectory.
        """
        pend = self._pending.get(robot)
        if pend is not None:
            return pend.local.smoothed_trajectory()
        self.refine()
        b = self.builders[robot]
        values = self._estimate_values()
        keys = [b.keys.pose(k) for k in range(b.num_keyframes)]
        present = [k for k, key in enumerate(keys) if values.exists(key)]
        if not present:
            return None
        t = np.array([b.keyframe_t_ns[k] for k in present], dtype=np.int64)
        poses = np.stack([xyt_from_pose2(values.atPose2(keys[k])) for k in present])
        return t, poses

    def sightings(self) -> list[SightingRecord]:
        """Return every sighting with its final residual and whether the loss rejected it.

        Runs :meth:`refine` first; call it at the end of a run.
        """
        self.refine()
        values = self._estimate_values()
        gauss = self.params.sightings
        out = []
        for s in self._sightings:
            chi2 = float("nan")
            if s.factor_index >= 0:
                chi2 = self._sighting_chi2(s, values, gauss)
            out.append(
                SightingRecord(
                    t_ns=s.t_ns,
                    observer=s.observer,
                    target=s.target,
                    range_m=s.range_m,
                    bearing_rad=s.bearing_rad,
                    in_graph=s.factor_index >= 0,
                    chi2=chi2,
                    rejected=bool(s.factor_index >= 0 and chi2 > gauss.outlier_chi2),
                    gated=s.gated,
                )
            )
        return out

    def _sighting_chi2(self, s: Sighting, values: gtsam.Values, p: SightingParams) -> float:
        bo, bt = self.builders[s.observer], self.builders[s.target]
        ko, kt = bo.keyframe_index(s.t_ns), bt.keyframe_index(s.t_ns)
        if ko is None or kt is None:
            return float("nan")
        a = xyt_from_pose2(values.atPose2(bo.keys.pose(ko)))
        c = xyt_from_pose2(values.atPose2(bt.keys.pose(kt)))
        e = sighting_residual(a, c, s.bearing_rad, s.range_m)
        e_b, e_r = e[0] / p.bearing_std_rad, e[1] / p.range_std_m
        return float(e_b * e_b + e_r * e_r)

    def estimate(self) -> gtsam.Values:
        """Return the current estimate of every team variable (a copy)."""
        return gtsam.Values(self._estimate_values())

    def member(self, robot: int) -> TeamMember:
        """Return robot ``robot``'s view of the team as a single-robot Estimator."""
        return TeamMember(self, robot)

    def _team_landmarks_xy(self) -> dict[int, FloatArray]:
        out: dict[int, FloatArray] = {}
        for j in sorted(self.book.points2):
            key = _LANDMARK_KEYS.point2(j)
            if self._view.exists(key):
                out[j] = np.asarray(self._isam.calculateEstimatePoint2(key), np.float64)
        for j in sorted(self.book.points3):
            key = _LANDMARK_KEYS.point3(j)
            if self._view.exists(key):
                out.setdefault(j, self._view.atPoint3(key)[:2].copy())
        return out

    def _team_pose_at(self, robot: int, t_ns: int) -> FloatArray | None:
        b = self.builders[robot]
        k = b.keyframe_index(t_ns)
        if k is None:
            return None
        key = b.keys.pose(k)
        if not self._view.exists(key):
            return None
        return xyt_from_pose2(self._view.atPose2(key))

    # ------------------------------------------------------------------ solving
    def refine(self, iterations: int | None = None) -> int:
        """Iterate to the optimum of the team graph (no new factors); see ``Isam2Estimator``."""
        cap = self.params.isam2.final_iterations if iterations is None else int(iterations)
        if self._refined or cap <= 0 or self._isam.size() == 0:
            return 0

        def install(isam: gtsam.ISAM2) -> None:
            self._isam = isam
            self._invalidate()

        done = refine_to_optimum(
            self._isam_params,
            self.graph,
            current=self._estimate_values,
            keyframes=self._keyframe_array,
            install=install,
            iterations=cap,
            tolerance=self.params.isam2.final_tolerance,
            label="team",
        )
        self._refined = True
        return done

    def _keyframe_array(self, values: gtsam.Values) -> FloatArray:
        rows = []
        for b in self.builders.values():
            for k in range(b.num_keyframes):
                key = b.keys.pose(k)
                if values.exists(key):
                    rows.append(xyt_from_pose2(values.atPose2(key)))
        return np.array(rows).reshape(-1, 3)

    def _flush(self) -> None:
        batches = [(b, bt) for b in self.builders.values() if (bt := b.pending()) is not None]
        if not batches and self._cross.size() == 0 and self._core.size() == 0:
            return
        t0 = time.perf_counter()
        self._solve(batches)
        self.step_times_s.append(time.perf_counter() - t0)
        for b, _ in batches:
            if b.num_keyframes % 50 == 0:
                b.purge_tracks(self.params.isam2.track_purge_keyframes)

    def _merged(
        self, batches: list[tuple[GraphBuilder, GraphBatch]], *, with_extra: bool
    ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        graph.push_back(self._core)
        values.insert(self._core_values)
        for _, bt in batches:
            g, v = bt.merged(with_extra=with_extra)
            graph.push_back(g)
            values.insert(v)
        if with_extra:
            graph.push_back(self._cross)
        return graph, values

    def _commit(self, batches: list[tuple[GraphBuilder, GraphBatch]], *, drop_extra: bool) -> None:
        graph, values = self._merged(batches, with_extra=not drop_extra)
        base = self.graph.size()
        n_core = self._core.size() + sum(bt.core.size() for _, bt in batches)
        n_extra = 0 if drop_extra else sum(bt.extra.size() for _, bt in batches)
        self.graph.push_back(graph)
        self.values.insert(values)
        for b, bt in batches:
            b.commit(bt, drop_extra=drop_extra)
        if not drop_extra:
            for i, s in enumerate(self._cross_new):
                s.factor_index = base + n_core + n_extra + i
        elif self._cross_new:
            log.warning("dropped %d sighting factors of a failed update", len(self._cross_new))
        self._cross = gtsam.NonlinearFactorGraph()
        self._cross_new = []
        self._core = gtsam.NonlinearFactorGraph()
        self._core_values = gtsam.Values()

    def _solve(self, batches: list[tuple[GraphBuilder, GraphBatch]]) -> None:
        graph, values = self._merged(batches, with_extra=True)
        try:
            self._isam.update(graph, values)
            self._commit(batches, drop_extra=False)
        except UPDATE_ERRORS as err:
            self.rebuilds += 1
            log.warning(
                "team iSAM2 update failed (%s: %s); rebuilding from the bookkeeping graph",
                type(err).__name__,
                err,
            )
            try:
                self._rebuild(batches, with_extra=True)
                self._commit(batches, drop_extra=False)
            except UPDATE_ERRORS as err2:
                log.warning(
                    "rebuild with the new landmark and sighting factors failed too (%s: %s); "
                    "dropping them",
                    type(err2).__name__,
                    err2,
                )
                try:
                    self._rebuild(batches, with_extra=False)
                    self._commit(batches, drop_extra=True)
                except UPDATE_ERRORS as err3:
                    # the step's own chain cannot be solved yet (e.g. on a weak prior alone):
                    # go back to the committed graph and keep the step pending for the next
                    log.warning(
                        "the step cannot be solved alone (%s); deferring it to the next step",
                        type(err3).__name__,
                    )
                    self._rebuild([], with_extra=False)
        self._invalidate()
        self._refined = False

    def _rebuild(self, batches: list[tuple[GraphBuilder, GraphBatch]], *, with_extra: bool) -> None:
        new_graph, new_values = self._merged(batches, with_extra=with_extra)
        graph = gtsam.NonlinearFactorGraph()
        graph.push_back(self.graph)
        graph.push_back(new_graph)
        values = gtsam.Values(self.values)
        try:
            last = self._isam.calculateEstimate()
        except UPDATE_ERRORS:
            last = self._last_full
        last = gtsam.Values(last)
        for key in last.keys():
            if not values.exists(key):
                last.erase(key)
        values.update(last)
        values.insert(new_values)
        isam = gtsam.ISAM2(self._isam_params)
        isam.update(graph, values)
        self._isam = isam

    def _invalidate(self) -> None:
        self._view = IsamEstimateView(self._isam)
        self._full = None
        self._kf_cache = {}

    def _estimate_values(self) -> gtsam.Values:
        if self._full is None:
            self._full = self._isam.calculateBestEstimate()
            self._last_full = self._full
        return self._full


class TeamMember:
    """One robot's side of a :class:`TeamEstimator`, as a single-robot Estimator.

    Odometry and observations go to the team under this robot's index; the pose, the
    landmarks and the smoothed trajectory are the team's (so a recorder or a controller
    written for one robot works on a team member).
    """

    def __init__(self, team: TeamEstimator, robot: int) -> None:
        self.team = team
        self.robot = int(robot)
        self.name = f"team:{team.members[robot].name}"

    def add_odometry(
        self, t0_ns: int, t1_ns: int, ds_m: float, dtheta_rad: float, cov: FloatArray
    ) -> None:
        """Advance this robot's newest pose by one arc."""
        self.team.add_odometry(self.robot, t0_ns, t1_ns, ds_m, dtheta_rad, cov)

    def add_observations(self, obs: Observations) -> None:
        """Add this robot's observations."""
        self.team.add_observations(self.robot, obs)

    def pose(self) -> PoseEstimate:
        """Return this robot's newest pose."""
        return self.team.pose(self.robot)

    def landmarks(self) -> LandmarkEstimates:
        """Return the team's landmarks."""
        return self.team.landmarks()

    def smoothed_trajectory(self) -> tuple[IntArray, FloatArray] | None:
        """Return this robot's smoothed keyframe trajectory."""
        return self.team.smoothed_trajectory(self.robot)


__all__ = [
    "Aligner",
    "MemberSpec",
    "RangeModelParams",
    "SightingParams",
    "SightingRecord",
    "TeamEstimator",
    "TeamMember",
    "TeamParams",
    "range_bearing_bias_error",
    "range_bearing_bias_factor",
    "range_model_error",
    "range_model_factor",
    "sighting_counts",
]
