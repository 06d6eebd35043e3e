"""The broadcast bus: one message reaches every peer, so what a robot sends does not grow
with the team; lossy, duplicating and reordering buses reach the perfect bus's map."""

from __future__ import annotations

import numpy as np
import pytest

from vslam_fg.errors import ConfigError
from vslam_fg.maps.storage import encode_maps
from vslam_fg.multirobot.exchange import ExchangeParams, MapExchange
from vslam_fg.multirobot.teamsim import corridor_robot_map, full_mesh, grow_map, run_until_synced
from vslam_fg.multirobot.transport import LossyTransport, SimClock, SimLinkParams, SimNetwork

SIZES = {"landmarks_per_robot": 60, "keyframes_per_robot": 30, "max_features": 20}


def _bus_team(n: int, link: SimLinkParams, seed: int = 1) -> list[MapExchange]:
    maps = [corridor_robot_map(0, n, i, **SIZES) for i in range(n)]
    clock = SimClock()
    net = SimNetwork(rng=np.random.default_rng(seed), clock=clock, params=link)
    ends = net.bus(list(range(n)))
    ex = []
    for i, m in enumerate(maps):
        x = MapExchange(m, params=ExchangeParams(), bus=ends[i])
        for j in range(n):
            if j != i:
                x.add_peer(j)
        ex.append(x)
    assert run_until_synced(ex, clock, dt_s=0.05, max_s=600.0) < 600.0
    return ex


@pytest.mark.parametrize(
    "link",
    [
        SimLinkParams(loss=0.3, line_bps=11520.0),
        SimLinkParams(duplicate=0.3, reorder=0.3, line_bps=11520.0),
    ],
    ids=["lossy", "dup-reorder"],
)
def test_an_impaired_bus_reaches_the_perfect_bus_map(link: SimLinkParams) -> None:
    perfect = _bus_team(3, SimLinkParams(line_bps=11520.0))
    impaired = _bus_team(3, link)
    ref = encode_maps(perfect[0].merged().maps)
    for x in impaired:
        assert encode_maps(x.merged().maps) == ref
        for p in x.peers:
            src = next(y for y in impaired if y.robot == p).maps
            assert x.replica(p).features.equals(src.features)


def test_bytes_sent_per_robot_do_not_grow_with_the_team_on_a_bus() -> None:
    link = SimLinkParams(line_bps=11520.0)
    sent_bus = {n: np.mean([x.bytes_sent() for x in _bus_team(n, link)]) for n in (2, 4)}
    # the same maps over one link per peer: every robot sends its map once per peer
    sent_mesh = {}
    for n in (2, 4):
        maps = [corridor_robot_map(0, n, i, **SIZES) for i in range(n)]
        clock = SimClock()
        net = SimNetwork(rng=np.random.default_rng(1), clock=clock, params=link)
        ex, _ = full_mesh(maps, net)
        run_until_synced(ex, clock, dt_s=0.05)
        sent_mesh[n] = np.mean([x.bytes_sent() for x in ex])
    # the map goes out once, and one BUS_ACK acknowledges every peer's messages
    assert sent_bus[4] < 1.3 * sent_bus[2]
    assert sent_mesh[4] > 2.5 * sent_mesh[2]


def test_on_a_bus_the_bytes_per_own_landmark_do_not_grow_with_the_team() -> None:
    """What a robot sends, per landmark of its own map, is flat from 2 to 6 robots (the
    corridor's inner robots map more landmarks than the two at its ends, so the bytes per
    robot are compared per own landmark), and no per-peer ACK goes out (measured: 149.3 and
    147.2 B per own landmark, a ratio of 0.986; before BUS_ACK the acks grew by a message
    per peer)."""
    link = SimLinkParams(line_bps=11520.0)
    per_lm = {}
    for n in (2, 6):
        ex = _bus_team(n, link)
        per_lm[n] = np.mean([x.bytes_sent() / len(x.maps.features) for x in ex])
        if n == 6:
            for x in ex:
                st = next(iter(x.stats().values()))
                assert st.sent_by_kind.get("ACK", 0) == 0  # no per-peer acks on a bus
                assert st.sent_by_kind["BUS_ACK"] > 0
    # tolerance: 5 % (measured ratio in the docstring)
    assert per_lm[6] <= 1.05 * per_lm[2]


def test_a_map_growing_while_shared_arrives_whole() -> None:
    n = 2
    src = [corridor_robot_map(0, n, i, **SIZES) for i in range(n)]
    own = [type(m)(m.params, origin=m.origin) for m in src]
    clock = SimClock()
    net = SimNetwork(
        rng=np.random.default_rng(5), clock=clock, params=SimLinkParams(loss=0.3, line_bps=11520.0)
    )
    ends = net.bus([0, 1])
    ex = [MapExchange(own[i], bus=ends[i]) for i in range(n)]
    ex[0].add_peer(1)
    ex[1].add_peer(0)

    def grow(t: float) -> None:
        for o, s in zip(own, src, strict=True):
            grow_map(o, s, int(t * 3) + 1)

    assert run_until_synced(ex, clock, on_step=grow, busy_until_s=12.0, max_s=600.0) < 600.0
    for i in range(n):
        assert len(own[i].topo) == len(src[i].topo)
        assert ex[1 - i].replica(i).topo.equals(own[i].topo)


def test_bus_wiring_is_checked_and_lossy_transport_counts() -> None:
    m = corridor_robot_map(0, 2, 0, **SIZES)
    clock = SimClock()
    net = SimNetwork(rng=np.random.default_rng(0), clock=clock)
    a, b = net.link(0, 1)
    x = MapExchange(m, bus=net.bus([0, 1])[0])
    with pytest.raises(ConfigError, match="without a transport"):
        x.add_peer(1, a)
    with pytest.raises(ConfigError, match="needs a transport"):
        MapExchange(m).add_peer(1)
    lossy = LossyTransport(a, 0.5, np.random.default_rng(0))
    for _ in range(200):
        lossy.publish(b"x" * 10)
    c = lossy.counters
    assert c.messages_sent == 200 and 60 < c.dropped < 140
    assert c.bytes_sent == 2000
    got = 0
    while b.receive() is not None:
        got += 1
    assert got == 200 - c.dropped
