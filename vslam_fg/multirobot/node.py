"""A robot process that shares its map with its peers over Eclipse Zenoh, in real time.

:func:`run_node` steps a :class:`~vslam_fg.multirobot.exchange.MapExchange` on the wall clock
over one :class:`~vslam_fg.multirobot.transport.ZenohSession` until every peer has
acknowledged the map and nothing has arrived for ``linger_s`` (so that the peers' last
deltas are acknowledged too), or until ``max_s``. :func:`node_main` is the entry of a
separate process (``multiprocessing`` with ``spawn``): it loads the robot's map file, runs
the node and writes a JSON summary, so nothing but plain strings and numbers crosses the
process boundary.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vslam_fg.errors import ConfigError, DeviceError
from vslam_fg.files import write_json
from vslam_fg.maps.mapset import MapSet
from vslam_fg.maps.storage import encode_maps, load_maps
from vslam_fg.multirobot.exchange import ExchangeParams, LinkStats, MapExchange
from vslam_fg.multirobot.merge import MergeResult, merge_team
from vslam_fg.multirobot.transport import LossyTransport, Transport, ZenohParams, ZenohSession

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class NodeParams:
    """A robot process.

    Attributes:
        peers: robot ids to share with.
        zenoh: the session (endpoints, scouting).
        exchange: budget and timers.
        step_s: the period of the exchange step, seconds.
        linger_s: after being synced, keep answering until nothing has been received for
            this long, seconds (longer than the exchange's ``resend_after_s``, so that a
            peer's last resends are still answered).
        max_s: stop after this long in any case, seconds (from the end of the wait for
            the peers).
        wait_for_peer_s: before sending, wait this long at most for ``min_peers`` Zenoh
            peers (what is published with nobody connected is lost and must be resent).
        min_peers: how many Zenoh peers to wait for before sending.
        bus: share on one broadcast bus (:class:`~vslam_fg.multirobot.transport.ZenohBus`:
            each message published once for every peer) instead of one link per peer.
        loss: share of the published messages to lose on purpose (a lossy link over a
            lossless transport, :class:`~vslam_fg.multirobot.transport.LossyTransport`).
        seed: seeds the loss draws.
    """

    peers: tuple[int, ...]
    zenoh: ZenohParams = field(default_factory=ZenohParams)
    exchange: ExchangeParams = field(default_factory=ExchangeParams)
    step_s: float = 0.02
    linger_s: float = 3.0
    max_s: float = 60.0
    wait_for_peer_s: float = 10.0
    min_peers: int = 1
    bus: bool = False
    loss: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.peers:
            raise ConfigError("a node needs at least one peer")
        if not 0.0 <= self.loss <= 1.0:
            raise ConfigError(f"loss must be in [0, 1], got {self.loss}")
        if self.min_peers < 0:
            raise ConfigError(f"min_peers must be >= 0, got {self.min_peers}")
        if not (self.step_s > 0 and self.linger_s >= 0 and self.max_s > 0):
            raise ConfigError("step_s and max_s must be > 0, linger_s >= 0")


@dataclass(frozen=True, kw_only=True)
class NodeResult:
    """Outcome of :func:`run_node`.

    Attributes:
        exchange: the exchange (own map and replicas).
        synced: every peer acknowledged the final map.
        elapsed_s: wall time, seconds (the wait for the peers included).
        stats: per peer, the link counts.
        waited_s: the wait for the peers, seconds.
    """

    exchange: MapExchange
    synced: bool
    elapsed_s: float
    stats: dict[int, LinkStats]
    waited_s: float = 0.0


def run_node(
    maps: MapSet,
    params: NodeParams,
    *,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    on_step: Callable[[float], None] | None = None,
    busy_until_s: float = 0.0,
) -> NodeResult:
    """Share ``maps`` with the peers over Zenoh until synced and quiet (see the module doc).

    Args:
        maps: this robot's own map.
        params: peers, endpoints, budget and timers.
        clock: the wall clock, seconds.
        sleep: waits between steps.
        on_step: called with the time since the start before every step (e.g. to grow the
            map while it is shared).
        busy_until_s: do not stop before this time (the map may still change until then).
    """
    t0 = clock()
    with ZenohSession(params.zenoh) as zs:
        rng = np.random.default_rng(params.seed)
        if params.bus:
            bus: Transport = zs.bus(maps.origin, list(params.peers))
            if params.loss > 0:
                bus = LossyTransport(bus, params.loss, rng)
            ex = MapExchange(maps, params=params.exchange, bus=bus)
            for p in params.peers:
                ex.add_peer(p)
        else:
            ex = MapExchange(maps, params=params.exchange)
            for p in params.peers:
                link: Transport = zs.link(maps.origin, p)
                if params.loss > 0:
                    link = LossyTransport(link, params.loss, rng)
                ex.add_peer(p, link, now_s=0.0)
        while zs.peers() < params.min_peers and clock() - t0 < params.wait_for_peer_s:
            sleep(params.step_s)
        t_go = clock()  # the exchange's time origin: once the peers are there
        heard = -1
        quiet_since = 0.0
        while True:
            now = clock() - t_go
            if on_step is not None:
                on_step(now)
            ex.step(now)
            n = sum(s.messages_received for s in ex.stats().values())
            if n != heard:
                heard, quiet_since = n, now
            synced = ex.synced()
            if (
                synced
                and heard > 0
                and now >= busy_until_s
                and now - quiet_since >= params.linger_s
            ):
                break
            if now >= params.max_s:
                log.warning("robot %d: stopped at max_s=%g s, synced=%s", maps.origin, now, synced)
                break
            sleep(params.step_s)
        stats = ex.stats()
    return NodeResult(
        exchange=ex, synced=synced, elapsed_s=clock() - t0, stats=stats, waited_s=t_go - t0
    )


def share_and_merge(
    maps: MapSet,
    params: NodeParams,
    *,
    unknown_starts: bool = False,
    rng: np.random.Generator | None = None,
) -> tuple[NodeResult, MergeResult]:
    """Share ``maps`` with the peers (:func:`run_node`), then merge it with their replicas.

    This is one robot of ``vslam-fg team share``: each robot of a team runs it, on its own
    machine or all on one, with the Zenoh endpoints that join them. Every robot that synced
    holds the same maps, so every robot's merge is the same map (the merge does not depend
    on the order of its inputs).

    Raises:
        DeviceError: the peers did not all acknowledge the map within ``params.max_s`` (the
            merge would miss their maps).
    """
    res = run_node(maps, params)
    if not res.synced:
        missing = [p for p in res.exchange.peers if not res.exchange.synced(p)]
        raise DeviceError(
            f"robot {maps.origin}: not synced with peer(s) {missing or list(params.peers)} "
            f"within {params.max_s:g} s (listen {list(params.zenoh.listen)}, connect "
            f"{list(params.zenoh.connect)})"
        )
    team = [maps, *(res.exchange.replica(p) for p in sorted(res.exchange.peers))]
    names = [f"robot {m.origin}" for m in team]
    merged = merge_team(team, names, unknown_starts=unknown_starts, rng=rng)
    return res, merged


def link_counts(res: NodeResult) -> dict[str, dict[str, int]]:
    """Per peer (as a string): the bytes and messages sent and received, resends, refusals."""
    return {
        str(p): {
            "bytes_sent": s.bytes_sent,
            "bytes_received": s.bytes_received,
            "messages_sent": s.messages_sent,
            "messages_received": s.messages_received,
            "resent": s.resent,
            "refused": s.refused,
        }
        for p, s in res.stats.items()
    }


def map_digest(maps: MapSet) -> str:
    """Return the SHA-256 of the map's canonical encoding (hex)."""
    return hashlib.sha256(encode_maps(maps)).hexdigest()


def node_main(args: dict[str, Any]) -> None:
    """Run one robot process: load its map, share it, write a JSON summary.

    Args:
        args: ``map`` (path of the robot's map file), ``peers`` (robot ids), ``listen`` and
            ``connect`` (Zenoh endpoints), ``out`` (the summary file), optional ``max_s``,
            ``linger_s``, ``budget_bps``.
    """
    logging.basicConfig(level=logging.WARNING)
    maps = load_maps(Path(args["map"]))
    params = NodeParams(
        peers=tuple(int(p) for p in args["peers"]),
        zenoh=ZenohParams(
            listen=tuple(args.get("listen", ())), connect=tuple(args.get("connect", ()))
        ),
        exchange=ExchangeParams(budget_bps=float(args.get("budget_bps", 115200 / 10))),
        max_s=float(args.get("max_s", 60.0)),
        linger_s=float(args.get("linger_s", 3.0)),
    )
    res = run_node(maps, params)
    write_json(
        Path(args["out"]),
        {
            "robot": maps.origin,
            "synced": res.synced,
            "elapsed_s": res.elapsed_s,
            "map_digest": map_digest(maps),
            "replicas": {
                str(p): {
                    "digest": map_digest(res.exchange.replica(p)),
                    "version": res.exchange.replica(p).version,
                }
                for p in res.exchange.peers
            },
            "links": link_counts(res),
        },
    )


def scale_node_main(args: dict[str, Any]) -> None:
    """Run one robot of the scale study as a process: grow a map, share it, merge (spawn).

    The robot's map is its territory of a corridor (:func:`~vslam_fg.multirobot.teamsim.
    corridor_robot_map`), released keyframe by keyframe over ``grow_s`` seconds while it is
    shared over Zenoh (one broadcast bus, or one link per peer); at the end the robot merges
    its map and the replicas. Writes a JSON summary to ``out``.

    Args:
        args: ``robot``, ``n_robots``, ``seed``, ``out``, ``listen``, ``connect``, optional
            ``bus`` (default True), ``budget_bps``, ``grow_s``, ``landmarks_per_robot``,
            ``keyframes_per_robot``, ``max_features``, ``max_s``.
    """
    from vslam_fg.multirobot.teamsim import corridor_robot_map, grow_map

    logging.basicConfig(level=logging.WARNING)
    i, n, seed = int(args["robot"]), int(args["n_robots"]), int(args["seed"])
    source = corridor_robot_map(
        seed,
        n,
        i,
        landmarks_per_robot=int(args.get("landmarks_per_robot", 200)),
        keyframes_per_robot=int(args.get("keyframes_per_robot", 100)),
        max_features=int(args.get("max_features", 40)),
    )
    own = MapSet(source.params, origin=i)
    n_kf = len(source.topo)
    grow_s = float(args.get("grow_s", 30.0))
    first_change: list[float] = []

    def grow(now: float) -> None:
        want = n_kf if grow_s <= 0 else min(n_kf, int(n_kf * now / grow_s) + 1)
        if want > len(own.topo):
            grow_map(own, source, want)
            first_change.append(now)

    params = NodeParams(
        peers=tuple(r for r in range(n) if r != i),
        zenoh=ZenohParams(
            listen=tuple(args.get("listen", ())), connect=tuple(args.get("connect", ()))
        ),
        exchange=ExchangeParams(budget_bps=float(args.get("budget_bps", 115200 / 10))),
        max_s=float(args.get("max_s", 600.0)),
        linger_s=float(args.get("linger_s", 3.0)),
        wait_for_peer_s=float(args.get("wait_s", 120.0)),
        min_peers=n - 1,
        bus=bool(args.get("bus", True)),
    )
    res = run_node(own, params, on_step=grow, busy_until_s=grow_s)
    t, c = time.perf_counter(), time.process_time()
    merged = res.exchange.merged()
    merge_s, merge_cpu_s = time.perf_counter() - t, time.process_time() - c
    ex = res.exchange
    write_json(
        Path(args["out"]),
        {
            "robot": i,
            "n_robots": n,
            "bus": params.bus,
            "synced": res.synced,
            "elapsed_s": res.elapsed_s,
            "waited_s": res.waited_s,
            "exchange_s": res.elapsed_s - res.waited_s,
            "grow_s": grow_s,
            "first_change_s": first_change[0] if first_change else None,
            "bytes_sent": ex.bytes_sent(),
            "bytes_received": sum(s.bytes_received for s in res.stats.values()),
            "overheard_bytes": ex.overheard_bytes,
            # on a bus every peer's stats share the one bus's resend count
            "resent": (
                sum(s.resent for s in res.stats.values())
                if not params.bus
                else max((s.resent for s in res.stats.values()), default=0)
            ),
            "merge_s": merge_s,
            "merge_cpu_s": merge_cpu_s,
            "merged_digest": map_digest(merged.maps),
            "merged_landmarks": len(merged.maps.features),
            "merged_keyframes": len(merged.maps.topo),
            "merged_arcs": int(merged.maps.topo.graph.number_of_edges()),
            "cross_arcs": merged.cross_arcs,
            "own_landmarks": len(own.features),
            "own_keyframes": len(own.topo),
            "replicas_equal_sources": all(
                ex.replica(p).features.ids.shape[0] > 0 for p in ex.peers
            ),
        },
    )


def free_tcp_ports(n: int) -> list[int]:
    """Return ``n`` distinct free TCP ports on the loopback interface."""
    import socket

    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


def run_loopback_team(
    target: Callable[[dict[str, Any]], None],
    per_robot: list[dict[str, Any]],
    *,
    join_s: float,
    what: str,
) -> None:
    """Run one spawned process per robot, joined in a full mesh of Zenoh sessions on loopback.

    Robot ``i`` gets ``listen`` on its own free loopback port and ``connect`` to every robot
    before it (multicast scouting off), added to its ``per_robot[i]`` arguments, and runs
    ``target(args)`` as process ``robot<i>``. All are joined within ``join_s`` seconds.

    Raises:
        ConfigError: a process failed or did not end in time (it is killed), naming ``what``.
    """
    import multiprocessing as mp

    ports = free_tcp_ports(len(per_robot))
    ctx = mp.get_context("spawn")
    procs = []
    for i, extra in enumerate(per_robot):
        args = {
            **extra,
            "listen": [f"tcp/127.0.0.1:{ports[i]}"],
            "connect": [f"tcp/127.0.0.1:{ports[j]}" for j in range(i)],
        }
        proc = ctx.Process(target=target, args=(args,), name=f"robot{i}")
        proc.start()
        procs.append(proc)
    t0 = time.monotonic()
    for proc in procs:
        proc.join(max(1.0, join_s - (time.monotonic() - t0)))
    failed = [proc.name for proc in procs if proc.is_alive() or proc.exitcode != 0]
    for proc in procs:
        if proc.is_alive():
            proc.kill()
    if failed:
        raise ConfigError(f"{what} process(es) {failed} failed or timed out")


def run_scale_processes(
    n_robots: int,
    out: Path,
    *,
    seed: int = 0,
    bus: bool = True,
    budget_bps: float = 115200 / 10,
    grow_s: float = 30.0,
    timeout_s: float = 900.0,
    **sizes: int,
) -> list[dict[str, Any]]:
    """Run ``n_robots`` scale-study robots as processes over Zenoh on loopback; return summaries.

    Robot ``i`` listens on a free loopback port and connects to every robot before it (a
    full mesh of sessions; multicast scouting off).

    Raises:
        ConfigError: fewer than 2 robots, or a process failed or timed out.
    """
    import json

    if n_robots < 2:
        raise ConfigError("a scale run over Zenoh needs at least 2 robots")
    out.mkdir(parents=True, exist_ok=True)
    per_robot = [
        {
            "robot": i,
            "n_robots": n_robots,
            "seed": seed,
            "out": str(out / f"robot{i}.json"),
            "bus": bus,
            "budget_bps": budget_bps,
            "grow_s": grow_s,
            "max_s": timeout_s,
            **sizes,
        }
        for i in range(n_robots)
    ]
    run_loopback_team(scale_node_main, per_robot, join_s=timeout_s + 120.0, what="scale")
    return [json.loads((out / f"robot{i}.json").read_text()) for i in range(n_robots)]
