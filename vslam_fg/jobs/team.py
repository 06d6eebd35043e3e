"""The team jobs: a recorded team through one graph, and a simulated team that shares maps.

* :func:`team_replay_job` (``vslam-fg team replay MRCLAM_DIR``): every robot
  of a recording through one team smoother (:func:`vslam_fg.pipeline.team.run_team`), with or
  without the robot-to-robot sightings as factors, from known or unknown starts, against
  each robot's single-robot iSAM2 on the same inputs.
* :func:`team_job` (``vslam-fg team simulate``): see :mod:`vslam_fg.multirobot.teamsim`.

Both write into a :class:`~vslam_fg.jobs.common.RunFolder`: ``<estimator>/<robot>.tum``
(online) and ``<estimator>/<robot>_smoothed.tum``, ``metrics.json`` (per robot and merged:
ATE, landmark RMSE; bytes per link for simulated teams), ``config.toml`` and the team figure.

This module holds the recorded team job (:func:`team_replay_job`, its single-robot baselines
and its figure). The simulated team job is in ``jobs/team_sim.py`` and the scoring of team
runs and shared maps in ``jobs/team_scoring.py``; their public names are re-exported here.
"""

from __future__ import annotations

import dataclasses
import logging
import platform
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vslam_fg.config import to_table
from vslam_fg.errors import ConfigError
from vslam_fg.estimation.team import SightingParams, TeamParams, sighting_counts
from vslam_fg.eval.metrics import interpolate_poses
from vslam_fg.files import atomic_write_bytes, write_json
from vslam_fg.io.dataset import check_robot_names, read_dataset
from vslam_fg.io.mrclam import MrclamReport, detect_format, read_mrclam
from vslam_fg.jobs.common import ProgressFactory, RunFolder, git_hash
from vslam_fg.jobs.team_scoring import (
    compare_maps,
    comparison_rows,
    full_map_time,
    landmark_alignment,
    landmark_errors,
    map_landmark_errors,
    mean,
    relabel_for_exchange,
    score_team,
)
from vslam_fg.jobs.team_sim import LOSSLESS_TOLERANCE_M, team_job
from vslam_fg.pipeline.evaluate import evaluate
from vslam_fg.pipeline.replay import RunRecord, run_estimator
from vslam_fg.pipeline.setup import ReplayConfig, make_estimator
from vslam_fg.pipeline.team import (
    Sighting,
    TeamInput,
    TeamRunRecord,
    mrclam_sightings,
    run_team,
    team_inputs,
    wrong_sightings,
)
from vslam_fg.records import Dataset, Landmarks

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

TEAM_ESTIMATOR = "team_isam2"
SINGLE_ESTIMATOR = "isam2"


def default_team_params(
    config: ReplayConfig, *, use_sightings: bool, calibrate: bool = False
) -> TeamParams:
    """Return the team parameters of a replay configuration.

    The iSAM2 and graph parameters are the configuration's; a robot-to-robot sighting gets
    the landmark range and bearing stds of ``config.isam2.graph`` under a Cauchy loss; the
    per-robot range model is ``config.range_model``. With ``calibrate`` each robot's
    range-bearing offsets are estimated with the team instead (the offsets model replaces
    the range model: the two exclude each other).
    """
    g = config.isam2.graph
    rm = config.range_model
    if calibrate and rm.enabled:
        log.info("calibrate: range and bearing offsets replace the configuration's range model")
        rm = dataclasses.replace(rm, enabled=False)
    return TeamParams(
        isam2=config.isam2,
        sightings=SightingParams(range_std_m=g.range_std_m, bearing_std_rad=g.bearing_std_rad),
        use_sightings=use_sightings,
        calibrate_sensors=calibrate,
        range_model=rm,
    )


def _calibration_doc(c: FloatArray) -> dict[str, float]:
    """Name a robot's estimated sensor calibration (offsets (2,) or the range model (3,))."""
    if c.shape[0] == 3:
        return {
            "bearing_offset_deg": float(np.degrees(c[0])),
            "range_scale_offset": float(c[1]),
            "range_quadratic_per_rad2": float(c[2]),
        }
    return {"bearing_offset_deg": float(np.degrees(c[0])), "range_offset_m": float(c[1])}


def _baselines(
    dataset: Dataset,
    inputs: list[TeamInput],
    config: ReplayConfig,
    rate_hz: float | None,
    progress: ProgressFactory | None,
    params: TeamParams | None = None,
) -> tuple[dict[str, Any], dict[str, RunRecord]]:
    """Each robot alone on the same inputs (its known start), with the team's sensor model.

    Plain iSAM2 (:data:`SINGLE_ESTIMATOR`), unless the team estimates a per-robot sensor
    model (``params.range_model`` or ``params.calibrate_sensors``): then each robot alone is a
    team of one with the same parameters (no sightings), so that the comparison is between
    one graph and several, not between two sensor models.
    """
    scores: dict[str, Any] = {}
    recs: dict[str, RunRecord] = {}
    own_model = params is not None and (params.range_model.enabled or params.calibrate_sensors)
    for inp in inputs:
        rd = inp.robot
        ctx = progress(f"{SINGLE_ESTIMATOR} {rd.name}") if progress else nullcontext(None)
        with ctx as bar:
            if own_model:
                assert params is not None
                alone = dataclasses.replace(params, use_sightings=False)
                rec = run_team([inp], [], params=alone, progress=bar).records[0]
            else:
                est = make_estimator(SINGLE_ESTIMATOR, rd, config, dataset.landmarks)
                rec = run_estimator(est, rd.name, inp.steps, inp.observations, progress=bar)
        sc = evaluate(rec, rd, dataset.landmarks, rate_hz=rate_hz, known_start=config.known_start)
        if dataset.landmarks is not None:
            t = landmark_alignment(rec.landmarks, dataset.landmarks)
            sc["landmarks_aligned"] = landmark_errors(rec.landmarks, dataset.landmarks, t)
        scores[rd.name] = sc
        recs[rd.name] = rec
    return scores, recs


def _cross_segments(res: TeamRunRecord, names: list[str]) -> FloatArray:
    """Segments from observer to target at each kept sighting (smoothed poses)."""
    traj = {
        r.robot: r.smoothed for r in res.records if r.smoothed is not None and r.smoothed.t_ns.size
    }
    segs = []
    for s in res.sightings:
        if not s.in_graph or s.rejected:
            continue
        a, b = traj.get(names[s.observer]), traj.get(names[s.target])
        if a is None or b is None:
            continue
        t = np.array([s.t_ns], np.int64)
        segs.append(np.stack([interpolate_poses(a, t)[0, :2], interpolate_poses(b, t)[0, :2]]))
    return np.array(segs).reshape(-1, 2, 2)


def _write_team_figure(
    path: Path,
    res: TeamRunRecord,
    inputs: list[TeamInput],
    truth: Landmarks | None,
    gt_T: FloatArray | None,
    title: str,
) -> Path:
    from vslam_fg.geometry.se2 import compose, transform_points
    from vslam_fg.plots.team import RobotPath, save_team_figure

    names = [i.robot.name for i in inputs]
    T = np.zeros(3) if gt_T is None else np.asarray(gt_T, np.float64)
    paths = []
    for rec, inp in zip(res.records, inputs, strict=True):
        traj = rec.smoothed if rec.smoothed is not None else rec.online
        gt = inp.robot.groundtruth
        paths.append(
            RobotPath(
                name=rec.robot,
                xy_m=compose(T, traj.pose_xyt)[:, :2],
                truth_xy_m=None if gt is None else gt.pose_xyt[::30, :2],
            )
        )
    segs = _cross_segments(res, names)
    if segs.shape[0]:
        segs = transform_points(T, segs.reshape(-1, 2)).reshape(-1, 2, 2)
    lm = transform_points(T, res.landmarks.xyz_m[:, :2]) if res.landmarks.id.shape[0] else None
    return save_team_figure(
        path,
        np.zeros((0, 2)) if lm is None else lm,
        paths,
        segs,
        truth_landmarks_xy_m=None if truth is None else truth.xyz_m[:, :2],
        title=title,
        cross_label="robot-to-robot sightings (kept)",
    )


# --------------------------------------------------------------------------- the job
def team_replay_job(
    folder: str | Path,
    out: str | Path,
    config: ReplayConfig,
    *,
    robots: list[str] | None = None,
    sightings: bool = False,
    unknown_starts: bool = False,
    wrong_sightings_fraction: float = 0.0,
    calibrate: bool = False,
    seed: int = 0,
    team_params: TeamParams | None = None,
    max_seconds: float | None = None,
    rate_hz: float | None = 1.0,
    baseline: bool = True,
    plots: bool = True,
    progress: ProgressFactory | None = None,
    force: bool = False,
    command: str = "vslam-fg team replay",
) -> dict[str, Any]:
    """Replay every robot of a recording jointly, in one team graph; score; write; plot.

    Args:
        folder: the dataset folder (MR.CLAM, or a vslam_fg dataset with several robots).
        out: output folder (a new one, or one an earlier vslam-fg run wrote, with ``force``).
        config: the replay configuration (odometry noise, iSAM2 and graph parameters,
            ``known_start``).
        robots: the robots, in team order (default: all).
        sightings: put the robot-to-robot sightings in the graph as range-bearing factors
            between the robots' poses (MR.CLAM only; else they only help unknown starts).
        unknown_starts: no robot's start is given: the first robot's frame is the team's,
            the others are placed from shared landmarks and sightings.
        wrong_sightings_fraction: replace this share of the sightings by misread robot ids
            (outlier test; drawn from ``seed``).
        calibrate: estimate each robot's range-bearing offsets (bearing, range) in the team
            graph (``TeamParams.calibrate_sensors``).
        seed: seeds the alignment's RANSAC and the injected wrong sightings.
        team_params: the team smoother's parameters (default
            :func:`default_team_params`).
        max_seconds: keep only the first seconds of each robot.
        rate_hz: score trajectories at this rate (None: every odometry time).
        baseline: also run each robot alone through iSAM2 (the single-robot comparison).
        plots: write the team figure.
        progress: factory of progress-bar contexts.
        force: replace an output folder an earlier run wrote.
        command: the command line, for ``run.json``.

    Returns:
        The content of ``metrics.json``.
    """
    import tomli_w

    from vslam_fg.io.tum import write_tum
    from vslam_fg.jobs.replay import _toml_safe

    run = RunFolder(out, command=command, force=force, inputs=(Path(folder),))
    run.check()
    mr: MrclamReport | None = None
    if detect_format(folder) == "mrclam":
        dataset, mr = read_mrclam(folder)
    else:
        dataset = read_dataset(folder)
    names = (
        check_robot_names(robots, dataset.robots, where=str(folder))
        if robots is not None
        else list(dataset.robots)
    )
    if len(names) < 2:
        raise ConfigError(f"a joint replay needs at least two robots, got {names}")
    inputs = team_inputs(
        dataset, names, config, unknown_starts=unknown_starts, max_seconds=max_seconds
    )
    sight: list[Sighting] = mrclam_sightings(mr, names) if mr is not None else []
    if sightings and not sight:
        log.warning("the dataset has no robot-to-robot sightings: --sightings adds nothing")
    rng = np.random.default_rng(seed)
    bad = np.zeros(len(sight), dtype=bool)
    if wrong_sightings_fraction > 0:
        sight, bad = wrong_sightings(sight, wrong_sightings_fraction, len(names), rng)
    params = team_params or default_team_params(
        config, use_sightings=sightings, calibrate=calibrate
    )
    known_start = not unknown_starts
    # known starts without sighting factors: the sightings have no use (no keyframes for them)
    team_sight = sight if (sightings or unknown_starts) else []
    with run:
        ctx = progress("team") if progress else nullcontext(None)
        with ctx as bar:
            res = run_team(inputs, team_sight, params=params, rng=rng, progress=bar)
        per, merged = score_team(
            res, inputs, dataset.landmarks, known_start=known_start, rate_hz=rate_hz
        )
        for rec in res.records:
            write_tum(rec.online, run.file(f"{TEAM_ESTIMATOR}/{rec.robot}.tum"))
            if rec.smoothed is not None:
                write_tum(rec.smoothed, run.file(f"{TEAM_ESTIMATOR}/{rec.robot}_smoothed.tum"))
        results: dict[str, Any] = {TEAM_ESTIMATOR: per}
        single: dict[str, Any] = {}
        if baseline:
            single, single_recs = _baselines(dataset, inputs, config, rate_hz, progress, params)
            results[SINGLE_ESTIMATOR] = single
            for name, rec in single_recs.items():
                write_tum(rec.online, run.file(f"{SINGLE_ESTIMATOR}/{name}.tum"))
                if rec.smoothed is not None:
                    write_tum(rec.smoothed, run.file(f"{SINGLE_ESTIMATOR}/{name}_smoothed.tum"))
        rows = comparison_rows(per, single)
        single_lm = [r["single_landmark_rmse_m"] for r in rows]
        baseline_doc = (
            {
                "smoothed_ate_aligned_mean_m": mean([r["single_smoothed_aligned_m"] for r in rows]),
                "online_ate_aligned_mean_m": mean([r["single_online_aligned_m"] for r in rows]),
                "landmark_rmse_best_single_m": min(
                    (v for v in single_lm if v is not None), default=None
                ),
                "single_robot": (
                    "each robot alone as a team of one, with the team's sensor model"
                    if params.range_model.enabled or params.calibrate_sensors
                    else f"each robot alone through {SINGLE_ESTIMATOR}"
                ),
            }
            if baseline
            else None
        )
        sight_doc: dict[str, Any] = {
            "given": len(sight),
            "as_factors": sightings,
            "loss": params.sightings.loss,
            "loss_k": params.sightings.loss_k,
            **sighting_counts(res.sightings),
        }
        if wrong_sightings_fraction > 0:
            kept = [s for s in res.sightings]
            # the run keeps the sightings in time order; match them back by their fields
            key_bad = {
                (s.t_ns, s.observer, s.target, s.range_m)
                for s, b in zip(sight, bad.tolist(), strict=True)
                if b
            }
            is_bad = [(r.t_ns, r.observer, r.target, r.range_m) in key_bad for r in kept]
            n_bad = sum(is_bad)
            sight_doc["wrong"] = {
                "fraction": wrong_sightings_fraction,
                "injected": n_bad,
                "rejected_of_injected": sum(
                    1 for r, b in zip(kept, is_bad, strict=True) if b and r.rejected
                ),
                "rejected_of_good": sum(
                    1 for r, b in zip(kept, is_bad, strict=True) if not b and r.rejected
                ),
                "gated_of_injected": sum(
                    1 for r, b in zip(kept, is_bad, strict=True) if b and r.gated
                ),
                "gated_of_good": sum(
                    1 for r, b in zip(kept, is_bad, strict=True) if not b and r.gated
                ),
                "good": len(kept) - n_bad,
            }
        doc: dict[str, Any] = {
            "dataset": str(folder),
            "dataset_name": dataset.name,
            "robots": names,
            "estimators": list(results),
            "starts": "unknown" if unknown_starts else "known",
            "frame": (
                "known starts: every robot starts at its first groundtruth pose (the common "
                "frame), so raw ATE measures drift from a known start"
                if known_start
                else "unknown starts: the team frame is the first robot's own start frame; "
                "the others are placed from shared landmarks and sightings (no groundtruth "
                "read); trajectories are scored after an SE(2) alignment, landmarks after "
                "one SE(2) fit of the merged map onto the truth, the online estimate from "
                "each robot's admission into the team graph on"
            ),
            "seed": seed,
            "max_seconds": max_seconds,
            "score_rate_hz": rate_hz,
            "git": git_hash(),
            "python": platform.python_version(),
            "results": results,
            "merged": merged,
            "baseline": baseline_doc,
            "comparison": rows,
            "sightings": sight_doc,
            "alignment": res.align_log,
            "frames": {k: v.tolist() for k, v in res.frames.items()},
            "admitted_t_ns": res.admitted_t_ns,
            "unaligned": res.unaligned,
            "rebuilds": res.rebuilds,
            "calibrations": {k: _calibration_doc(v) for k, v in res.calibrations.items()},
            "team_wall_s": res.wall_s,
            "team_duration_s": res.duration_s,
            "team_realtime_factor": res.duration_s / res.wall_s if res.wall_s > 0 else None,
            "team_solve_median_ms": float(np.median(res.step_times_s) * 1e3)
            if res.step_times_s.size
            else None,
            "team_params": to_table(params),
            "links": {},
        }
        atomic_write_bytes(
            run.file("config.toml"), tomli_w.dumps(_toml_safe(to_table(config))).encode()
        )
        if plots:
            gt_T = None
            if not known_start and merged.get("landmarks"):
                t = merged["landmarks"].get("gt_T_team")
                gt_T = None if t is None else np.asarray(t, np.float64)
            title = (
                f"{dataset.name}: {len(names)} robots in one graph, "
                f"{'known' if known_start else 'unknown'} starts"
                f"{', sightings as factors' if sightings else ''}"
            )
            fig = _write_team_figure(
                run.file("team_map.png"), res, inputs, dataset.landmarks, gt_T, title
            )
            doc["figures"] = [str(fig)]
        write_json(run.file("metrics.json"), doc)
    return doc


__all__ = [
    "LOSSLESS_TOLERANCE_M",
    "SINGLE_ESTIMATOR",
    "TEAM_ESTIMATOR",
    "compare_maps",
    "comparison_rows",
    "default_team_params",
    "full_map_time",
    "landmark_alignment",
    "landmark_errors",
    "map_landmark_errors",
    "relabel_for_exchange",
    "score_team",
    "team_job",
    "team_replay_job",
]
