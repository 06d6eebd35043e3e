"""Eclipse Zenoh on loopback: two processes exchange their maps' deltas, counted in bytes."""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from vslam_fg.maps.storage import save_maps
from vslam_fg.multirobot.exchange import ExchangeParams, MapExchange
from vslam_fg.multirobot.messages import AckBody, Message, encode_message
from vslam_fg.multirobot.node import NodeParams, map_digest, node_main, run_node
from vslam_fg.multirobot.transport import Transport, ZenohParams, ZenohSession

from .conftest import make_team


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _zenoh_reason() -> str:
    """Return why Zenoh cannot open a loopback session here ("" when it can)."""
    try:
        import zenoh  # noqa: F401
    except ImportError as e:
        return f"zenoh is not installed: {e}"
    try:
        with ZenohSession(ZenohParams(listen=(f"tcp/127.0.0.1:{_free_port()}",))):
            return ""
    except Exception as e:
        return f"zenoh cannot open a loopback session: {e}"


REASON = _zenoh_reason()
pytestmark = pytest.mark.skipif(bool(REASON), reason=REASON or "zenoh available")


def _maps():  # type: ignore[no-untyped-def]
    return make_team(
        np.random.default_rng(41), n_robots=2, n_landmarks=120, n_keyframes=30, max_features=30
    ).maps


def test_two_processes_exchange_their_deltas_over_zenoh(tmp_path: Path) -> None:
    a, b = _maps()
    save_maps(tmp_path / "b.vsfgmap", b)
    ep = f"tcp/127.0.0.1:{_free_port()}"
    ctx = mp.get_context("spawn")
    child = ctx.Process(
        target=node_main,
        args=(
            {
                "map": str(tmp_path / "b.vsfgmap"),
                "peers": [0],
                "connect": [ep],
                "out": str(tmp_path / "b.json"),
                "max_s": 30.0,
                "linger_s": 3.0,
            },
        ),
    )
    child.start()
    try:
        res = run_node(
            a,
            NodeParams(peers=(1,), zenoh=ZenohParams(listen=(ep,)), max_s=30.0, linger_s=3.0),
        )
    finally:
        child.join(40)
        if child.is_alive():
            child.kill()
    assert child.exitcode == 0
    got = json.loads((tmp_path / "b.json").read_text())
    assert res.synced and got["synced"]
    # each side holds the other's map, exactly
    assert res.exchange.replica(1).equals(b)
    assert got["replicas"]["0"]["digest"] == map_digest(a)
    # every byte counted on both ends; what one end sent and the other did not receive went
    # out before the link was up (or as the last acks while the other stopped): resent
    mine, theirs = res.stats[1], got["links"]["0"]
    assert mine.bytes_sent > 120 * 86 and theirs["bytes_sent"] > 120 * 86
    assert 0 < theirs["bytes_received"] <= mine.bytes_sent
    assert 0 < mine.bytes_received <= theirs["bytes_sent"]
    assert mine.messages_sent - theirs["messages_received"] <= mine.resent + 1
    assert theirs["messages_sent"] - mine.messages_received <= theirs["resent"] + 1
    assert mine.refused == 0 and theirs["refused"] == 0


def test_garbled_and_oversized_messages_over_zenoh_are_refused(
    caplog: pytest.LogCaptureFixture,
) -> None:
    a, b = _maps()
    ep = f"tcp/127.0.0.1:{_free_port()}"
    params = ExchangeParams(max_message_bytes=8192)
    with (
        ZenohSession(ZenohParams(listen=(ep,))) as za,
        ZenohSession(ZenohParams(connect=(ep,))) as zb,
    ):
        xa, xb = MapExchange(a, params=params), MapExchange(b, params=params)
        end_b: Transport = zb.link(1, 0)
        xa.add_peer(1, za.link(0, 1))
        xb.add_peer(0, end_b)
        deadline = time.monotonic() + 5
        while za.peers() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        good = encode_message(
            Message(sender=1, receiver=0, seq=1, body=AckBody(seqs=np.array([3]))),
            appearance_bytes=32,
            max_bytes=1 << 20,
        )
        bad = [good[:-2] + b"\x00\x00", b"\xff" * 9000, b"nonsense"]
        with caplog.at_level(logging.WARNING, logger="vslam_fg.multirobot.exchange"):
            time.sleep(0.3)  # let the subscriptions reach each other
            for m in bad:
                end_b.publish(m)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 20 and not (xa.synced() and xb.synced()):
                now = time.monotonic() - t0
                xa.step(now)
                xb.step(now)
                time.sleep(0.01)
        assert xa.synced() and xb.synced()
        assert xa.replica(1).equals(b) and xb.replica(0).equals(a)
        refused = [r for r in caplog.records if r.getMessage().startswith("refused: ")]
        assert len(refused) == len(bad) and xa.stats()[1].refused == len(bad)
        assert any("exceed the message limit" in r.getMessage() for r in refused)


def _host_address() -> str | None:
    """Return this machine's address on a non-loopback interface, or None."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))  # no packet is sent: this only picks the route
            addr = str(s.getsockname()[0])
    except OSError:
        return None
    return None if addr.startswith("127.") else addr


def test_team_share_commands_merge_the_same_map_as_map_merge(tmp_path: Path) -> None:
    """Two ``vslam-fg team share`` processes, joined by --listen/--connect endpoints, each
    write the merged map that ``map merge`` gives from the same two files, byte for byte.

    Robot 0 listens on this machine's non-loopback address when it has one (the endpoint a
    peer on another machine would use), else on loopback.
    """
    import subprocess
    import sys

    from vslam_fg.maps.storage import load_maps
    from vslam_fg.multirobot.merge import merge_files

    a, b = _maps()
    save_maps(tmp_path / "a.vsfgmap", a)
    save_maps(tmp_path / "b.vsfgmap", b)
    host = _host_address() or "127.0.0.1"
    with socket.socket() as s:
        s.bind((host, 0))
        port = int(s.getsockname()[1])
    ep = f"tcp/{host}:{port}"
    cmd = [sys.executable, "-m", "vslam_fg.cli.main", "team", "share"]
    procs = [
        subprocess.Popen(
            [*cmd, str(tmp_path / m), "--peers", peer, *where, "--out", str(tmp_path / out)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for m, peer, where, out in (
            ("a.vsfgmap", "1", ["--listen", ep], "a_merged.vsfgmap"),
            ("b.vsfgmap", "0", ["--connect", ep], "b_merged.vsfgmap"),
        )
    ]
    docs = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=120)
        assert p.returncode == 0, stderr
        docs.append(json.loads(stdout))
    merge_files([tmp_path / "a.vsfgmap", tmp_path / "b.vsfgmap"], tmp_path / "ref.vsfgmap")
    ref = map_digest(load_maps(tmp_path / "ref.vsfgmap"))
    for doc, name in zip(docs, ("a_merged.vsfgmap", "b_merged.vsfgmap"), strict=True):
        assert doc["synced"] and doc["merged_digest"] == ref
        assert map_digest(load_maps(tmp_path / name)) == ref
    # each robot sent at least its 120 landmarks (>= 86 B each) and counted it
    assert docs[0]["links"]["1"]["bytes_sent"] > 120 * 86
    assert docs[1]["links"]["0"]["bytes_sent"] > 120 * 86
    assert docs[0]["listen"] == [ep] and docs[1]["connect"] == [ep]
