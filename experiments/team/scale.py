"""Scale study: teams of 1..10 robots as processes over Zenoh on loopback.

Usage (from the repository root)::

    python experiments/team/scale.py [--sizes 1,2,4,8,10] [--mesh] [--grow-s 30] [--out DIR]

Each robot is a process (:func:`vslam_fg.multirobot.node.scale_node_main`): its map is its
territory of a long corridor (200 landmarks and 100 keyframes of up to 40 features per
robot, neighbours sharing 1.5 m at each end), released keyframe by keyframe over
``--grow-s`` seconds while it is shared under the 115200-baud budget; at the end every
robot merges its map and the replicas. Default wiring: one broadcast bus per robot (a
message published once reaches every peer); ``--mesh`` adds the same runs over one link per
peer. A team of 1 has nobody to send to (0 bytes); its merge is of one map.

Figures: bytes each robot sent per second of map production (``bytes_sent / grow_s``),
the merged maps' equality across robots, and the merge time (CPU seconds, the median over
robots, plus an in-process merge of the same maps, best of 3).

Writes ``experiments/team/results/scale.json`` (config, seed, git hash, every summary),
``scale.md`` (the table) and ``scale.png`` (the plot).
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from vslam_fg.files import atomic_write_text, write_json
from vslam_fg.jobs.common import git_hash
from vslam_fg.multirobot.merge import merge_maps
from vslam_fg.multirobot.node import run_scale_processes
from vslam_fg.multirobot.teamsim import corridor_robot_map

HERE = Path(__file__).resolve().parent
SEED = 0
SIZES = {"landmarks_per_robot": 200, "keyframes_per_robot": 100, "max_features": 40}


def in_process_merge(n: int, repeats: int = 3) -> dict[str, float]:
    """Merge the ``n`` robots' full maps in this process; best CPU time of ``repeats``."""
    maps = [corridor_robot_map(SEED, n, i, **SIZES) for i in range(n)]
    best = float("inf")
    res = None
    for _ in range(repeats):
        c = time.process_time()
        res = merge_maps(maps)
        best = min(best, time.process_time() - c)
    assert res is not None
    return {
        "merge_cpu_s": best,
        "landmarks": float(len(res.maps.features)),
        "keyframes": float(len(res.maps.topo)),
        "arcs": float(res.maps.topo.graph.number_of_edges()),
        "cross_arcs": float(res.cross_arcs),
    }


def ring_merge(n: int, repeats: int = 3) -> dict[str, float]:
    """Merge ``n`` robots that all mapped the same ring (the worst case: everyone everywhere).

    :func:`vslam_fg.multirobot.teamsim.synthetic_team`: one ring world of 800 landmarks,
    250 keyframes per robot; every robot's keyframes share features with every other's, so
    the cross-robot arcs, and with them the merge, grow as ``n**2``.
    """
    from vslam_fg.multirobot.teamsim import synthetic_team

    team = synthetic_team(
        np.random.default_rng(1),
        n_robots=n,
        n_landmarks=800,
        n_keyframes=250 * n,
        max_features=60,
    )
    best = float("inf")
    res = None
    for _ in range(repeats):
        c = time.process_time()
        res = merge_maps(team.maps)
        best = min(best, time.process_time() - c)
    assert res is not None
    return {
        "robots": float(n),
        "merge_cpu_s": best,
        "keyframes": float(len(res.maps.topo)),
        "arcs": float(res.maps.topo.graph.number_of_edges()),
        "cross_arcs": float(res.cross_arcs),
    }


def main(argv: list[str] | None = None) -> int:
    """Run the study; return the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,2,4,8,10")
    ap.add_argument("--mesh", action="store_true", help="also one link per peer")
    ap.add_argument("--grow-s", type=float, default=30.0)
    ap.add_argument("--ring", action="store_true", help="also the all-in-one-place merge")
    ap.add_argument("--out", type=Path, default=HERE / "out" / "scale")
    ap.add_argument("--results", type=Path, default=HERE / "results")
    args = ap.parse_args(argv)
    git = git_hash(HERE)
    logging.basicConfig(level=logging.WARNING)
    sizes = [int(s) for s in args.sizes.split(",")]
    wirings = ["bus", "mesh"] if args.mesh else ["bus"]
    rows: list[dict[str, Any]] = []
    runs: dict[str, Any] = {}
    for wiring in wirings:
        for n in sizes:
            merge = in_process_merge(n)
            row: dict[str, Any] = {"wiring": wiring, "robots": n, **merge}
            if n == 1:
                row.update(
                    {
                        "bytes_per_robot_per_s": 0.0,
                        "bytes_sent_per_robot": 0.0,
                        "bytes_per_own_landmark": 0.0,
                        "merged_equal": True,
                        "node_merge_cpu_s": merge["merge_cpu_s"],
                        "exchange_s": 0.0,
                    }
                )
            else:
                t0 = time.perf_counter()
                summ = run_scale_processes(
                    n,
                    args.out / f"{wiring}_{n}",
                    seed=SEED,
                    bus=wiring == "bus",
                    grow_s=args.grow_s,
                    **SIZES,
                )
                runs[f"{wiring}_{n}"] = summ
                sent = np.array([s["bytes_sent"] for s in summ], float)
                row.update(
                    {
                        "bytes_per_robot_per_s": float(np.mean(sent) / args.grow_s),
                        "bytes_sent_per_robot": float(np.mean(sent)),
                        # inner robots of the corridor map more landmarks than the two at
                        # its ends: the bytes per landmark of the robot's own map
                        "bytes_per_own_landmark": float(
                            np.mean([s["bytes_sent"] / s["own_landmarks"] for s in summ])
                        ),
                        "resent_per_robot": float(np.mean([s["resent"] or 0 for s in summ])),
                        "bytes_received_per_robot": float(
                            np.mean([s["bytes_received"] for s in summ])
                        ),
                        "merged_equal": len({s["merged_digest"] for s in summ}) == 1,
                        "synced": all(s["synced"] for s in summ),
                        "node_merge_cpu_s": float(np.median([s["merge_cpu_s"] for s in summ])),
                        "exchange_s": float(np.max([s["exchange_s"] for s in summ])),
                        "wall_s": time.perf_counter() - t0,
                    }
                )
            rows.append(row)
            print(row, flush=True)
            doc = {
                "seed": SEED,
                "git": git,
                "sizes": SIZES,
                "grow_s": args.grow_s,
                "budget_bps": 11520.0,
                "rows": rows,
                "runs": runs,
            }
            write_json(args.results / "scale.json", doc)
    head = (
        "| wiring | robots | bytes sent per robot per s | bytes sent per own landmark | "
        "messages resent per robot | "
        "bytes received per robot | "
        "merged maps equal | merge CPU s (in process) | merge CPU s (node median) | "
        "landmarks | keyframes | arcs | cross arcs |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    body = "".join(
        f"| {r['wiring']} | {r['robots']} | {r['bytes_per_robot_per_s']:.0f} | "
        f"{r.get('bytes_per_own_landmark', 0.0):.0f} | {r.get('resent_per_robot', 0.0):.1f} | "
        f"{r.get('bytes_received_per_robot', 0.0):.0f} | {r['merged_equal']} | "
        f"{r['merge_cpu_s']:.3f} | {r['node_merge_cpu_s']:.3f} | {r['landmarks']:.0f} | "
        f"{r['keyframes']:.0f} | {r['arcs']:.0f} | {r['cross_arcs']:.0f} |\n"
        for r in rows
    )
    ring_rows = [ring_merge(n) for n in sizes] if args.ring else []
    if ring_rows:
        write_json(args.results / "scale.json", {**doc, "ring_merge": ring_rows})
        body += (
            "\nAll robots in one place (ring world, 250 keyframes per robot), in-process merge:\n\n"
            "| robots | merge CPU s | keyframes | arcs | cross arcs |\n|---|---|---|---|---|\n"
        )
        body += "".join(
            f"| {r['robots']:.0f} | {r['merge_cpu_s']:.3f} | {r['keyframes']:.0f} | "
            f"{r['arcs']:.0f} | {r['cross_arcs']:.0f} |\n"
            for r in ring_rows
        )
    atomic_write_text(args.results / "scale.md", head + body)
    from vslam_fg.plots.team import save_scale_figure

    bus = [r for r in rows if r["wiring"] == "bus"]
    save_scale_figure(
        args.results / "scale.png",
        [r["robots"] for r in bus],
        [r["bytes_per_robot_per_s"] for r in bus],
        [r["merge_cpu_s"] for r in bus],
        bytes_per_own_landmark=[r["bytes_per_own_landmark"] for r in bus],
        title="Zenoh on loopback, one bus per robot, 115200-baud budget",
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
