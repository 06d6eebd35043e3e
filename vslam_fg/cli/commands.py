"""Implementations of the ``vslam-fg`` sub-commands (thin: parse, call the library, report)."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def _emit(obj: dict[str, Any]) -> None:
    """Print a JSON summary on stdout (the CLI's one place that prints results)."""
    sys.stdout.write(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def _bars(args: argparse.Namespace) -> Any:
    """Return the progress-bar factory the jobs take (tqdm, unless ``--no-progress``)."""
    from vslam_fg.cli.progress import progress_bar

    def make(desc: str) -> Any:
        return progress_bar(desc, enabled=not args.no_progress)

    return make


def _command_line() -> str:
    return " ".join(["vslam-fg", *sys.argv[1:]])


def simulate(args: argparse.Namespace) -> int:
    """``vslam-fg simulate [SCENARIO] --seed N --out DIR [--driver waypoint|explore]``."""
    from vslam_fg.sim.scenario import load_scenario, with_driver
    from vslam_fg.sim.simulator import summarise

    scenario = load_scenario(args.scenario)
    if getattr(args, "driver", None) is not None:
        scenario = with_driver(scenario, args.driver)
    from vslam_fg.jobs.simulate import simulate_and_write

    t0 = time.perf_counter()
    dataset, out = simulate_and_write(
        scenario,
        args.seed,
        args.images_every,
        Path(args.out),
        bars=_bars(args),
        force=bool(args.force),
    )
    summary = {
        name: asdict(summarise(robot, scenario.robots[i].camera_rate_hz))
        for i, (name, robot) in enumerate(dataset.robots.items())
    }
    _emit(
        {
            "dataset": str(out),
            "scenario": scenario.name,
            "seed": int(dataset.meta["seed"]),
            "wall_s": round(time.perf_counter() - t0, 3),
            "robots": summary,
        }
    )
    return 0


def demo(args: argparse.Namespace) -> int:
    """``vslam-fg demo``: map the office with iSAM2, servo to a mapped and an unmapped goal.

    Writes ``DIR/dataset/``, ``DIR/overview.png``, ``DIR/replay/``, ``DIR/<scenario>.vsfgmap``,
    ``DIR/navigation/`` (goal records, Figs. 7-9 analogues, the trajectory, ``drive.gif``) and
    ``DIR/demo.json`` (see :func:`vslam_fg.pipeline.demo.demo_job`).
    """
    from vslam_fg.jobs.demo import demo_job

    _emit(
        demo_job(
            scenario=args.scenario,
            seed=args.seed,
            out=Path(args.out),
            images_every=args.images_every,
            bars=_bars(args),
            driver=args.driver,
            force=bool(args.force),
            command=_command_line(),
        )
    )
    return 0


def replay(args: argparse.Namespace) -> int:
    """``vslam-fg replay DATASET --estimator isam2,ekf,lms,batch --out DIR``."""
    import dataclasses

    from vslam_fg.errors import ConfigError
    from vslam_fg.io.mrclam import detect_format
    from vslam_fg.jobs.replay import replay_job
    from vslam_fg.pipeline.setup import load_replay_config, parse_estimators

    if args.merge:
        if int(args.jobs) > 1:
            raise ConfigError("--jobs does not apply to --merge (the team is one graph)")
        return _replay_merged(args)
    for flag, used in (
        ("--sightings", args.sightings),
        ("--unknown-starts", args.unknown_starts),
        ("--wrong-sightings", args.wrong_sightings > 0),
    ):
        if used:
            raise ConfigError(f"{flag} needs --merge (the team graph)")
    estimators = parse_estimators(args.estimator)
    fmt = detect_format(args.dataset) if args.format == "auto" else args.format
    default_config = fmt if fmt in ("mrclam", "kitti") else "default"
    config = load_replay_config(args.config or default_config)
    if args.known_landmarks:
        config = dataclasses.replace(config, known_landmarks=True)
    robots = (
        [r.strip() for r in args.robots.split(",")] if args.robots not in (None, "all") else None
    )

    with contextlib.ExitStack() as stack:
        pool = None
        if int(args.jobs) > 1:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            pool = stack.enter_context(
                ProcessPoolExecutor(
                    max_workers=int(args.jobs) - 1,
                    mp_context=multiprocessing.get_context("forkserver"),
                )
            )
        doc = replay_job(
            args.dataset,
            estimators,
            args.out,
            config,
            fmt=fmt,
            robots=robots,
            max_seconds=args.max_seconds,
            rate_hz=args.score_rate,
            plots=not args.no_plots,
            progress=_bars(args),
            map_out=args.map_out,
            map_in=args.map,
            rerun=args.rerun,
            force=bool(args.force),
            command=_command_line(),
            frontend=args.frontend,
            seed=0 if args.seed is None else int(args.seed),
            pool=pool,
        )
    out_doc = {
        "out": str(Path(args.out)),
        "reader": doc["reader"],
        "frontend": doc["frontend"],
        "summary": doc["summary"],
        "maps": doc["maps"],
    }
    if "kitti" in doc:
        out_doc["kitti"] = doc["kitti"]
    _emit(out_doc)
    return 0


def _replay_merged(args: argparse.Namespace) -> int:
    """``vslam-fg replay DATASET --robots all --merge [--sightings]``: the team replay."""
    from vslam_fg.errors import ConfigError

    if args.estimator not in ("isam2", "isam2,ekf"):
        raise ConfigError("--merge runs the team iSAM2 graph; --estimator applies without it")
    for flag, used in (
        ("--known-landmarks", args.known_landmarks),
        ("--map", args.map is not None),
        ("--map-out", args.map_out is not None),
        ("--rerun", args.rerun is not None),
        ("--format kitti", args.format == "kitti"),
        ("--frontend images", args.frontend == "images"),
    ):
        if used:
            raise ConfigError(f"{flag} does not apply to --merge (the team replay)")
    team_args = argparse.Namespace(
        **{
            **vars(args),
            "robots": None if args.robots in (None, "all") else args.robots,
            "score_rate": 1.0 if args.score_rate is None else args.score_rate,
            "calibrate": False,
            "no_baseline": False,
        }
    )
    return team_replay(team_args)


def bench(args: argparse.Namespace) -> int:
    """``vslam-fg bench``: print the benchmark figures as JSON (also saved in ``--out``)."""
    from vslam_fg.jobs.bench import run_bench
    from vslam_fg.pipeline.bench import BenchOptions

    sections = tuple(s.strip() for s in args.only.split(",")) if args.only else None
    opts = BenchOptions(
        quick=bool(args.quick),
        long_minutes=float(args.long_minutes),
        sections=sections,
        seed=0 if args.seed is None else int(args.seed),
    )
    doc = run_bench(opts, out=Path(args.out), bars=_bars(args), force=bool(args.force))
    _emit(doc)
    return 0


def study(args: argparse.Namespace) -> int:
    """``vslam-fg study SPEC.toml --out DIR``: run or resume a study; print a JSON summary."""
    from vslam_fg.cli.progress import progress_bar
    from vslam_fg.errors import ConfigError
    from vslam_fg.jobs.study import quiet_dask_logging, read_table, study_job
    from vslam_fg.pipeline.study import group_stats, load_study_spec

    if args.scheduler and args.workers is not None:
        raise ConfigError("--workers starts a local cluster: not with --scheduler")
    spec = load_study_spec(args.spec)
    quiet_dask_logging()
    with progress_bar("study", enabled=not args.no_progress) as bar:
        res = study_job(
            spec,
            Path(args.out),
            scheduler=args.scheduler,
            workers=args.workers,
            progress=lambda p: bar(p.fraction),
            retry_failed=bool(args.retry_failed),
            force=bool(args.force),
            figures=not args.no_figures,
            command=_command_line(),
        )
    rows = read_table(res.table_parquet)
    by_estimator: dict[str, Any] = {}
    for metric in ("ate_aligned_m", "nees_mean"):
        for (est,), s in group_stats(rows, metric, ("estimator",)).items():
            entry = by_estimator.setdefault(str(est), {"runs": 0, "ok": 0})
            entry[f"{metric}_mean"] = s.mean if s.n else None
            entry[f"{metric}_ci95"] = [s.lo, s.hi] if s.n >= 2 else None
    for r in rows:
        entry = by_estimator.setdefault(str(r.get("estimator")), {"runs": 0, "ok": 0})
        entry["runs"] += 1
        entry["ok"] += int(r.get("status") == "ok")
    _emit(
        {
            "out": str(res.out),
            "status": res.status,
            "runs": res.total,
            "computed": res.computed,
            "resumed": res.resumed,
            "failed": res.failed,
            "workers": res.workers,
            "wall_s": round(res.wall_s, 3),
            "table": str(res.table_parquet),
            "csv": str(res.table_csv),
            "figures": [str(f) for f in res.figures],
            "by_estimator": by_estimator,
        }
    )
    return 0


def _robot_ate(doc: dict[str, Any]) -> dict[str, Any]:
    """Per robot and estimator: the aligned ATE RMSE (online, smoothed), metres."""
    out: dict[str, Any] = {}
    for est, per in doc.get("results", {}).items():
        for robot, sc in per.items():
            if not isinstance(sc, dict) or "online" not in sc:
                continue
            out.setdefault(est, {})[robot] = {
                "online_ate_aligned_m": (sc.get("online") or {}).get("aligned", {}).get("rmse_m"),
                "smoothed_ate_aligned_m": ((sc.get("smoothed") or {}).get("aligned") or {}).get(
                    "rmse_m"
                ),
            }
    return out


def team_replay(args: argparse.Namespace) -> int:
    """``vslam-fg team replay DATASET [--unknown-starts] [--sightings] --out DIR``."""
    from vslam_fg.errors import ConfigError
    from vslam_fg.io.mrclam import detect_format
    from vslam_fg.jobs.team import team_replay_job
    from vslam_fg.pipeline.setup import load_replay_config

    if args.wrong_sightings > 0 and not (args.sightings or args.unknown_starts):
        raise ConfigError("--wrong-sightings needs --sightings or --unknown-starts")
    fmt = detect_format(args.dataset)
    config = load_replay_config(args.config or ("mrclam" if fmt == "mrclam" else "default"))
    robots = [r.strip() for r in args.robots.split(",")] if args.robots else None
    doc = team_replay_job(
        args.dataset,
        Path(args.out),
        config,
        robots=robots,
        sightings=bool(args.sightings),
        unknown_starts=bool(args.unknown_starts),
        wrong_sightings_fraction=float(args.wrong_sightings),
        calibrate=bool(args.calibrate),
        seed=0 if args.seed is None else int(args.seed),
        max_seconds=args.max_seconds,
        rate_hz=args.score_rate,
        baseline=not args.no_baseline,
        plots=not args.no_plots,
        progress=_bars(args),
        force=bool(args.force),
        command=_command_line(),
    )
    merged = doc["merged"]
    _emit(
        {
            "out": str(Path(args.out)),
            "dataset": doc["dataset"],
            "robots": doc["robots"],
            "starts": doc["starts"],
            "seed": doc["seed"],
            "max_seconds": doc["max_seconds"],
            "team": {
                k: merged.get(k)
                for k in (
                    "smoothed_ate_aligned_mean_m",
                    "online_ate_aligned_mean_m",
                    "landmarks_estimated",
                )
            },
            "team_landmarks": merged.get("landmarks"),
            "single": doc["baseline"],
            "per_robot": _robot_ate(doc),
            "sightings": doc["sightings"],
            "unaligned": doc["unaligned"],
            "team_realtime_factor": doc["team_realtime_factor"],
        }
    )
    return 0


def team_simulate(args: argparse.Namespace) -> int:
    """``vslam-fg team simulate [SCENARIO] --robots N --loss P [--targets K] --out DIR``."""
    from vslam_fg.errors import ConfigError
    from vslam_fg.jobs.team import team_job
    from vslam_fg.multirobot.exchange import SERIAL_115200_BPS
    from vslam_fg.pipeline.setup import load_replay_config

    if args.processes and args.targets:
        raise ConfigError("--targets runs in one process only (not with --processes)")
    if args.processes and (args.duplicate or args.reorder):
        raise ConfigError("--duplicate and --reorder apply in one process only (not --processes)")
    config = load_replay_config(args.config) if args.config else None
    doc = team_job(
        Path(args.out),
        scenario=args.scenario,
        robots=int(args.robots),
        seed=args.seed,
        loss=float(args.loss),
        duplicate=float(args.duplicate),
        reorder=float(args.reorder),
        budget_bps=SERIAL_115200_BPS if args.budget_bps is None else float(args.budget_bps),
        processes=bool(args.processes),
        lossless_reference=not args.no_lossless_reference,
        targets=int(args.targets),
        namer=int(args.namer),
        doer=int(args.doer),
        share_every_s=float(args.share_every),
        max_seconds=args.max_seconds,
        config=config,
        plots=not args.no_plots,
        progress=_bars(args),
        force=bool(args.force),
        command=_command_line(),
    )
    merged = doc.get("merged", {})
    summary: dict[str, Any] = {
        "out": str(Path(args.out)),
        "scenario": doc["scenario"],
        "robots": doc["robots"],
        "seed": doc["seed"],
        "mode": doc["mode"],
        "budget_bps": doc["budget_bps"],
        "merged_map": {
            k: merged.get("info", {}).get(k) for k in ("landmarks", "keyframes", "bytes_total")
        },
        "merged_landmarks": merged.get("landmarks"),
        "merged_equal_across_robots": doc.get("merged_equal_across_robots"),
        "per_robot": _robot_ate(doc),
    }
    for k in ("synced_s", "links_within_budget"):
        if k in doc:
            summary[k] = doc[k]
    if "links" in doc:
        summary["bytes_sent"] = {k: v.get("bytes_sent") for k, v in doc["links"].items()}
    if "lossless_comparison" in doc:
        cmp = doc["lossless_comparison"]
        summary["lossless_comparison"] = {
            k: cmp.get(k)
            for k in ("within_tolerance", "max_landmark_difference_m", "lossless_synced_s")
        }
    if "targets" in doc:
        summary["targets"] = {k: v for k, v in doc["targets"].items() if k != "records"}
    _emit(summary)
    return 0


def team_share(args: argparse.Namespace) -> int:
    """``vslam-fg team share MAP --peers 1,2 --listen EP --connect EP --out MERGED``."""
    import numpy as np

    from vslam_fg.errors import ConfigError
    from vslam_fg.jobs.replay import check_map_out
    from vslam_fg.maps import load_maps
    from vslam_fg.maps import map_info as info
    from vslam_fg.maps.storage import save_maps
    from vslam_fg.multirobot.exchange import SERIAL_115200_BPS, ExchangeParams
    from vslam_fg.multirobot.node import NodeParams, link_counts, map_digest, share_and_merge
    from vslam_fg.multirobot.transport import ZenohParams

    try:
        peers = tuple(int(p) for p in args.peers.split(","))
    except ValueError:
        raise ConfigError(f"--peers {args.peers!r}: give robot ids as integers, e.g. 1,2") from None
    if not args.listen and not args.connect:
        raise ConfigError("give --listen or --connect (a Zenoh endpoint such as tcp/0.0.0.0:7447)")
    out = Path(args.out)
    check_map_out(out, force=bool(args.force), inputs=(Path(args.map),))
    maps = load_maps(Path(args.map))
    if maps.origin in peers:
        raise ConfigError(f"--peers {args.peers}: lists this robot's own id {maps.origin}")
    budget = SERIAL_115200_BPS if args.budget_bps is None else float(args.budget_bps)
    params = NodeParams(
        peers=peers,
        zenoh=ZenohParams(listen=tuple(args.listen), connect=tuple(args.connect)),
        exchange=ExchangeParams(budget_bps=budget),
        max_s=float(args.max_seconds),
    )
    res, merged = share_and_merge(
        maps,
        params,
        unknown_starts=bool(args.unknown_starts),
        rng=np.random.default_rng(int(args.seed)),
    )
    save_maps(out, merged.maps)
    _emit(
        {
            "robot": maps.origin,
            "peers": list(peers),
            "listen": list(args.listen),
            "connect": list(args.connect),
            "synced": res.synced,
            "waited_for_peers_s": round(res.waited_s, 3),
            "elapsed_s": round(res.elapsed_s, 3),
            "budget_bps": budget,
            "links": link_counts(res),
            "out": str(out),
            "merged_digest": map_digest(merged.maps),
            "fused_landmarks": merged.fused,
            "rejected_associations": len(merged.rejected),
            "cross_robot_arcs": merged.cross_arcs,
            "info": info(merged.maps),
        }
    )
    return 0


def map_info(args: argparse.Namespace) -> int:
    """``vslam-fg map info MAP``."""
    from vslam_fg.maps import load_maps
    from vslam_fg.maps import map_info as info

    maps = load_maps(Path(args.map))
    _emit({"map": str(args.map), **info(maps)})
    return 0


def map_plot(args: argparse.Namespace) -> int:
    """``vslam-fg map plot MAP --out PNG``."""
    from vslam_fg.errors import FormatError
    from vslam_fg.maps import load_maps
    from vslam_fg.plots.maps import save_map_plot

    maps = load_maps(Path(args.map))
    try:
        png = save_map_plot(Path(args.out), maps, thumbnails=int(args.thumbnails))
    except FormatError as exc:
        raise FormatError(args.map, str(exc)) from None
    _emit({"map": str(args.map), "png": str(png)})
    return 0


def _parse_goal(text: str) -> Any:
    """``x,y,theta`` (metres, radians) or an integer keyframe key."""
    from vslam_fg.errors import ConfigError

    parts = [t.strip() for t in text.split(",")]
    try:
        if len(parts) == 1:
            return int(parts[0])
        if len(parts) == 3:
            vals = tuple(float(t) for t in parts)
            if all(math.isfinite(v) for v in vals):
                return vals
    except ValueError:
        pass
    raise ConfigError(f"--goal {text!r}: expected x_m,y_m,theta_rad (finite numbers) or a key")


def navigate(args: argparse.Namespace) -> int:
    """``vslam-fg navigate [SCENARIO] --explore --goal x,y,theta ... --seed N --out DIR``.

    With ``--explain-goal``, nothing is driven: print, for each goal, which mapped features
    its image could servo on and each other feature's reason, and the plan (``explain.json``
    in ``--out``).
    """
    from vslam_fg.cli.progress import progress_bar
    from vslam_fg.errors import ConfigError
    from vslam_fg.jobs.navigate import navigate_job

    goals = [_parse_goal(g) for g in args.goal]
    if not goals:
        raise ConfigError("give at least one --goal x_m,y_m,theta_rad")
    if not args.explore and not args.map:
        raise ConfigError("give --explore to build a map, or --map MAP to load one")
    if args.explain_goal:
        from vslam_fg.jobs.navigate import explain_goals_job, format_explanations

        if args.rerun:
            raise ConfigError("--rerun logs a drive: not with --explain-goal (nothing is driven)")
        doc = explain_goals_job(
            args.scenario,
            goals,
            explore=bool(args.explore),
            map_path=Path(args.map) if args.map else None,
            seed=0 if args.seed is None else int(args.seed),
            out=Path(args.out),
            explore_seconds=args.explore_seconds,
            explore_driver=args.explore_driver,
            strict=bool(args.strict),
            force=bool(args.force),
            command=_command_line(),
        )
        sys.stdout.write(format_explanations(doc) + "\n")
        return 0
    with progress_bar("navigate", enabled=not args.no_progress) as bar:
        doc = navigate_job(
            args.scenario,
            goals,
            explore=bool(args.explore),
            map_path=Path(args.map) if args.map else None,
            seed=0 if args.seed is None else int(args.seed),
            out=Path(args.out),
            progress=bar,
            explore_seconds=args.explore_seconds,
            explore_driver=args.explore_driver,
            force=bool(args.force),
            rerun=Path(args.rerun) if args.rerun else None,
            command=_command_line(),
            strict=bool(args.strict),
            camera="rendered" if args.camera == "rendered" else "features",
        )
    _emit(doc)
    return 0


def map_merge(args: argparse.Namespace) -> int:
    """``vslam-fg map merge A.vsfgmap B.vsfgmap ... --out C.vsfgmap [--unknown-starts]``."""
    import numpy as np

    from vslam_fg.errors import ConfigError
    from vslam_fg.jobs.replay import check_map_out
    from vslam_fg.maps import map_info as info
    from vslam_fg.multirobot.merge import merge_files

    if len(args.maps) < 2:
        raise ConfigError("give two or more map files to merge")
    out = Path(args.out)
    check_map_out(out, force=bool(args.force), inputs=tuple(Path(m) for m in args.maps))
    res = merge_files(
        args.maps,
        out,
        unknown_starts=bool(args.unknown_starts),
        rng=np.random.default_rng(int(args.seed)),
    )
    _emit(
        {
            "out": str(out),
            "inputs": list(args.maps),
            "fused_landmarks": res.fused,
            "rejected_associations": len(res.rejected),
            "cross_robot_arcs": res.cross_arcs,
            "world_T_robotframe": {
                str(k): [float(x) for x in v] for k, v in res.world_T_robotframe.items()
            },
            "info": info(res.maps),
        }
    )
    return 0


def emulate_koala(args: argparse.Namespace) -> int:
    """``vslam-fg emulate-koala [--dialect koala2.5|classic]``: serve until Ctrl-C."""
    from vslam_fg.hardware.emulator import start_emulator

    emu = start_emulator(args.dialect, seed=int(args.seed))
    try:
        sys.stdout.write(emu.describe() + "\n")
        sys.stdout.flush()
        emu.wait()
    except KeyboardInterrupt:
        pass
    finally:
        emu.close()
    return 0


def calibrate_camera(args: argparse.Namespace) -> int:
    """``vslam-fg calibrate camera SOURCE --board COLSxROWS --square M [--dataset D | --out F]``."""
    from vslam_fg.files import to_jsonable
    from vslam_fg.jobs.calibrate import calibrate_camera_job

    cols, rows = args.board
    _emit(
        to_jsonable(
            calibrate_camera_job(
                Path(args.source),
                cols,
                rows,
                float(args.square),
                dataset=Path(args.dataset) if args.dataset else None,
                out=Path(args.out) if args.out else None,
                robot=args.robot,
                min_views=int(args.min_views),
                force=bool(args.force),
            )
        )
    )
    return 0


def calibrate_extrinsic(args: argparse.Namespace) -> int:
    """``vslam-fg calibrate extrinsic DATASET --landmarks KNOWN.csv [--wheels]``."""
    from vslam_fg.files import to_jsonable
    from vslam_fg.jobs.calibrate import calibrate_extrinsic_job

    doc = calibrate_extrinsic_job(
        Path(args.dataset),
        Path(args.landmarks),
        wheels=bool(args.wheels),
        robot=args.robot,
        frame_stride=int(args.frame_stride),
    )
    _emit(to_jsonable(doc))
    return 0


def _parse_route(text: str) -> list[int]:
    """``A,B,C``: keyframe keys (integers)."""
    from vslam_fg.errors import ConfigError

    try:
        keys = [int(t) for t in text.split(",")]
    except ValueError:
        keys = []
    if not keys:
        raise ConfigError(f"route {text!r}: expected keyframe keys A,B,C (integers)")
    return keys


def _robot_run_args(args: argparse.Namespace, seed: int) -> dict[str, Any]:
    """The arguments every ``vslam-fg robot`` drive takes (goto, route, explore)."""
    return {
        "out": Path(args.out),
        "scenario": args.scenario,
        "record": Path(args.record) if args.record else None,
        "baud": args.baud,
        "faults": tuple(args.fault),
        "seed": seed,
        "rate_hz": args.rate,
        "deadline_s": float(args.deadline_s),
        "force": bool(args.force),
        "command": _command_line(),
    }


def robot(args: argparse.Namespace) -> int:
    """``vslam-fg robot --port DEV --camera SRC [--dry-run] goto X,Y,THETA | route A,B,C |
    explore --map-out MAP``."""
    from vslam_fg.errors import ConfigError
    from vslam_fg.jobs.robot import parse_port, robot_dry_run, robot_goto_job

    port = parse_port(args.port, args.dialect)
    if args.fault and not port.emulated:
        raise ConfigError("--fault injects faults into the emulator: only with --port emulate")
    seed = 0 if args.seed is None else int(args.seed)
    action = args.robot_command
    if args.dry_run:
        if action is not None:
            raise ConfigError(f"--dry-run drives nothing: not with '{action}'")
        _emit(robot_dry_run(port, args.camera, scenario=args.scenario, baud=args.baud, seed=seed))
        return 0
    if action is None:
        raise ConfigError(
            "give an action: goto X,Y,THETA, route A,B,C or explore --map-out MAP (or --dry-run)"
        )
    if action == "explore":
        from vslam_fg.jobs.robot_explore import robot_explore_job

        if args.map:
            raise ConfigError("explore builds a map: give --map-out MAP after 'explore', not --map")
        _emit(
            robot_explore_job(
                port,
                args.camera,
                map_out=Path(args.map_out),
                max_seconds=args.seconds,
                **_robot_run_args(args, seed),
            )
        )
        return 0
    goals = [_parse_goal(g) for g in args.goals] if action == "goto" else _parse_route(args.route)
    if not args.map:
        raise ConfigError("--map MAP: the robot localises in a saved map (build one with navigate)")
    doc = robot_goto_job(
        port,
        args.camera,
        goals,
        map_path=Path(args.map),
        max_seconds=float(args.max_seconds),
        **_robot_run_args(args, seed),
    )
    _emit(doc)
    return 0


def import_bag(args: argparse.Namespace) -> int:
    """``vslam-fg import-bag BAG --image-topic T --odom-topic T [--camera-info-topic T]``."""
    from vslam_fg.errors import ConfigError
    from vslam_fg.geometry.camera import CameraMount
    from vslam_fg.io.rosbag import BagImportParams, BagTopics
    from vslam_fg.jobs.import_bag import import_bag as import_job
    from vslam_fg.models.unicycle import WheelParams

    given = [getattr(args, k) for k in ("fx", "fy", "cx", "cy")]
    if any(v is not None for v in given) and not all(v is not None for v in given):
        raise ConfigError("give all four of --fx --fy --cx --cy, or none")
    wheels_given = (args.wheel_radius, args.axle_length)
    if (wheels_given[0] is None) != (wheels_given[1] is None):
        raise ConfigError("give both --wheel-radius and --axle-length, or neither")
    wheels = (
        WheelParams(
            wheel_radius_m=args.wheel_radius,
            axle_length_m=args.axle_length,
            ticks_per_rev=int(args.ticks_per_rev),
        )
        if args.wheel_radius is not None
        else None
    )
    params = BagImportParams(
        robot=args.robot,
        intrinsics=(args.fx, args.fy, args.cx, args.cy) if given[0] is not None else None,
        left_joint=args.left_joint,
        right_joint=args.right_joint,
        wheels=wheels,
        mount=CameraMount(forward_m=args.camera_forward, height_m=args.camera_height),
        max_seconds=args.max_seconds,
    )
    topics = BagTopics(
        image=args.image_topic,
        odometry=args.odom_topic,
        camera_info=args.camera_info_topic,
        groundtruth=args.groundtruth_topic,
    )
    t0 = time.perf_counter()
    doc = import_job(args.bag, args.out, topics, params, force=bool(args.force))
    _emit({**doc, "wall_s": round(time.perf_counter() - t0, 3)})
    return 0
