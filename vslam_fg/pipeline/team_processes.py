"""A simulated team as separate processes (``pipeline/team.py``), one per robot, over Zenoh.

This module owns :func:`run_team_processes`, which starts one process per robot on free local
TCP ports (:func:`vslam_fg.multirobot.node.run_loopback_team`), and :func:`team_node_main`,
the body of each process: map the robot's drive (``pipeline/team_sim.py``), share its map with
every peer and merge theirs.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from vslam_fg.errors import ConfigError
from vslam_fg.multirobot.exchange import ExchangeParams
from vslam_fg.multirobot.node import free_tcp_ports
from vslam_fg.pipeline.setup import (
    ReplayConfig,
    truncate,
)
from vslam_fg.pipeline.team_sim import (
    map_robot,
    team_scenario,
)
from vslam_fg.sim.scenario import Scenario


def team_node_main(args: dict[str, Any]) -> None:
    """Run one simulated robot as a process: map its drive, share over Zenoh, merge.

    The entry of a ``multiprocessing`` (spawn) child: only plain strings and numbers cross
    the process boundary. The robot is simulated with the same random streams as
    :func:`vslam_fg.sim.simulator.simulate` gives it in a one-process run, mapped through its
    own loop (:func:`map_robot`), and its final map is shared with every peer through
    :func:`vslam_fg.multirobot.node.run_node`; then it merges its own map and the replicas.

    Args:
        args: ``scenario``, ``n_robots``, ``robot`` (index), ``seed``, ``out`` (folder),
            ``listen`` / ``connect`` (Zenoh endpoints), optional ``budget_bps``, ``loss``,
            ``max_seconds``, ``max_s``, ``linger_s``.
    """
    from vslam_fg.io.tum import write_tum
    from vslam_fg.maps.storage import save_maps
    from vslam_fg.multirobot.node import NodeParams, link_counts, map_digest, run_node
    from vslam_fg.multirobot.transport import ZenohParams
    from vslam_fg.sim.scenario import load_scenario
    from vslam_fg.sim.simulator import simulate_robot

    logging.basicConfig(level=logging.WARNING)
    from vslam_fg.files import write_json

    sc = team_scenario(load_scenario(args["scenario"]), int(args["n_robots"]))
    i = int(args["robot"])
    n = len(sc.robots)
    seed = int(args["seed"])
    streams = np.random.default_rng(seed).spawn(2 * n)
    w0 = time.perf_counter()
    rd, _ = simulate_robot(sc, sc.robots[i], streams[2 * i], streams[2 * i + 1])
    if args.get("max_seconds"):
        rd = truncate(rd, float(args["max_seconds"]))
    mapping = map_robot(rd, i, ReplayConfig(), share_every_s=1e12)
    map_s = time.perf_counter() - w0
    out = Path(args["out"])
    save_maps(out / f"{rd.name}.vsfgmap", mapping.maps)
    write_tum(mapping.record.online, out / f"{rd.name}.tum")
    if mapping.record.smoothed is not None:
        write_tum(mapping.record.smoothed, out / f"{rd.name}_smoothed.tum")
    from vslam_fg.multirobot.exchange import SERIAL_115200_BPS

    params = NodeParams(
        peers=tuple(r for r in range(n) if r != i),
        zenoh=ZenohParams(
            listen=tuple(args.get("listen", ())), connect=tuple(args.get("connect", ()))
        ),
        exchange=ExchangeParams(budget_bps=float(args.get("budget_bps", SERIAL_115200_BPS))),
        max_s=float(args.get("max_s", 1800.0)),
        linger_s=float(args.get("linger_s", 5.0)),
        wait_for_peer_s=float(args.get("max_s", 1800.0)),
        min_peers=n - 1,
        loss=float(args.get("loss", 0.0)),
        seed=seed + 101 * (i + 1),
    )
    res = run_node(mapping.maps, params)
    counts = link_counts(res)
    t = time.perf_counter()
    merged = res.exchange.merged()
    merge_s = time.perf_counter() - t
    save_maps(out / f"{rd.name}_merged.vsfgmap", merged.maps)
    write_json(
        out / f"{rd.name}.json",
        {
            "robot": i,
            "name": rd.name,
            "synced": res.synced,
            "exchange_s": res.elapsed_s,
            "map_s": map_s,
            "merge_s": merge_s,
            "map_digest": map_digest(mapping.maps),
            "merged_digest": map_digest(merged.maps),
            "replicas": {str(p): map_digest(res.exchange.replica(p)) for p in res.exchange.peers},
            "landmarks": len(mapping.maps.features),
            "keyframes": len(mapping.maps.topo),
            "links": {
                str(p): {
                    **counts[str(p)],
                    "landmarks_sent": s.landmarks_sent,
                    "landmark_bytes_sent": s.landmark_bytes_sent,
                }
                for p, s in res.stats.items()
            },
        },
    )


def run_team_processes(
    scenario: str,
    n_robots: int,
    out: Path,
    *,
    seed: int,
    budget_bps: float,
    loss: float = 0.0,
    max_seconds: float | None = None,
    timeout_s: float = 3600.0,
) -> list[dict[str, Any]]:
    """Run every robot of a simulated team as its own process over Zenoh on loopback.

    Robot ``i`` listens on its own loopback port and connects to every robot before it (a
    full mesh, multicast scouting off). Each process writes its map, its trajectories, its
    merged map and a JSON summary into ``out``.

    Returns:
        The summaries, by robot.

    Raises:
        ConfigError: a process failed or timed out.
    """
    import json

    from vslam_fg.multirobot.node import run_loopback_team

    out.mkdir(parents=True, exist_ok=True)
    per_robot = [
        {
            "scenario": scenario,
            "n_robots": n_robots,
            "robot": i,
            "seed": seed,
            "out": str(out),
            "budget_bps": budget_bps,
            "loss": loss,
            "max_seconds": max_seconds,
            "max_s": timeout_s,
        }
        for i in range(n_robots)
    ]
    try:
        run_loopback_team(team_node_main, per_robot, join_s=timeout_s + 60.0, what="robot")
    except ConfigError as exc:
        raise ConfigError(f"{exc}; see {out}") from None
    sc = team_scenario(_load_scenario(scenario), n_robots)
    names = [r.name for r in sc.robots]
    return [json.loads((out / f"{nm}.json").read_text()) for nm in names]


def _load_scenario(name: str) -> Scenario:
    from vslam_fg.sim.scenario import load_scenario

    return load_scenario(name)


__all__ = [
    "free_tcp_ports",
    "run_team_processes",
    "team_node_main",
]
