"""Entry point of ``vslam-fg``.

Each command parses its arguments (values are checked as they are parsed: positive, finite,
in range), calls the library, and maps every known error -- the project's
(:class:`vslam_fg.errors.VslamError`), the operating system's (:class:`OSError`: missing,
unreadable or unwritable paths, devices), parsing (:class:`ValueError`) and overflow -- at
one place, :func:`main`, to one line on stderr, ``vslam-fg CMD: error: WHERE: WHAT``, and exit
status 2 (130 when interrupted). ``--debug`` shows the traceback instead. Argument errors are
one line too. Heavy modules are imported inside the command functions so that
``vslam-fg --help`` stays fast.
"""

from __future__ import annotations

import os

# BLAS on one thread unless the user says otherwise, set before numpy is imported: the
# matrices here are small, and a multi-threaded BLAS sums in an order
# that changes the last bits, which a closed loop then grows into different drives from one
# seed. The study workers do the same (vslam_fg.jobs.study.WORKER_ENV).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
from collections.abc import Sequence  # noqa: E402

from vslam_fg import __version__  # noqa: E402
from vslam_fg.cli.args import (  # noqa: E402
    CommandFn,
    Parser,
    UsageError,
    add_common,
    finite,
    lazy,
    nonneg,
    nonneg_int,
    positive,
    positive_int,
    probability,
)
from vslam_fg.cli.parser_groups import add_hardware_parsers, add_team_parser  # noqa: E402

EXIT_ERROR = 2
EXIT_INTERRUPTED = 130


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``vslam-fg`` and its sub-commands."""
    parser = Parser(
        prog="vslam-fg",
        description=(
            "Cooperative visual localization, mapping and servoing for wheeled robots with one "
            "fixed forward camera, on factor graphs (GTSAM iSAM2)."
        ),
    )
    parser.add_argument("--version", action="version", version=f"vslam-fg {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    parser.add_argument(
        "--debug", action="store_true", help="show the Python traceback of an error"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)

    p = sub.add_parser(
        "simulate",
        help="simulate a scenario and write a dataset",
        description="Simulate a scenario (built-in name or TOML path) and write a dataset folder.",
    )
    p.add_argument("scenario", nargs="?", default="office", help="scenario name or path")
    p.add_argument(
        "--images-every",
        type=nonneg_int,
        default=None,
        metavar="K",
        help="render and save every K-th camera frame (default: the scenario's; 0: none)",
    )
    p.add_argument(
        "--driver",
        choices=["waypoint", "explore"],
        default=None,
        help="drive the route with the waypoint follower or the image-based exploration "
        "strokes (default: the scenario's [robots.driver] kind)",
    )
    add_common(p, out_default="sim_out")
    p.set_defaults(func=lazy("simulate"))

    p = sub.add_parser(
        "demo",
        help="run the main job on the built-in office scenario",
        description="Simulate the built-in office scenario, write the dataset and plots.",
    )
    p.add_argument("--scenario", default="office", help="scenario name or path")
    p.add_argument(
        "--images-every",
        type=nonneg_int,
        default=15,
        metavar="K",
        help="render every K-th camera frame, for map thumbnails (default: 15, i.e. 1 Hz)",
    )
    p.add_argument(
        "--driver",
        choices=["explore", "waypoint"],
        default="explore",
        help="map the office with the image-based exploration strokes (default) or the "
        "plain waypoint follower",
    )
    add_common(p, out_default="demo_out")
    p.set_defaults(func=lazy("demo"))

    p = sub.add_parser(
        "replay",
        help="run estimators on a recorded dataset and score them",
        description=(
            "Replay a dataset (this project's format, MR.CLAM or a KITTI odometry sequence) "
            "through each chosen back end, from its recorded features or from its images "
            "through the tracker; write DIR/<estimator>/<robot>.tum (online), "
            "<robot>_smoothed.tum, DIR/metrics.json and plots."
        ),
    )
    p.add_argument("dataset", help="dataset folder")
    p.add_argument(
        "--estimator",
        default="isam2,ekf",
        help="comma list of isam2, ekf, lms, batch, dead_reckoning (default: isam2,ekf)",
    )
    p.add_argument(
        "--format",
        choices=["auto", "vslam_fg", "mrclam", "kitti"],
        default="auto",
        help="dataset format (auto: detected from the files)",
    )
    p.add_argument(
        "--frontend",
        choices=["auto", "features", "images"],
        default="auto",
        help="observations from features.csv (features) or from the images through the "
        "tracker (images); auto: features when recorded, else images",
    )
    p.add_argument(
        "--config", default=None, help="replay config: 'default', 'mrclam', 'kitti' or a TOML"
    )
    p.add_argument("--robots", default=None, help="comma list of robots (default: all)")
    p.add_argument("--max-seconds", type=positive, default=None, help="replay only the first S s")
    p.add_argument(
        "--score-rate", type=positive, default=None, help="score at this rate in Hz (default: all)"
    )
    p.add_argument("--known-landmarks", action="store_true", help="localisation mode")
    p.add_argument("--map-out", default=None, help="save the map the first estimator builds")
    p.add_argument(
        "--map",
        default=None,
        metavar="MAP",
        help=(
            "localise in a saved map (its landmarks are the known ones; no groundtruth used; "
            "with --frontend images the tracks are re-identified as its landmarks)"
        ),
    )
    p.add_argument(
        "--rerun", default=None, metavar="FILE.rrd", help="write a Rerun log (rerun extra)"
    )
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=1,
        metavar="N",
        help="run the estimators on recorded features in N processes (the first one and the "
        "maker of --map-out here, the others and the figures in N-1 workers; default: 1)",
    )
    p.add_argument(
        "--merge",
        action="store_true",
        help="every robot (or --robots) jointly in one team iSAM2 graph, as 'team replay'",
    )
    p.add_argument(
        "--sightings",
        action="store_true",
        help="with --merge: the robot-to-robot sightings as robust range-bearing factors",
    )
    p.add_argument(
        "--unknown-starts",
        action="store_true",
        help="with --merge: robots placed from shared landmarks and sightings",
    )
    p.add_argument(
        "--wrong-sightings",
        type=probability,
        default=0.0,
        metavar="FRACTION",
        help="with --merge: replace this share of the sightings by misread ids",
    )
    add_common(p, out_default="replay_out")
    p.set_defaults(func=lazy("replay"))

    p = sub.add_parser(
        "bench",
        help="measure estimator and map costs; print JSON",
        description=(
            "Time the EKF and iSAM2 per frame and per keyframe at 100, 300 and 1000 landmarks, "
            "a long simulated drive, map save/load, and the front end (tracker and renderer "
            "per frame); print the figures as JSON."
        ),
    )
    p.add_argument("--quick", action="store_true", help="short runs (a smoke test, not figures)")
    p.add_argument("--long-minutes", type=positive, default=30.0, help="length of the long drive")
    p.add_argument("--only", default=None, help="comma list of sections: sizes,long,maps,frontend")
    add_common(p, out_default="bench_out")
    p.set_defaults(func=lazy("bench"))

    p = sub.add_parser(
        "navigate",
        help="explore (or load) a map, then servo to goals in simulation",
        description=(
            "Closed loop in simulation with the iSAM2 estimate in the loop: explore the "
            "scenario's route to build the maps (or load --map), then drive to each goal "
            "(mapped keyframes, or unmapped poses by virtual visual servoing); write "
            "DIR/navigation.json."
        ),
    )
    p.add_argument("scenario", nargs="?", default="office", help="scenario name or path")
    p.add_argument("--explore", action="store_true", help="build the map by driving the route")
    p.add_argument(
        "--rerun", default=None, metavar="FILE.rrd", help="write a Rerun log (rerun extra)"
    )
    p.add_argument("--map", default=None, help="map file to load (or, with --explore, to save)")
    p.add_argument(
        "--goal",
        action="append",
        default=[],
        metavar="X,Y,THETA",
        help="goal pose x_m,y_m,theta_rad (repeatable); a keyframe key also works",
    )
    p.add_argument("--explore-seconds", type=positive, default=None, help="explore only S s")
    p.add_argument(
        "--explore-driver",
        choices=["explore", "waypoint"],
        default="explore",
        help="drive the exploration with the image-based back-and-forth strokes (default) "
        "or the plain waypoint follower",
    )
    p.add_argument(
        "--explain-goal",
        action="store_true",
        help="do not drive: print for each goal which mapped features are servoable, each "
        "other feature's reason, and the plan (writes DIR/explain.json)",
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="refuse a goal whose image holds too few servoable features (else: reach it "
        "through a servoable pose and a last leg on the estimate)",
    )
    p.add_argument(
        "--camera",
        choices=("features", "rendered"),
        default="features",
        help="what the simulated camera gives: the feature camera's tracks of mapped landmarks "
        "(default), or rendered pixels through the tracker and re-identification (the map "
        "needs ORB appearances: a map built from images)",
    )
    add_common(p, out_default="navigate_out")
    p.set_defaults(func=lazy("navigate"))

    p = sub.add_parser(
        "study",
        help="run a grid of replays on Dask (resumable); print a JSON summary",
        description=(
            "Expand a study spec (scenarios or datasets x seeds x estimators x axes) into runs "
            "and execute them on a Dask LocalCluster (or an existing scheduler); write "
            "DIR/table.parquet, DIR/table.csv, DIR/parts/ and DIR/figures/. Run the same "
            "command again to continue a study that stopped: finished runs are not recomputed."
        ),
    )
    p.add_argument("spec", metavar="SPEC.toml", help="the study spec (TOML)")
    p.add_argument("--out", default="study_out", help="output folder (default: study_out)")
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDR",
        help="address of a running Dask scheduler (default: start a LocalCluster here)",
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        metavar="N",
        help="local worker processes (default: this machine's cores; not with --scheduler)",
    )
    p.add_argument(
        "--retry-failed",
        action="store_true",
        help="recompute the runs an earlier execution recorded as failed or timed out",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="discard the earlier study in --out and start again (else: resume it)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument(
        "--no-progress", action="store_true", help="do not draw progress bars (for logs)"
    )
    p.set_defaults(func=lazy("study"))

    add_team_parser(sub)

    p = sub.add_parser(
        "import-bag",
        help="turn a ROS 1 or ROS 2 bag into a dataset",
        description=(
            "Read one camera's images (Image or CompressedImage), its CameraInfo and one "
            "odometry topic (Odometry, or JointState wheel angles) from a ROS 1 .bag file or "
            "a ROS 2 bag folder (.db3 or .mcap) and write a dataset folder; print a JSON "
            "summary. Distorted images are undistorted with the CameraInfo; no groundtruth "
            "is written."
        ),
    )
    p.add_argument("bag", help="a ROS 1 .bag file or a ROS 2 bag folder")
    p.add_argument("--image-topic", required=True, metavar="T", help="Image or CompressedImage")
    p.add_argument("--odom-topic", required=True, metavar="T", help="Odometry or JointState")
    p.add_argument("--camera-info-topic", default=None, metavar="T", help="CameraInfo topic")
    p.add_argument(
        "--groundtruth-topic",
        default=None,
        metavar="T",
        help="true poses (Odometry, PoseStamped or PoseWithCovarianceStamped), if any",
    )
    for flag in ("fx", "fy", "cx", "cy"):
        p.add_argument(
            f"--{flag}",
            type=positive if flag in ("fx", "fy") else nonneg,
            default=None,
            help=f"{flag} in pixels, without --camera-info-topic",
        )
    p.add_argument("--left-joint", default=None, help="left wheel joint name (JointState)")
    p.add_argument("--right-joint", default=None, help="right wheel joint name (JointState)")
    p.add_argument("--wheel-radius", type=positive, default=None, help="metres (JointState)")
    p.add_argument("--axle-length", type=positive, default=None, help="metres (JointState)")
    p.add_argument(
        "--ticks-per-rev",
        type=nonneg_int,
        default=0,
        help="encoder ticks per wheel turn (JointState; default 0: unquantised)",
    )
    p.add_argument(
        "--camera-forward",
        type=finite,
        default=0.0,
        help="optical centre ahead of the axle midpoint, m (default: 0)",
    )
    p.add_argument(
        "--camera-height",
        type=finite,
        default=0.3,
        help="optical centre above the floor, m (default: 0.3)",
    )
    p.add_argument("--robot", default="robot", help="robot name in the dataset (default: robot)")
    p.add_argument(
        "--max-seconds",
        type=positive,
        default=None,
        help="import only the first S s of the bag (bag receive time)",
    )
    p.add_argument("--out", default="bag_dataset", help="dataset folder (default: bag_dataset)")
    p.add_argument("--force", action="store_true", help="replace a dataset vslam-fg wrote at --out")
    p.set_defaults(func=lazy("import_bag"))

    p = sub.add_parser("map", help="inspect saved maps", description="Inspect a saved map file.")
    msub = p.add_subparsers(dest="map_command", metavar="MAP_COMMAND", parser_class=Parser)
    p.set_defaults(func=None, usage_of=p)
    mp = msub.add_parser("info", help="counts, bytes and budgets of a map file")
    mp.add_argument("map", help="map file")
    mp.set_defaults(func=lazy("map_info"))
    mp = msub.add_parser("plot", help="draw the metric map with the topological graph over it")
    mp.add_argument("map", help="map file")
    mp.add_argument("--out", default="map.png", help="PNG to write (default: map.png)")
    mp.add_argument(
        "--thumbnails", type=nonneg_int, default=4, help="thumbnails drawn at a few nodes"
    )
    mp.set_defaults(func=lazy("map_plot"))
    mp = msub.add_parser(
        "merge",
        help="merge saved maps of several robots into one",
        description=(
            "Merge two or more saved maps into one feature map and one topological map "
            "(landmarks shared by id are fused when their estimates agree; cross-robot arcs "
            "join keyframes that share landmarks)."
        ),
    )
    mp.add_argument("maps", nargs="+", help="map files (two or more)")
    mp.add_argument("--out", required=True, help="the merged map file to write")
    mp.add_argument(
        "--unknown-starts",
        action="store_true",
        help="align the maps from their shared landmarks (else: all in one frame)",
    )
    mp.add_argument("--seed", type=nonneg_int, default=0, help="seed of the alignment's RANSAC")
    mp.add_argument("--force", action="store_true", help="replace an existing map file")
    mp.set_defaults(func=lazy("map_merge"))

    add_hardware_parsers(sub)

    return parser


def _where(exc: OSError) -> str:
    """Return ``PATH: what`` for an OS error (the path first, as every error line does)."""
    what = exc.strerror or str(exc)
    path = exc.filename
    if path is None:
        return what
    if exc.filename2 is not None:
        return f"{path} -> {exc.filename2}: {what}"
    return f"{path}: {what}"


#: the sub-commands of ``vslam-fg team`` (any other word after ``team`` is a scenario)
TEAM_COMMANDS = ("replay", "simulate", "share")


def team_shorthand(argv: Sequence[str]) -> list[str]:
    """Read ``vslam-fg team [SCENARIO] [options]`` as ``vslam-fg team simulate ...``.

    The word after ``team`` that is not one of :data:`TEAM_COMMANDS` (nor ``-h``/``--help``)
    starts a simulated team: ``vslam-fg team office_team --robots 3`` and ``vslam-fg team
    --robots 3`` run ``team simulate``. ``vslam-fg team`` alone still asks for a command.
    """
    args = list(argv)
    i = 0
    while i < len(args) and args[i].startswith("-"):  # the global options: -v, --debug
        i += 1
    if i + 1 < len(args) and args[i] == "team":
        nxt = args[i + 1]
        if nxt not in (*TEAM_COMMANDS, "-h", "--help"):
            args.insert(i + 1, "simulate")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the process exit code (module docstring)."""
    parser = build_parser()
    try:
        args = parser.parse_args(team_shorthand(sys.argv[1:] if argv is None else argv))
    except UsageError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_ERROR
    level = logging.WARNING - 10 * min(int(args.verbose), 2)
    # the terminal shows warnings (more with -v); a job's run folder logs INFO to run.log
    handler = logging.StreamHandler()
    handler.setLevel(level)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=level, handlers=[handler])
    func: CommandFn | None = getattr(args, "func", None)
    name = " ".join(
        n
        for n in (
            args.command,
            getattr(args, "map_command", None),
            getattr(args, "team_command", None),
            getattr(args, "calibrate_command", None),
            getattr(args, "robot_command", None),
        )
        if n
    )
    if func is None:
        owner = getattr(args, "usage_of", parser)
        print(f"{owner.prog}: error: choose a command (see {owner.prog} --help)", file=sys.stderr)
        return EXIT_ERROR
    from vslam_fg.errors import VslamError

    prefix = f"vslam-fg {name}: error:" if name else "vslam-fg: error:"
    try:
        return func(args)
    except KeyboardInterrupt:
        print(f"vslam-fg {name}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (VslamError, OSError, ValueError, OverflowError, MemoryError) as exc:
        if args.debug:
            raise
        if isinstance(exc, OSError):
            msg = _where(exc)
        else:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            if not isinstance(exc, VslamError):
                msg = f"{type(exc).__name__}: {msg}"
        print(f"{prefix} {msg}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
