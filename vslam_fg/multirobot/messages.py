"""The messages robots send each other: a strict, versioned, checksummed binary encoding.

Messages from other robots are untrusted: decoding never executes code (fixed ``struct``
layouts and ``numpy.frombuffer`` with fixed dtypes, never pickle), every count is checked
against the message length before any array is made, and anything that deviates is refused
with one :class:`~vslam_fg.errors.FormatError` line. The CRC-32 detects corruption on the
link; it does not authenticate the sender.

Envelope (all little-endian)::

    magic     4 bytes   b"VFGm"
    version   uint8     MESSAGE_VERSION (2; version 1 had no BUS_ACK)
    kind      uint8     MessageKind
    flags     uint16    bit 0: 32-bit landmark ids in a DELTA body; other bits 0
    sender    uint16    robot id
    receiver  uint16    robot id (BROADCAST = 65535 for every robot)
    seq       uint32    message number on the sender's link (acks name it)
    length    uint32    body bytes
    body      ``length`` bytes, by kind (below)
    crc32     uint32    zlib.crc32 of every byte before it

Bodies:

* ``DELTA`` (:class:`DeltaBody`): the sender's map records with versions in
  ``(since, upto]``: ``since int64, upto int64, appearance_bytes uint16, K T N F S uint32``,
  then landmark rows (id, xyz f4x3, cov triu f4x6, obs u4, appearance, version i8,
  origin u2), landmark tombstones (id, version, origin), keyframe summaries (key i8,
  robot u2, t_ns i8, pose f8x3, version i8, origin u2, n_features u2), their features
  (uv f4x2, landmark id) and keyframe tombstones (key, version, origin). Landmark ids are
  int32 when flag bit 0 is set, int64 otherwise. Keyframe summaries carry no thumbnail.
* ``ACK`` (:class:`AckBody`): ``n uint32, seq uint32[n]``.
* ``BUS_ACK`` (:class:`BusAckBody`): ``n uint32, peer uint16[n], seq uint32[n]``: on a
  broadcast bus, one message acknowledges what came from every peer (entry ``i``: message
  ``seq[i]`` of robot ``peer[i]``), so that acknowledging does not cost a message per peer.
* ``THUMB_REQUEST`` (:class:`ThumbRequestBody`): ``n uint32, key int64[n]``.
* ``THUMB_REPLY`` (:class:`ThumbReplyBody`): ``n uint32, key i8[n], version i8[n],
  origin u2[n], nbytes u4[n]``, then the JPEG bytes back to back.
* ``TARGET`` (:class:`TargetBody`): ``target_id u4, t_ns i8, world_T_goal f8x3,
  keyframe_key i8`` (-1: none): a goal pose in the shared map for the receiver.

A landmark costs 86 bytes with a 32-byte appearance and 32-bit ids (90 with 64-bit ids),
a keyframe summary 54 bytes plus 12 (16) per feature; a DELTA message adds 62 bytes.
"""

from __future__ import annotations

import enum
import math
import struct
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vslam_fg.errors import FormatError
from vslam_fg.maps.codec import KeyframeRecord, Payload
from vslam_fg.maps.feature_map import LandmarkRows, Tombstones
from vslam_fg.maps.topological import Keyframe

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]

MAGIC = b"VFGm"
MESSAGE_VERSION = 2
BROADCAST = 0xFFFF
FLAG_ID32 = 1
_ENV = struct.Struct("<4sBBHHHII")
_CRC = struct.Struct("<I")
_DELTA_HEAD = struct.Struct("<qqH5I")
_TARGET = struct.Struct("<Iq3dq")
_COUNT = struct.Struct("<I")
#: Bytes a message adds to its body: the envelope and the checksum.
ENVELOPE_BYTES = _ENV.size + _CRC.size
#: Bytes a DELTA message adds to its records.
DELTA_OVERHEAD_BYTES = ENVELOPE_BYTES + _DELTA_HEAD.size
_I32 = np.iinfo(np.int32)


class MessageKind(enum.IntEnum):
    """The kinds of message."""

    DELTA = 1
    ACK = 2
    THUMB_REQUEST = 3
    THUMB_REPLY = 4
    TARGET = 5
    BUS_ACK = 6


@dataclass(frozen=True, kw_only=True)
class DeltaBody:
    """Map records of the sender with versions in ``(since, upto]`` (thumbnails excluded).

    Attributes:
        since: the version the chunk's records are newer than.
        upto: the sender's map version when the chunk was made.
        payload: the records (keyframes with empty thumbnails).
    """

    since: int
    upto: int
    payload: Payload


@dataclass(frozen=True, kw_only=True)
class AckBody:
    """Sequence numbers of messages received (reliable kinds: DELTA, TARGET)."""

    seqs: IntArray


@dataclass(frozen=True, kw_only=True)
class BusAckBody:
    """On a bus: sequence numbers of messages received, each with the robot that sent it."""

    peers: IntArray
    seqs: IntArray


@dataclass(frozen=True, kw_only=True)
class ThumbRequestBody:
    """Keyframe keys whose thumbnails the sender wants."""

    keys: IntArray


@dataclass(frozen=True, kw_only=True)
class ThumbReplyBody:
    """Thumbnails of keyframes, each with the stamp of the keyframe it belongs to.

    Attributes:
        keys: (n,) keyframe keys.
        versions: (n,) their stamps' versions.
        origins: (n,) their stamps' origins.
        jpegs: n JPEG byte strings.
    """

    keys: IntArray
    versions: IntArray
    origins: IntArray
    jpegs: tuple[bytes, ...]


@dataclass(frozen=True, kw_only=True)
class TargetBody:
    """A goal pose, in the shared (world) map frame, that the sender names for the receiver.

    Attributes:
        target_id: the sender's number for this target (unique per sender).
        t_ns: when it was named.
        world_T_goal: (3,) ``(x_m, y_m, theta_rad)``.
        keyframe_key: the keyframe nearest the goal in the shared map, or -1.
    """

    target_id: int
    t_ns: int
    world_T_goal: FloatArray
    keyframe_key: int = -1


Body = DeltaBody | AckBody | BusAckBody | ThumbRequestBody | ThumbReplyBody | TargetBody

_KIND_OF: dict[type, MessageKind] = {
    DeltaBody: MessageKind.DELTA,
    AckBody: MessageKind.ACK,
    BusAckBody: MessageKind.BUS_ACK,
    ThumbRequestBody: MessageKind.THUMB_REQUEST,
    ThumbReplyBody: MessageKind.THUMB_REPLY,
    TargetBody: MessageKind.TARGET,
}


@dataclass(frozen=True, kw_only=True)
class Message:
    """One message on a link.

    Attributes:
        sender: robot id of the sender.
        receiver: robot id of the receiver (:data:`BROADCAST` for all).
        seq: the sender's message number on this link.
        body: the content.
    """

    sender: int
    receiver: int
    seq: int
    body: Body

    @property
    def kind(self) -> MessageKind:
        """The message kind, from the body."""
        return _KIND_OF[type(self.body)]


# --------------------------------------------------------------------------- encoding
def _ids_fit_32(payload: Payload) -> bool:
    parts = [payload.landmarks.id, payload.landmark_tombs.id] + [
        r.kf.landmark_id for r in payload.keyframes
    ]
    return all(
        p.shape[0] == 0 or (int(p.min()) >= _I32.min and int(p.max()) <= _I32.max) for p in parts
    )


def _b(a: Any, dtype: str) -> bytes:
    return np.ascontiguousarray(a, dtype=np.dtype(dtype)).tobytes()


def _encode_delta(body: DeltaBody, appearance_bytes: int) -> tuple[bytes, int]:
    p = body.payload
    id32 = _ids_fit_32(p)
    idt = "<i4" if id32 else "<i8"
    lm, lt, kt = p.landmarks, p.landmark_tombs, p.keyframe_tombs
    if lm.appearance.shape[1:] != (appearance_bytes,):
        raise ValueError(
            f"appearance of shape {lm.appearance.shape}, expected (K, {appearance_bytes})"
        )
    kfs = [r.kf for r in p.keyframes]
    nfeat = [kf.landmark_id.shape[0] for kf in kfs]
    if any(n > 0xFFFF for n in nfeat):
        raise ValueError("a keyframe with more than 65535 features")
    head = _DELTA_HEAD.pack(
        int(body.since),
        int(body.upto),
        appearance_bytes,
        lm.id.shape[0],
        lt.id.shape[0],
        len(kfs),
        sum(nfeat),
        kt.id.shape[0],
    )
    parts = [
        head,
        _b(lm.id, idt),
        _b(lm.xyz_m, "<f4"),
        _b(lm.cov_triu, "<f4"),
        _b(lm.obs_count, "<u4"),
        _b(lm.appearance, "|u1"),
        _b(lm.version, "<i8"),
        _b(lm.origin, "<u2"),
        _b(lt.id, idt),
        _b(lt.version, "<i8"),
        _b(lt.origin, "<u2"),
        _b([kf.key for kf in kfs], "<i8"),
        _b([kf.robot for kf in kfs], "<u2"),
        _b([kf.t_ns for kf in kfs], "<i8"),
        _b(np.array([kf.pose_xyt for kf in kfs]).reshape(-1, 3), "<f8"),
        _b([r.version for r in p.keyframes], "<i8"),
        _b([r.origin for r in p.keyframes], "<u2"),
        _b(nfeat, "<u2"),
        _b(np.concatenate([np.zeros((0, 2))] + [kf.uv_px for kf in kfs]), "<f4"),
        _b(np.concatenate([np.zeros(0, np.int64)] + [kf.landmark_id for kf in kfs]), idt),
        _b(kt.id, "<i8"),
        _b(kt.version, "<i8"),
        _b(kt.origin, "<u2"),
    ]
    return b"".join(parts), FLAG_ID32 if id32 else 0


def _encode_body(body: Body, appearance_bytes: int) -> tuple[bytes, int]:
    if isinstance(body, DeltaBody):
        return _encode_delta(body, appearance_bytes)
    if isinstance(body, AckBody):
        s = np.asarray(body.seqs, np.int64)
        return _COUNT.pack(s.shape[0]) + _b(s, "<u4"), 0
    if isinstance(body, BusAckBody):
        pr, s = np.asarray(body.peers, np.int64), np.asarray(body.seqs, np.int64)
        if pr.shape != s.shape:
            raise ValueError(f"BUS_ACK: {pr.shape[0]} peers for {s.shape[0]} seqs")
        return _COUNT.pack(s.shape[0]) + _b(pr, "<u2") + _b(s, "<u4"), 0
    if isinstance(body, ThumbRequestBody):
        k = np.asarray(body.keys, np.int64)
        return _COUNT.pack(k.shape[0]) + _b(k, "<i8"), 0
    if isinstance(body, ThumbReplyBody):
        n = len(body.jpegs)
        lens = [len(j) for j in body.jpegs]
        return (
            _COUNT.pack(n)
            + _b(body.keys, "<i8")
            + _b(body.versions, "<i8")
            + _b(body.origins, "<u2")
            + _b(lens, "<u4")
            + b"".join(body.jpegs)
        ), 0
    g = np.asarray(body.world_T_goal, np.float64).reshape(3)
    return _TARGET.pack(body.target_id, body.t_ns, *g.tolist(), body.keyframe_key), 0


def encode_message(msg: Message, *, appearance_bytes: int, max_bytes: int) -> bytes:
    """Encode a message.

    Args:
        msg: the message.
        appearance_bytes: the landmark appearance size of the maps (DELTA bodies).
        max_bytes: refuse to build a longer message.

    Returns:
        The bytes to publish.

    Raises:
        ValueError: when the message would exceed ``max_bytes`` or a field is out of range.
    """
    body, flags = _encode_body(msg.body, appearance_bytes)
    env = _ENV.pack(
        MAGIC, MESSAGE_VERSION, int(msg.kind), flags, msg.sender, msg.receiver, msg.seq, len(body)
    )
    out = env + body
    out += _CRC.pack(zlib.crc32(out))
    if len(out) > max_bytes:
        raise ValueError(f"message of {len(out)} B exceeds max_bytes={max_bytes}")
    return out


def delta_record_bytes(payload: Payload, appearance_bytes: int, id32: bool = True) -> int:
    """Return the body bytes the records of ``payload`` take in a DELTA message."""
    idb = 4 if id32 else 8
    nf = sum(int(r.kf.landmark_id.shape[0]) for r in payload.keyframes)
    return int(
        payload.landmarks.id.shape[0] * (idb + 12 + 24 + 4 + appearance_bytes + 8 + 2)
        + payload.landmark_tombs.id.shape[0] * (idb + 10)
        + len(payload.keyframes) * 54
        + nf * (8 + idb)
        + payload.keyframe_tombs.id.shape[0] * 18
    )


# --------------------------------------------------------------------------- decoding
class _Reader:
    """Reads fixed-dtype arrays off a body, checking every length first."""

    def __init__(self, data: bytes, offset: int, end: int, label: str) -> None:
        self.data, self.off, self.end, self.label = data, offset, end, label

    def take(self, dtype: str, count: int, trail: tuple[int, ...] = ()) -> NDArray[Any]:
        n = count * math.prod(trail)
        nb = n * np.dtype(dtype).itemsize
        if count < 0 or self.off + nb > self.end:
            raise FormatError(self.label, f"body too short for {count} x {dtype}{list(trail)}")
        a = np.frombuffer(self.data, dtype=np.dtype(dtype), count=n, offset=self.off)
        self.off += nb
        return a.reshape((count, *trail)).astype(np.dtype(dtype).newbyteorder("="))

    def raw(self, nbytes: int) -> bytes:
        if nbytes < 0 or self.off + nbytes > self.end:
            raise FormatError(self.label, f"body too short for {nbytes} bytes")
        out = self.data[self.off : self.off + nbytes]
        self.off += nbytes
        return bytes(out)

    def unpack(self, st: struct.Struct) -> tuple[Any, ...]:
        if self.off + st.size > self.end:
            raise FormatError(self.label, f"body too short for a {st.size}-byte header")
        out = st.unpack_from(self.data, self.off)
        self.off += st.size
        return out

    def done(self) -> None:
        if self.off != self.end:
            raise FormatError(self.label, f"{self.end - self.off} unexpected bytes after the body")


def _unique(a: NDArray[Any], what: str, label: str) -> None:
    if np.unique(a).shape[0] != a.shape[0]:
        raise FormatError(label, f"{what}: duplicate ids")


def _decode_delta(r: _Reader, flags: int, appearance_bytes: int) -> DeltaBody:
    since, upto, app, k, t, n, f, s = r.unpack(_DELTA_HEAD)
    if app != appearance_bytes:
        raise FormatError(r.label, f"appearance of {app} B, this map uses {appearance_bytes} B")
    if since < -1 or upto < 0:
        raise FormatError(r.label, f"bad version range ({since}, {upto}]")
    idt = "<i4" if flags & FLAG_ID32 else "<i8"
    # every count must fit the body before anything is allocated
    idb = 4 if flags & FLAG_ID32 else 8
    need = k * (idb + 50 + app) + t * (idb + 10) + n * 54 + f * (8 + idb) + s * 18
    if r.off + need != r.end:
        raise FormatError(r.label, f"counts need {need} body bytes, {r.end - r.off} are there")
    lm = LandmarkRows(
        id=r.take(idt, k).astype(np.int64),
        xyz_m=r.take("<f4", k, (3,)),
        cov_triu=r.take("<f4", k, (6,)),
        obs_count=r.take("<u4", k),
        appearance=r.take("|u1", k, (app,)),
        version=r.take("<i8", k),
        origin=r.take("<u2", k),
    )
    lt = Tombstones(
        id=r.take(idt, t).astype(np.int64), version=r.take("<i8", t), origin=r.take("<u2", t)
    )
    key = r.take("<i8", n)
    robot = r.take("<u2", n)
    t_ns = r.take("<i8", n)
    pose = r.take("<f8", n, (3,))
    ver = r.take("<i8", n)
    org = r.take("<u2", n)
    nfeat = r.take("<u2", n).astype(np.int64)
    uv = r.take("<f4", f, (2,))
    flm = r.take(idt, f).astype(np.int64)
    kt = Tombstones(id=r.take("<i8", s), version=r.take("<i8", s), origin=r.take("<u2", s))
    r.done()
    if int(nfeat.sum()) != f:
        raise FormatError(r.label, f"keyframes declare {int(nfeat.sum())} features, body has {f}")
    for a, what in ((lm.xyz_m, "landmark positions"), (lm.cov_triu, "covariances")):
        if not np.isfinite(a).all():
            raise FormatError(r.label, f"non-finite {what}")
    if not (np.isfinite(pose).all() and np.isfinite(uv).all()):
        raise FormatError(r.label, "non-finite keyframe poses or pixels")
    for ids, what in (
        (lm.id, "landmarks"),
        (lt.id, "landmark tombstones"),
        (key, "keyframes"),
        (kt.id, "keyframe tombstones"),
    ):
        _unique(ids, what, r.label)
    if np.intersect1d(lm.id, lt.id).shape[0] or np.intersect1d(key, kt.id).shape[0]:
        raise FormatError(r.label, "an entity is both live and a tombstone")
    for v, what in (
        (lm.version, "landmark"),
        (lt.version, "landmark tombstone"),
        (ver, "keyframe"),
        (kt.version, "keyframe tombstone"),
    ):
        if v.shape[0] and (int(v.min()) < 0 or int(v.max()) > upto):
            raise FormatError(r.label, f"{what} version outside [0, upto={upto}]")
    off = np.concatenate([[0], np.cumsum(nfeat)])
    kfs: list[KeyframeRecord] = []
    for i in range(n):
        try:
            kf = Keyframe(
                key=int(key[i]),
                robot=int(robot[i]),
                t_ns=int(t_ns[i]),
                pose_xyt=pose[i],
                uv_px=uv[off[i] : off[i + 1]],
                landmark_id=flm[off[i] : off[i + 1]],
            )
        except ValueError as e:
            raise FormatError(r.label, f"keyframe {i}: {e}") from None
        kfs.append(KeyframeRecord(kf=kf, version=int(ver[i]), origin=int(org[i])))
    return DeltaBody(
        since=int(since),
        upto=int(upto),
        payload=Payload(landmarks=lm, landmark_tombs=lt, keyframes=kfs, keyframe_tombs=kt),
    )


def _empty_rows(k: int, app: int) -> LandmarkRows:
    return LandmarkRows(
        id=np.zeros(k, np.int64),
        xyz_m=np.zeros((k, 3), np.float32),
        cov_triu=np.zeros((k, 6), np.float32),
        obs_count=np.zeros(k, np.uint32),
        appearance=np.zeros((k, app), np.uint8),
        version=np.zeros(k, np.int64),
        origin=np.zeros(k, np.uint16),
    )


def _decode_body(kind: MessageKind, r: _Reader, flags: int, appearance_bytes: int) -> Body:
    if kind is MessageKind.DELTA:
        return _decode_delta(r, flags, appearance_bytes)
    if flags:
        raise FormatError(r.label, f"unknown flags {flags:#x} for {kind.name}")
    if kind is MessageKind.TARGET:
        tid, t_ns, x, y, th, kf = r.unpack(_TARGET)
        r.done()
        if not all(math.isfinite(v) for v in (x, y, th)):
            raise FormatError(r.label, "non-finite target pose")
        return TargetBody(
            target_id=tid, t_ns=t_ns, world_T_goal=np.array([x, y, th]), keyframe_key=kf
        )
    (n,) = r.unpack(_COUNT)
    if kind is MessageKind.ACK:
        seqs = r.take("<u4", n).astype(np.int64)
        r.done()
        return AckBody(seqs=seqs)
    if kind is MessageKind.BUS_ACK:
        peers = r.take("<u2", n).astype(np.int64)
        seqs = r.take("<u4", n).astype(np.int64)
        r.done()
        return BusAckBody(peers=peers, seqs=seqs)
    if kind is MessageKind.THUMB_REQUEST:
        keys = r.take("<i8", n)
        r.done()
        return ThumbRequestBody(keys=keys)
    if r.off + n * 22 > r.end:
        raise FormatError(r.label, f"body too short for {n} thumbnails")
    keys = r.take("<i8", n)
    vers = r.take("<i8", n)
    orgs = r.take("<u2", n).astype(np.int64)
    lens = r.take("<u4", n).astype(np.int64)
    if int(lens.sum()) != r.end - r.off:
        raise FormatError(
            r.label, f"thumbnails declare {int(lens.sum())} bytes, body has {r.end - r.off}"
        )
    jpegs = tuple(r.raw(int(m)) for m in lens.tolist())
    r.done()
    _unique(keys, "thumbnails", r.label)
    return ThumbReplyBody(keys=keys, versions=vers, origins=orgs, jpegs=jpegs)


def decode_message(
    data: bytes, *, appearance_bytes: int, max_bytes: int, label: str = "<message>"
) -> Message:
    """Decode and validate one message.

    Args:
        data: the bytes received.
        appearance_bytes: the landmark appearance size of this robot's maps.
        max_bytes: refuse longer messages (checked first).
        label: names the link in errors.

    Returns:
        The message.

    Raises:
        FormatError: on any deviation (oversize, truncated, corrupted, unknown version or
            kind, inconsistent counts, non-finite numbers, duplicate ids), one line.
    """
    try:
        return _decode(bytes(data), appearance_bytes, max_bytes, label)
    except FormatError:
        raise
    except (ValueError, TypeError, IndexError, OverflowError, MemoryError, struct.error) as e:
        raise FormatError(label, f"malformed message: {e}") from None


def _decode(data: bytes, appearance_bytes: int, max_bytes: int, label: str) -> Message:
    n = len(data)
    if n > max_bytes:
        raise FormatError(label, f"{n} bytes exceed the message limit of {max_bytes} bytes")
    if n < ENVELOPE_BYTES:
        raise FormatError(label, f"truncated: {n} bytes is shorter than the envelope")
    magic, version, kind, flags, sender, receiver, seq, length = _ENV.unpack_from(data, 0)
    if magic != MAGIC:
        raise FormatError(label, "not a vslam_fg message (bad magic bytes)")
    if version != MESSAGE_VERSION:
        raise FormatError(
            label, f"unsupported message version {version} (this reader knows {MESSAGE_VERSION})"
        )
    if _ENV.size + length + _CRC.size != n:
        raise FormatError(
            label,
            f"truncated or padded: envelope declares {length} body bytes, "
            f"{n - ENVELOPE_BYTES} are there",
        )
    (crc,) = _CRC.unpack_from(data, n - _CRC.size)
    if zlib.crc32(data[: n - _CRC.size]) != crc:
        raise FormatError(label, "checksum mismatch: the message is corrupted")
    try:
        mk = MessageKind(kind)
    except ValueError:
        raise FormatError(label, f"unknown message kind {kind}") from None
    if flags & ~FLAG_ID32:
        raise FormatError(label, f"unknown flags {flags:#x}")
    r = _Reader(data, _ENV.size, n - _CRC.size, label)
    body = _decode_body(mk, r, flags, appearance_bytes)
    return Message(sender=sender, receiver=receiver, seq=seq, body=body)


# --------------------------------------------------------------------------- chunking
def split_payload(payload: Payload, *, appearance_bytes: int, max_body_bytes: int) -> list[Payload]:
    """Split records into chunks whose DELTA bodies fit ``max_body_bytes``, compact first.

    Chunks come in priority order: landmarks and landmark tombstones first, then keyframe
    summaries and keyframe tombstones, so a receiver gets the metric map before the
    topological one. A single keyframe larger than the limit gets a chunk of its own.
    Chunk sizes assume 64-bit ids (an upper bound).

    Returns:
        The chunks, each a :class:`~vslam_fg.maps.codec.Payload`; empty when there is nothing.
    """
    lm, lt, kt = payload.landmarks, payload.landmark_tombs, payload.keyframe_tombs
    room = max_body_bytes - _DELTA_HEAD.size
    lm_b, lt_b = 58 + appearance_bytes, 18
    if room < max(lm_b, lt_b, 18):
        raise ValueError(f"max_body_bytes={max_body_bytes} cannot hold one record")
    chunks: list[Payload] = []
    empty_rows = _empty_rows(0, appearance_bytes)

    def rows(sl: slice) -> LandmarkRows:
        return LandmarkRows(
            id=lm.id[sl],
            xyz_m=lm.xyz_m[sl],
            cov_triu=lm.cov_triu[sl],
            obs_count=lm.obs_count[sl],
            appearance=lm.appearance[sl],
            version=lm.version[sl],
            origin=lm.origin[sl],
        )

    def tombs(t: Tombstones, sl: slice) -> Tombstones:
        return Tombstones(id=t.id[sl], version=t.version[sl], origin=t.origin[sl])

    per = room // lm_b
    for a in range(0, lm.id.shape[0], per):
        chunks.append(
            Payload(
                landmarks=rows(slice(a, a + per)),
                landmark_tombs=Tombstones.empty(),
                keyframes=[],
                keyframe_tombs=Tombstones.empty(),
            )
        )
    per = room // lt_b
    for a in range(0, lt.id.shape[0], per):
        chunks.append(
            Payload(
                landmarks=empty_rows,
                landmark_tombs=tombs(lt, slice(a, a + per)),
                keyframes=[],
                keyframe_tombs=Tombstones.empty(),
            )
        )
    cur: list[KeyframeRecord] = []
    used = 0
    for rec in payload.keyframes:
        size = 54 + 16 * rec.kf.landmark_id.shape[0]
        if cur and used + size > room:
            chunks.append(
                Payload(
                    landmarks=empty_rows,
                    landmark_tombs=Tombstones.empty(),
                    keyframes=cur,
                    keyframe_tombs=Tombstones.empty(),
                )
            )
            cur, used = [], 0
        cur.append(rec)
        used += size
    if cur:
        chunks.append(
            Payload(
                landmarks=empty_rows,
                landmark_tombs=Tombstones.empty(),
                keyframes=cur,
                keyframe_tombs=Tombstones.empty(),
            )
        )
    per = room // 18
    for a in range(0, kt.id.shape[0], per):
        chunks.append(
            Payload(
                landmarks=empty_rows,
                landmark_tombs=Tombstones.empty(),
                keyframes=[],
                keyframe_tombs=tombs(kt, slice(a, a + per)),
            )
        )
    return chunks


def without_thumbnails(payload: Payload) -> Payload:
    """Return the records with every keyframe's thumbnail dropped (keyframe summaries)."""
    kfs = [
        KeyframeRecord(
            kf=Keyframe(
                key=r.kf.key,
                robot=r.kf.robot,
                t_ns=r.kf.t_ns,
                pose_xyt=r.kf.pose_xyt,
                uv_px=r.kf.uv_px,
                landmark_id=r.kf.landmark_id,
            ),
            version=r.version,
            origin=r.origin,
        )
        if r.kf.thumbnail_jpeg
        else r
        for r in payload.keyframes
    ]
    return Payload(
        landmarks=payload.landmarks,
        landmark_tombs=payload.landmark_tombs,
        keyframes=kfs,
        keyframe_tombs=payload.keyframe_tombs,
    )
