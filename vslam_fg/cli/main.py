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
import math  # noqa: E402
import sys  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from typing import NoReturn  # noqa: E402

from vslam_fg import __version__  # noqa: E402

EXIT_ERROR = 2
EXIT_INTERRUPTED = 130

CommandFn = Callable[[argparse.Namespace], int]


class UsageError(Exception):
    """A command-line argument is wrong (raised by the parser, shown as one line)."""


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line and exit status 2."""

    def error(self, message: str) -> NoReturn:
        """Raise the argument error as one line (the caller prints it)."""
        raise UsageError(f"{self.prog}: error: {message.splitlines()[0]}")


def _number(
    kind: str, *, low: float | None, low_open: bool, integer: bool
) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            v = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}")
        if low is not None and (v <= low if low_open else v < low):
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}")
        return v

    parse.__name__ = kind
    return parse


positive = _number("a positive number", low=0.0, low_open=True, integer=False)
positive_int = _number("a positive integer", low=0, low_open=True, integer=True)
nonneg_int = _number("an integer >= 0", low=0, low_open=False, integer=True)
any_int = _number("an integer", low=None, low_open=False, integer=True)
nonneg = _number("a number >= 0", low=0.0, low_open=False, integer=False)
finite = _number("a finite number", low=None, low_open=False, integer=False)


def probability(text: str) -> float:
    """Parse a probability in [0, 1)."""
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and 0.0 <= v < 1.0):
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1), got {text!r}")
    return v


def board_size(text: str) -> tuple[int, int]:
    """Parse a checkerboard size ``COLSxROWS`` (inner corners, each at least 2)."""
    parts = text.lower().split("x")
    try:
        cols, rows = (int(v) for v in parts)
    except ValueError:
        cols = rows = 0
    if len(parts) != 2 or cols < 2 or rows < 2:
        raise argparse.ArgumentTypeError(
            f"expected COLSxROWS inner corners (e.g. 9x6), got {text!r}"
        )
    return cols, rows


def _add_common(p: argparse.ArgumentParser, *, out_default: str) -> None:
    p.add_argument(
        "--seed",
        type=nonneg_int,
        default=None,
        help="random seed (default: the scenario or config one)",
    )
    p.add_argument("--out", default=out_default, help=f"output folder (default: {out_default})")
    p.add_argument(
        "--no-progress", action="store_true", help="do not draw progress bars (for logs)"
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace the output of an earlier vslam-fg run (never other files)",
    )


def _lazy(name: str) -> CommandFn:
    """Return a command function that imports :mod:`vslam_fg.cli.commands` only when run."""

    def run(args: argparse.Namespace) -> int:
        from vslam_fg.cli import commands

        fn: CommandFn = getattr(commands, name)
        return fn(args)

    return run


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
    _add_common(p, out_default="sim_out")
    p.set_defaults(func=_lazy("simulate"))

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
    _add_common(p, out_default="demo_out")
    p.set_defaults(func=_lazy("demo"))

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
    _add_common(p, out_default="replay_out")
    p.set_defaults(func=_lazy("replay"))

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
    _add_common(p, out_default="bench_out")
    p.set_defaults(func=_lazy("bench"))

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
    _add_common(p, out_default="navigate_out")
    p.set_defaults(func=_lazy("navigate"))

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
    p.set_defaults(func=_lazy("study"))

    p = sub.add_parser(
        "team",
        help="several robots: a recorded team in one graph, or a simulated team sharing maps",
        description=(
            "'team replay': every robot of a recording (MR.CLAM) in one team smoother, from "
            "known or unknown starts, with or without the robot-to-robot sightings, against "
            "each robot alone. 'team simulate': a simulated team maps the office, shares its "
            "maps on impaired links under a byte budget, and merges them."
        ),
    )
    tsub = p.add_subparsers(dest="team_command", metavar="TEAM_COMMAND", parser_class=Parser)
    p.set_defaults(func=None, usage_of=p)
    tp = tsub.add_parser(
        "replay",
        help="replay a recorded team through one graph and score it",
        description=(
            "Replay every robot of a recording jointly in one iSAM2 team graph; write "
            "DIR/team_isam2/<robot>.tum, DIR/isam2/ (each robot alone), DIR/metrics.json and "
            "DIR/team_map.png."
        ),
    )
    tp.add_argument("dataset", help="dataset folder (MR.CLAM, or a vslam_fg team dataset)")
    tp.add_argument("--robots", default=None, help="comma list, in team order (default: all)")
    tp.add_argument(
        "--unknown-starts",
        action="store_true",
        help="no start pose given: the first robot's frame is the team's, the others are "
        "placed from shared landmarks and sightings",
    )
    tp.add_argument(
        "--sightings",
        action="store_true",
        help="put the robot-to-robot sightings in the graph as robust range-bearing factors",
    )
    tp.add_argument(
        "--wrong-sightings",
        type=probability,
        default=0.0,
        metavar="FRACTION",
        help="replace this share of the sightings by misread robot ids (outlier test)",
    )
    tp.add_argument(
        "--calibrate",
        action="store_true",
        help="estimate each robot's range and bearing offsets in the team graph",
    )
    tp.add_argument(
        "--config", default=None, help="replay config: 'default', 'mrclam' or a TOML (by format)"
    )
    tp.add_argument("--max-seconds", type=positive, default=None, help="replay only the first S s")
    tp.add_argument(
        "--score-rate", type=positive, default=1.0, help="score at this rate in Hz (default: 1)"
    )
    tp.add_argument(
        "--no-baseline", action="store_true", help="do not also run each robot alone (iSAM2)"
    )
    tp.add_argument("--no-plots", action="store_true", help="skip the figure")
    _add_common(tp, out_default="team_replay_out")
    tp.set_defaults(func=_lazy("team_replay"))
    tp = tsub.add_parser(
        "simulate",
        help="simulate a team that maps, shares its maps on lossy links and merges them",
        description=(
            "Simulate the scenario's robots (or one route cut into --robots parts), map each "
            "drive with iSAM2 (known starts), share the growing maps over a full mesh of "
            "impaired links under a byte budget, and merge them; with --targets, one robot "
            "names goals in places only it mapped and another drives to them. Writes "
            "DIR/maps/, DIR/merged.vsfgmap, DIR/metrics.json and DIR/team_map.png."
        ),
    )
    tp.add_argument(
        "scenario", nargs="?", default="office_team", help="scenario name or path (office_team)"
    )
    tp.add_argument("--robots", type=positive_int, default=3, help="team size (default: 3)")
    tp.add_argument(
        "--loss", type=probability, default=0.0, help="probability a message is lost on a link"
    )
    tp.add_argument(
        "--duplicate", type=probability, default=0.0, help="probability a message arrives twice"
    )
    tp.add_argument(
        "--reorder", type=probability, default=0.0, help="probability a message is held back"
    )
    tp.add_argument(
        "--budget-bps",
        type=positive,
        default=None,
        metavar="BYTES_PER_S",
        help="bytes per second each link may carry (default: 115200 baud 8N1, 11520)",
    )
    tp.add_argument(
        "--share-every",
        type=positive,
        default=30.0,
        metavar="S",
        help="refresh the shared maps every S simulated seconds (default: 30)",
    )
    tp.add_argument(
        "--targets",
        type=nonneg_int,
        default=0,
        metavar="K",
        help="robot --namer names K targets only it mapped; robot --doer drives to them",
    )
    tp.add_argument("--namer", type=nonneg_int, default=0, help="robot naming the targets")
    tp.add_argument("--doer", type=nonneg_int, default=1, help="robot driving to the targets")
    tp.add_argument(
        "--processes",
        action="store_true",
        help="one process per robot, the final maps over Zenoh on loopback (no targets)",
    )
    tp.add_argument(
        "--no-lossless-reference",
        action="store_true",
        help="with impaired links, do not rerun the exchange on perfect links to compare",
    )
    tp.add_argument("--config", default=None, help="mapping config: 'default' or a TOML")
    tp.add_argument(
        "--max-seconds", type=positive, default=None, help="keep the first S s of each drive"
    )
    tp.add_argument("--no-plots", action="store_true", help="skip the figure")
    _add_common(tp, out_default="team_out")
    tp.set_defaults(func=_lazy("team_simulate"))

    tp = tsub.add_parser(
        "share",
        help="one robot of a team: share its saved map over Zenoh, then merge the team's",
        description=(
            "Run one robot of a team as its own process: share the robot's saved map with "
            "its peers over Eclipse Zenoh (peer to peer, under a byte budget, every byte "
            "counted), wait until every peer has acknowledged it, and merge the robot's map "
            "with the peers' into --out. Each robot runs the same command on its own machine "
            "(or all on one), joined by --listen and --connect endpoints such as "
            "tcp/0.0.0.0:7447 and tcp/robot2.local:7447. Prints a JSON summary."
        ),
    )
    tp.add_argument("map", help="this robot's map file (its robot id is the map's origin)")
    tp.add_argument("--peers", required=True, help="comma list of the peers' robot ids, e.g. 1,2")
    tp.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    tp.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint of a peer or a zenohd router, e.g. tcp/robot2.local:7447 (repeatable)",
    )
    tp.add_argument(
        "--budget-bps",
        type=positive,
        default=None,
        metavar="BYTES_PER_S",
        help="bytes per second each link may carry (default: 115200 baud 8N1, 11520)",
    )
    tp.add_argument(
        "--max-seconds",
        type=positive,
        default=120.0,
        help="give up when not synced after S s (default: 120)",
    )
    tp.add_argument(
        "--unknown-starts",
        action="store_true",
        help="align the maps from shared landmarks (the lowest robot id's frame is the world)",
    )
    tp.add_argument("--out", required=True, help="the merged map file to write")
    tp.add_argument("--seed", type=nonneg_int, default=0, help="seed of the alignment's draws")
    tp.add_argument(
        "--force",
        action="store_true",
        help="replace an existing map file at --out (never other files)",
    )
    tp.set_defaults(func=_lazy("team_share"))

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
    p.set_defaults(func=_lazy("import_bag"))

    p = sub.add_parser("map", help="inspect saved maps", description="Inspect a saved map file.")
    msub = p.add_subparsers(dest="map_command", metavar="MAP_COMMAND", parser_class=Parser)
    p.set_defaults(func=None, usage_of=p)
    mp = msub.add_parser("info", help="counts, bytes and budgets of a map file")
    mp.add_argument("map", help="map file")
    mp.set_defaults(func=_lazy("map_info"))
    mp = msub.add_parser("plot", help="draw the metric map with the topological graph over it")
    mp.add_argument("map", help="map file")
    mp.add_argument("--out", default="map.png", help="PNG to write (default: map.png)")
    mp.add_argument(
        "--thumbnails", type=nonneg_int, default=4, help="thumbnails drawn at a few nodes"
    )
    mp.set_defaults(func=_lazy("map_plot"))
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
    mp.set_defaults(func=_lazy("map_merge"))

    p = sub.add_parser(
        "calibrate",
        help="calibrate a camera's intrinsics, its mount and the wheels",
        description="Calibrate the camera intrinsics, the camera mount and the wheels.",
    )
    csub = p.add_subparsers(
        dest="calibrate_command", metavar="CALIBRATE_COMMAND", parser_class=Parser
    )
    p.set_defaults(func=None, usage_of=p)
    cp = csub.add_parser(
        "camera",
        help="intrinsics from a checkerboard video or folder of images",
        description=(
            "Find a checkerboard in the frames of SOURCE (a video file or a folder of images), "
            "fit the intrinsics and the distortion with OpenCV, print them as JSON and store "
            "the intrinsics in a dataset (--dataset) or a TOML file (--out)."
        ),
    )
    cp.add_argument("source", help="video file or folder of images")
    cp.add_argument(
        "--board", type=board_size, required=True, help="inner corners, COLSxROWS (e.g. 9x6)"
    )
    cp.add_argument("--square", type=positive, required=True, help="square side, metres")
    where = cp.add_mutually_exclusive_group()
    where.add_argument("--dataset", default=None, help="store the camera in this dataset")
    where.add_argument("--out", default=None, help="write the camera to this TOML file")
    cp.add_argument("--robot", default=None, help="the dataset's robot (if it has several)")
    cp.add_argument(
        "--min-views", type=positive_int, default=8, help="fewest views with the board (8)"
    )
    cp.add_argument("--force", action="store_true", help="replace an existing --out file")
    cp.set_defaults(func=_lazy("calibrate_camera"))
    cp = csub.add_parser(
        "extrinsic",
        help="camera mount (and wheels) from a drive past known landmarks",
        description=(
            "Estimate robot_T_cam (and with --wheels the wheel radius and axle length) from a "
            "recorded drive past landmarks at known positions, with one factor graph; store "
            "them in the dataset. The drive needs turns and landmarks at several heights."
        ),
    )
    cp.add_argument("dataset", help="dataset folder (odometry and features)")
    cp.add_argument(
        "--landmarks", required=True, help="known landmarks, CSV id,x_m,y_m,z_m (track ids)"
    )
    cp.add_argument("--wheels", action="store_true", help="also estimate the wheels")
    cp.add_argument("--robot", default=None, help="the dataset's robot (if it has several)")
    cp.add_argument(
        "--frame-stride", type=positive_int, default=1, help="use every k-th image frame (1)"
    )
    cp.set_defaults(func=_lazy("calibrate_extrinsic"))

    p = sub.add_parser(
        "emulate-koala",
        help="run a Koala robot emulator on a pseudo-terminal",
        description=(
            "Start an emulated K-Team Koala (its serial protocol on a pseudo-terminal, moved "
            "by the simulator's physics) and print the device path; Ctrl-C stops it."
        ),
    )
    p.add_argument(
        "--dialect", choices=["koala2.5", "classic"], default="koala2.5", help="protocol"
    )
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the wheel slip")
    p.set_defaults(func=_lazy("emulate_koala"))

    p = sub.add_parser(
        "robot",
        help="the online loop on a Koala (or its emulator): probe it, or drive to goals in a map",
        description=(
            "Run the one loop with the robot as its source: camera, front end, iSAM2 "
            "localising in a saved map (--map) and the navigation controller, at the control "
            "rate on the wall clock. Any fault stops the motors, ends the run with a one-line "
            "error, and keeps the drive recorded so far (a dataset for 'vslam-fg replay'). "
            "--port emulate runs the Koala emulator in this process; --camera sim then images "
            "the scenario's world from the emulator's true pose. Writes DIR/robot.json and "
            "DIR/drive/; prints robot.json."
        ),
    )
    p.add_argument(
        "--port",
        required=True,
        metavar="DEV",
        help="serial device, pyserial URL, or emulate / emulate:classic (the in-process emulator)",
    )
    p.add_argument(
        "--camera",
        default="sim",
        metavar="SRC",
        help="sim (with --port emulate), none (--dry-run of the port alone), or an OpenCV "
        "source: a device index, a video file or a URL (probed with --dry-run; driving from "
        "real images is not built)",
    )
    p.add_argument(
        "--dialect",
        choices=["auto", "koala2.5", "classic"],
        default="auto",
        help="protocol dialect (default: detect from the B reply)",
    )
    p.add_argument("--baud", type=positive_int, default=None, help="baud rate (default: dialect's)")
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="check the port and the camera, print what they are (JSON), drive nothing",
    )
    p.add_argument("--map", default=None, metavar="MAP", help="the saved map to localise in")
    p.add_argument("--scenario", default="office", help="the robot (and the emulator's world)")
    p.add_argument(
        "--record",
        default=None,
        metavar="DIR",
        help="write the recorded drive here (default: OUT/drive)",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND[@N]",
        help="with --port emulate: inject drop, garble, stall, slow or disconnect after N "
        "requests, on enough requests in a row to exhaust the driver's retries (repeatable)",
    )
    p.add_argument(
        "--rate", type=positive, default=None, help="control rate, Hz (default: odometry rate)"
    )
    p.add_argument(
        "--deadline-s",
        type=positive,
        default=0.1,
        help="the watchdog stops the motors after this long with no command (default: 0.1)",
    )
    p.add_argument(
        "--max-seconds", type=positive, default=120.0, help="time limit of one goal (default: 120)"
    )
    _add_common(p, out_default="robot_out")
    rsub = p.add_subparsers(dest="robot_command", metavar="ACTION", parser_class=Parser)
    p.set_defaults(func=_lazy("robot"))
    rp = rsub.add_parser("goto", help="drive to goal poses (or keyframe keys) in turn")
    rp.add_argument("goals", nargs="+", metavar="X,Y,THETA", help="x_m,y_m,theta_rad or a key")
    rp.set_defaults(func=_lazy("robot"))
    rp = rsub.add_parser("route", help="drive through the map's nodes A, B, C in turn")
    rp.add_argument("route", metavar="A,B,C", help="comma list of keyframe keys")
    rp.set_defaults(func=_lazy("robot"))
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
