"""The robot loop end to end without hardware: 20 office goals on the emulated Koala.

Usage (from the repository root)::

    OPENBLAS_NUM_THREADS=1 python experiments/robot/emulated_goals.py [--n-goals 20]
        [--seed 0] [--out DIR] [--camera features|rendered] [--runs in_process,emulated]
        [--map MAP]

The same goals are driven twice from the office robot's start, in turn, in the same map:

* **emulated**: :func:`vslam_fg.jobs.robot.robot_goto_job` -- ``vslam-fg robot --port
  emulate --camera sim`` -- the real driver talks to the Koala emulator on a pseudo-terminal
  (its physics with wheel slip, on the wall clock), the simulated camera images the world from
  the emulator's true pose, and iSAM2 localises in the map at the robot's odometry rate;
* **in-process**: :func:`vslam_fg.pipeline.navigation.navigate_goals` with the simulated
  robot (``vslam-fg navigate --map``), in simulated time.

The map is the oracle map of the office route (true landmarks, keyframes at the true poses
with the route's noisy pixels, :func:`vslam_fg.sim.oracle.oracle_maps`), so both runs share
one map with no mapping error and the figures compare the two loops, not two maps. Goals are
keyframes of that map (mapped goals), ``--n-goals`` of them chained along the route, each
1-4 m of route ahead of the previous one (:func:`chain_goals`, seeded), driven in turn. Both
runs are scored against their own true poses (the emulator's physics, the simulator's).

``--camera features`` (default): the simulated feature camera (the map's landmark ids known).
``--camera rendered``: rendered pixels through the tracker and re-identification against the
map's ORB appearances (the oracle map with ``appearance="orb"``, or ``--map``: a map built
from images, ``vslam-fg replay DS --frontend images --map-out MAP``); no landmark id reaches
the loop from the simulator. With ``--map`` the goals are that map's keyframes.

Writes ``OUT/emulated_goals.json`` (config, seed, git hash, the runs' goal records and
summaries, the emulated run's latency and link counts) and ``OUT/emulated_goals.md``; with
``--camera rendered``, ``OUT/emulated_goals_rendered.{json,md}``.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from vslam_fg.files import atomic_write_text, to_jsonable, write_json
from vslam_fg.jobs.common import git_hash
from vslam_fg.jobs.robot import parse_port, robot_goto_job
from vslam_fg.maps import load_maps, save_maps
from vslam_fg.pipeline.goals import as_goal, summarise
from vslam_fg.pipeline.navigation import navigate_goals
from vslam_fg.pipeline.navparams import NavParams
from vslam_fg.sim.oracle import oracle_maps
from vslam_fg.sim.scenario import load_scenario

HERE = Path(__file__).resolve().parent
#: time limit of one goal, seconds (both runs)
MAX_GOAL_S = 120.0
KEYS = (
    "n_goals",
    "share_reached",
    "share_reached_within_5cm_2deg",
    "final_error_median_m",
    "final_error_p95_m",
    "final_heading_error_median_deg",
    "final_heading_error_p95_deg",
    "fov_violations",
    "time_per_goal_median_s",
)


def chain_goals(maps: Any, n: int, rng: np.random.Generator) -> list[int]:
    """``n`` keyframe keys along the route: each 1-4 m of route ahead of the previous one.

    The route is the keyframes in key (time) order; the first goal is 1-4 m from the first
    keyframe. Fewer than ``n`` come back when the route ends first.
    """
    keys = sorted(maps.topo.keys())
    xy = np.array([maps.topo.keyframe(k).pose_xyt[:2] for k in keys])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    out: list[int] = []
    at = 0.0
    while len(out) < n:
        ok = np.flatnonzero((s >= at + 1.0) & (s <= at + 4.0))
        if ok.size == 0:
            break
        i = int(rng.choice(ok))
        out.append(int(keys[i]))
        at = float(s[i])
    return out


def main(argv: list[str] | None = None) -> int:
    """Run both drives; return the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-goals", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--camera", choices=("features", "rendered"), default="features")
    ap.add_argument("--runs", default="in_process,emulated")
    ap.add_argument("--map", type=Path, default=None, help="a saved map instead of the oracle")
    args = ap.parse_args(argv)
    runs = {r.strip() for r in args.runs.split(",") if r.strip()}
    if not runs <= {"in_process", "emulated"}:
        ap.error(f"--runs: expected in_process and/or emulated, got {args.runs}")
    logging.basicConfig(level=logging.WARNING)
    sc = load_scenario("office")
    rendered = args.camera == "rendered"
    work = HERE / "out"
    work.mkdir(parents=True, exist_ok=True)
    suffix = ("_rendered" if rendered else "") + ("_map" if args.map is not None else "")
    if args.map is not None:
        map_path = args.map
        maps = load_maps(map_path)
    else:
        maps, _truth = oracle_maps(sc, seed=args.seed, appearance="orb" if rendered else "none")
        map_path = save_maps(work / f"office_oracle{suffix}.vsfgmap", maps)
    goal_keys = chain_goals(maps, args.n_goals, np.random.default_rng(args.seed))
    params = NavParams(max_duration_s=MAX_GOAL_S, camera=args.camera)
    start = np.asarray(sc.robots[0].start_pose_xyt, np.float64)

    inproc: list[dict[str, Any]] = []
    inproc_wall = float("nan")
    if "in_process" in runs:
        t0 = time.perf_counter()
        inproc = navigate_goals(
            sc,
            maps,
            [as_goal(maps, {}, k) for k in goal_keys],
            start_xyt=start,
            rng=np.random.default_rng(args.seed),
            params=params,
            add_nodes=False,
        )
        inproc_wall = time.perf_counter() - t0

    emu: dict[str, Any] = {}
    emu_wall = float("nan")
    if "emulated" in runs:
        t0 = time.perf_counter()
        emu = robot_goto_job(
            parse_port("emulate"),
            "render" if rendered else "sim",
            goal_keys,
            map_path=map_path,
            out=work / f"emulated{suffix}",
            seed=args.seed,
            max_seconds=MAX_GOAL_S,
            params=params,
            force=True,
            command="experiments/robot/emulated_goals.py",
        )
        emu_wall = time.perf_counter() - t0

    s_in = summarise(inproc) if inproc else {}
    s_emu = emu.get("summary", {})
    doc: dict[str, Any] = {
        "config": {
            "scenario": "office",
            "map": str(args.map)
            if args.map is not None
            else "oracle_maps(office) over the whole route"
            + (", ORB appearances from the keyframes' rendered views" if rendered else ""),
            "camera": args.camera,
            "runs": sorted(runs),
            "n_goals": len(goal_keys),
            "goal_keys": goal_keys,
            "max_goal_s": MAX_GOAL_S,
        },
        "seed": args.seed,
        "git": git_hash(HERE),
        "in_process": {"summary": s_in, "wall_s": inproc_wall, "goals": to_jsonable(inproc)},
        "emulated": {
            "summary": s_emu,
            "wall_s": emu_wall,
            "latency": emu.get("latency"),
            "link": emu.get("link"),
            "goals": emu.get("goals"),
        },
    }
    write_json(args.out / f"emulated_goals{suffix}.json", doc)
    rows = ["| figure | in-process simulation | emulated Koala |", "|---|---|---|"]
    for k in KEYS:
        rows.append(f"| {k} | {s_in.get(k)} | {s_emu.get(k)} |")
    lat = emu.get("latency") or {}
    rows.append(f"| wall time, s | {inproc_wall:.0f} | {emu_wall:.0f} |")
    atomic_write_text(
        args.out / f"emulated_goals{suffix}.md",
        "\n".join(rows)
        + f"\n\nLatency (emulated, image to acknowledged wheel command): {to_jsonable(lat)}\n",
    )
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
