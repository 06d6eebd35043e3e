"""Message encoding: round trips of every kind, strict refusal of anything malformed."""

from __future__ import annotations

import numpy as np
import pytest

from vslam_fg.errors import FormatError
from vslam_fg.maps.delta import collect, merge
from vslam_fg.maps.info import synthetic_maps
from vslam_fg.maps.mapset import MapSet
from vslam_fg.multirobot.messages import (
    DELTA_OVERHEAD_BYTES,
    ENVELOPE_BYTES,
    AckBody,
    DeltaBody,
    Message,
    MessageKind,
    TargetBody,
    ThumbReplyBody,
    ThumbRequestBody,
    decode_message,
    encode_message,
    split_payload,
    without_thumbnails,
)

A = 32
LIMIT = 1 << 20


@pytest.fixture
def maps() -> MapSet:
    m = synthetic_maps(
        np.random.default_rng(3), n_landmarks=60, n_keyframes=12, max_features=20, loops=1
    )
    m.remove_landmarks([1000, 1001])
    m.remove_keyframes([3])
    return m


def _round(msg: Message) -> Message:
    data = encode_message(msg, appearance_bytes=A, max_bytes=LIMIT)
    return decode_message(data, appearance_bytes=A, max_bytes=LIMIT)


def test_delta_chunks_rebuild_the_map(maps: MapSet) -> None:
    payload = without_thumbnails(collect(maps, -1))
    chunks = split_payload(payload, appearance_bytes=A, max_body_bytes=1000)
    assert len(chunks) > 3
    # compact content first: every landmark chunk comes before every keyframe chunk
    kinds = [0 if c.landmarks.id.shape[0] or c.landmark_tombs.id.shape[0] else 1 for c in chunks]
    assert kinds == sorted(kinds)
    replica = MapSet(maps.params, origin=maps.origin)
    for i, c in enumerate(reversed(chunks)):  # any order
        msg = Message(
            sender=1, receiver=2, seq=i, body=DeltaBody(since=-1, upto=maps.version, payload=c)
        )
        data = encode_message(msg, appearance_bytes=A, max_bytes=LIMIT)
        assert len(data) <= 1000 + ENVELOPE_BYTES
        back = decode_message(data, appearance_bytes=A, max_bytes=LIMIT)
        assert back.kind is MessageKind.DELTA and back.seq == i and back.sender == 1
        assert isinstance(back.body, DeltaBody)
        merge(replica, back.body.payload)
    replica.witness(maps.version)
    assert replica.equals(maps)


def test_landmark_bytes_and_64_bit_ids(maps: MapSet) -> None:
    rows = collect(maps, -1).landmarks
    k = rows.id.shape[0]
    pl = collect(maps, -1)
    only = type(pl)(
        landmarks=rows,
        landmark_tombs=pl.landmark_tombs.empty(),
        keyframes=[],
        keyframe_tombs=pl.keyframe_tombs.empty(),
    )
    msg = Message(
        sender=1, receiver=2, seq=0, body=DeltaBody(since=-1, upto=maps.version, payload=only)
    )
    n = len(encode_message(msg, appearance_bytes=A, max_bytes=LIMIT))
    assert n == DELTA_OVERHEAD_BYTES + k * (4 + 50 + A)  # 86 B per landmark with int32 ids
    big = type(rows)(**{**rows.__dict__, "id": rows.id + (1 << 40)})
    msg = Message(
        sender=1,
        receiver=2,
        seq=0,
        body=DeltaBody(
            since=-1,
            upto=maps.version,
            payload=type(pl)(
                landmarks=big,
                landmark_tombs=pl.landmark_tombs.empty(),
                keyframes=[],
                keyframe_tombs=pl.keyframe_tombs.empty(),
            ),
        ),
    )
    back = _round(msg)
    assert isinstance(back.body, DeltaBody)
    assert np.array_equal(back.body.payload.landmarks.id, big.id)


def test_small_kinds_round_trip() -> None:
    ack = _round(
        Message(sender=3, receiver=4, seq=9, body=AckBody(seqs=np.array([1, 5, 2**32 - 1])))
    )
    assert isinstance(ack.body, AckBody) and ack.body.seqs.tolist() == [1, 5, 2**32 - 1]
    req = _round(
        Message(sender=3, receiver=4, seq=10, body=ThumbRequestBody(keys=np.array([7, -1])))
    )
    assert isinstance(req.body, ThumbRequestBody) and req.body.keys.tolist() == [7, -1]
    rep = _round(
        Message(
            sender=3,
            receiver=4,
            seq=11,
            body=ThumbReplyBody(
                keys=np.array([7, 8]),
                versions=np.array([3, 4]),
                origins=np.array([3, 3]),
                jpegs=(b"\xff\xd8abc", b""),
            ),
        )
    )
    assert isinstance(rep.body, ThumbReplyBody) and rep.body.jpegs == (b"\xff\xd8abc", b"")
    tgt = _round(
        Message(
            sender=3,
            receiver=4,
            seq=12,
            body=TargetBody(
                target_id=2, t_ns=5, world_T_goal=np.array([1.0, -2.0, 0.5]), keyframe_key=42
            ),
        )
    )
    assert isinstance(tgt.body, TargetBody)
    assert tgt.body.world_T_goal.tolist() == [1.0, -2.0, 0.5] and tgt.body.keyframe_key == 42


def test_garbled_truncated_oversized_and_foreign_messages_are_refused(maps: MapSet) -> None:
    pl = without_thumbnails(collect(maps, -1))
    msg = Message(
        sender=1, receiver=2, seq=0, body=DeltaBody(since=-1, upto=maps.version, payload=pl)
    )
    data = encode_message(msg, appearance_bytes=A, max_bytes=LIMIT)
    with pytest.raises(FormatError, match="exceed the message limit"):
        decode_message(data, appearance_bytes=A, max_bytes=len(data) - 1)
    with pytest.raises(FormatError, match="appearance"):
        decode_message(data, appearance_bytes=16, max_bytes=LIMIT)
    with pytest.raises(ValueError, match="exceeds max_bytes"):
        encode_message(msg, appearance_bytes=A, max_bytes=100)
    rng = np.random.default_rng(0)
    for _ in range(300):  # random corruption: always one FormatError line, never a crash
        bad = bytearray(data)
        how = rng.integers(0, 3)
        if how == 0:
            for i in rng.integers(0, len(bad), rng.integers(1, 4)):
                bad[i] ^= int(rng.integers(1, 256))
        elif how == 1:
            bad = bad[: int(rng.integers(0, len(bad)))]
        else:
            bad += bytes(rng.integers(0, 256, int(rng.integers(1, 9)), dtype=np.uint8))
        with pytest.raises(FormatError) as e:
            decode_message(bytes(bad), appearance_bytes=A, max_bytes=LIMIT, label="link 1")
        assert "\n" not in str(e.value) and str(e.value).startswith("link 1: ")
    for junk, what in ((b"", "truncated"), (b"GET / HTTP/1.1\r\n\r\n" * 3, "magic")):
        with pytest.raises(FormatError, match=what):
            decode_message(junk, appearance_bytes=A, max_bytes=LIMIT)


def test_unknown_version_and_kind_are_refused() -> None:
    import struct
    import zlib

    data = bytearray(
        encode_message(
            Message(sender=1, receiver=2, seq=0, body=AckBody(seqs=np.array([1]))),
            appearance_bytes=A,
            max_bytes=LIMIT,
        )
    )

    def resigned(b: bytearray) -> bytes:
        body = bytes(b[:-4])
        return body + struct.pack("<I", zlib.crc32(body))

    for version in (1, 3):  # version 1 had no BUS_ACK; 3 is from the future
        other = bytearray(data)
        other[4] = version
        with pytest.raises(FormatError, match=f"unsupported message version {version}"):
            decode_message(resigned(other), appearance_bytes=A, max_bytes=LIMIT)
    k9 = bytearray(data)
    k9[5] = 9
    with pytest.raises(FormatError, match="unknown message kind 9"):
        decode_message(resigned(k9), appearance_bytes=A, max_bytes=LIMIT)
    # a well-signed message whose counts lie about the body
    lie = bytearray(data)
    lie[20:24] = struct.pack("<I", 1000)
    with pytest.raises(FormatError, match="too short"):
        decode_message(resigned(lie), appearance_bytes=A, max_bytes=LIMIT)
