"""Robots share their maps' deltas under a per-link byte budget, over any transport.

Each robot runs one :class:`MapExchange`: its own :class:`~vslam_fg.maps.mapset.MapSet`
(only what it mapped itself) and, per peer, a *replica* of the peer's map built from the
peer's deltas. The team's merged map is :func:`vslam_fg.multirobot.merge.merge_maps` of the
own map and the replicas (:meth:`MapExchange.merged`).

Protocol, per link and direction (:mod:`vslam_fg.multirobot.messages`):

* The sender turns the records of its own map stamped after ``sent_upto`` into DELTA
  messages (landmarks first, then keyframe summaries; thumbnails never), numbered by
  ``seq``, and moves ``sent_upto`` to its map version. New deltas are made only when no
  earlier one is still waiting for the line, so a map that changes faster than the link
  sends its latest state, not every intermediate one.
* The receiver applies each DELTA to the replica under the map conflict rule (idempotent,
  any order: :mod:`vslam_fg.maps.delta`) and acknowledges its ``seq``: on a link per
  peer, with an ACK at its next step; on a broadcast bus, with one BUS_ACK for every peer
  at most every ``bus_ack_every_s``, so that the acks a robot sends do not grow by a
  message per peer.
* A DELTA or TARGET not acknowledged within ``resend_after_s`` of its last sending is sent
  again. So lost, duplicated or reordered messages leave the replica, in the end, equal to
  the sender's map, as a perfect link would.
* Thumbnails go only on request (THUMB_REQUEST / THUMB_REPLY, re-requested until they
  arrive), after every delta.
* Every message leaves through a token bucket of ``budget_bps`` bytes per second (default:
  a 115200-baud serial line, 8N1, 11520 B/s), in priority order: acks, targets, landmark
  deltas, keyframe deltas, thumbnail requests, thumbnail replies.

A garbled, oversized or misaddressed message is refused with one logged line (a
:class:`~vslam_fg.errors.FormatError` message) and counted; the receiver goes on.

Each robot sends only its own map, so every pair of robots that should share needs a link
(a full mesh, or Zenoh peers / a router that reaches everyone); relaying other robots'
records is not done.
"""

from __future__ import annotations

import heapq
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from vslam_fg.errors import ConfigError, FormatError
from vslam_fg.maps.delta import collect
from vslam_fg.maps.delta import merge as merge_records
from vslam_fg.maps.mapset import MapSet
from vslam_fg.maps.topological import Keyframe
from vslam_fg.multirobot.merge import MergeParams, MergeResult, merge_maps
from vslam_fg.multirobot.messages import (
    BROADCAST,
    ENVELOPE_BYTES,
    AckBody,
    Body,
    BusAckBody,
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
from vslam_fg.multirobot.transport import TokenBucket, Transport

log = logging.getLogger(__name__)

#: Bytes per second of a 115200-baud serial line with 8N1 framing (10 bits per byte).
SERIAL_115200_BPS = 115200 / 10


@dataclass(frozen=True, kw_only=True)
class ExchangeParams:
    """How a robot shares its map.

    Attributes:
        budget_bps: bytes per second each link may carry out of this robot.
        burst_bytes: the token bucket's depth, bytes (at least one message).
        message_bytes: the target size of a DELTA message, bytes (records are packed up to
            it; a keyframe with many features may make one message longer).
        max_message_bytes: incoming messages longer than this are refused.
        resend_after_s: a DELTA or TARGET not acknowledged this long after it was sent is
            sent again, seconds.
        thumb_retry_s: a thumbnail request not answered this long after it was sent is
            repeated, seconds.
        thumbs_per_reply: thumbnails per THUMB_REPLY message.
        max_receive_per_step: messages read from a link per step at most.
        bus_ack_every_s: on a bus, what came from every peer is acknowledged together in
            one BUS_ACK message at most this often, seconds (less than ``resend_after_s``);
            on a link per peer, acks go out at the next step.
    """

    budget_bps: float = SERIAL_115200_BPS
    burst_bytes: int = 2048
    message_bytes: int = 1024
    max_message_bytes: int = 64 << 10
    resend_after_s: float = 2.0
    thumb_retry_s: float = 5.0
    thumbs_per_reply: int = 1
    max_receive_per_step: int = 1000
    bus_ack_every_s: float = 0.25

    def __post_init__(self) -> None:
        if not self.budget_bps > 0:
            raise ConfigError(f"budget_bps must be > 0, got {self.budget_bps}")
        if not 0.0 <= self.bus_ack_every_s < self.resend_after_s:
            raise ConfigError(
                f"bus_ack_every_s must be in [0, resend_after_s), got {self.bus_ack_every_s}"
            )
        if self.message_bytes < 256 or self.burst_bytes < self.message_bytes:
            raise ConfigError("message_bytes must be >= 256 and burst_bytes >= message_bytes")
        if self.max_message_bytes < self.message_bytes:
            raise ConfigError("max_message_bytes must be >= message_bytes")
        if not (self.resend_after_s > 0 and self.thumb_retry_s > 0):
            raise ConfigError("resend_after_s and thumb_retry_s must be > 0")
        if self.thumbs_per_reply < 1 or self.max_receive_per_step < 1:
            raise ConfigError("thumbs_per_reply and max_receive_per_step must be >= 1")


@dataclass(frozen=True, kw_only=True)
class LinkStats:
    """What went over one link, counted by the exchange (message bytes, both directions).

    Attributes:
        peer: the peer's robot id.
        bytes_sent: bytes published to the peer.
        bytes_received: bytes received from the peer (refused ones included).
        messages_sent: messages published (resends included).
        messages_received: messages received.
        resent: messages sent again for want of an acknowledgement.
        refused: messages refused (garbled, oversized, misaddressed).
        sent_by_kind: bytes published per message kind name.
        received_by_kind: bytes received per message kind name (refused ones excluded).
        landmarks_sent: landmark records published (resends included).
        landmark_bytes_sent: bytes of the DELTA messages that carry landmarks (and landmark
            tombstones), resends included.
        landmark_messages_sent: those messages.
        unacked: reliable messages still waiting for an acknowledgement.
        queued: messages waiting for the budget.
        sent_upto: the own map version whose records are all queued or sent.
        synced: everything up to the current map version is acknowledged.
    """

    peer: int
    bytes_sent: int
    bytes_received: int
    messages_sent: int
    messages_received: int
    resent: int
    refused: int
    sent_by_kind: dict[str, int]
    received_by_kind: dict[str, int]
    landmarks_sent: int
    landmark_bytes_sent: int
    landmark_messages_sent: int
    unacked: int
    queued: int
    sent_upto: int
    synced: bool


_PRIORITY = {
    MessageKind.ACK: 0,
    MessageKind.BUS_ACK: 0,
    MessageKind.TARGET: 1,
    MessageKind.DELTA: 2,  # landmark chunks; keyframe chunks get 3
    MessageKind.THUMB_REQUEST: 4,
    MessageKind.THUMB_REPLY: 5,
}
_RELIABLE = (MessageKind.DELTA, MessageKind.TARGET)


@dataclass(kw_only=True)
class _Out:
    """One outgoing channel (private to MapExchange): a link's sending side, or the bus.

    A unicast link has its own; with a broadcast bus every peer shares one, so a delta goes
    out once for all peers and waits for each one's acknowledgement.
    """

    transport: Transport
    bucket: TokenBucket
    peers: set[int]
    receiver: int  # the envelope's receiver of a delta: the peer, or BROADCAST on a bus
    seq: int = 0
    sent_upto: int = -1
    queue: list[tuple[int, int, bytes, MessageKind, int]] = field(default_factory=list)
    unsent_deltas: int = 0
    #: seq -> (data, kind, last sent, priority, landmarks, peers still to acknowledge)
    outstanding: dict[int, tuple[bytes, MessageKind, float, int, int, set[int]]] = field(
        default_factory=dict
    )
    #: seq -> peers a queued reliable message waits for (moved to ``outstanding`` when sent)
    waiting: dict[int, set[int]] = field(default_factory=dict)
    bytes_sent: int = 0
    messages_sent: int = 0
    resent: int = 0
    landmarks_sent: int = 0
    landmark_bytes_sent: int = 0
    landmark_messages_sent: int = 0
    sent_by_kind: dict[str, int] = field(default_factory=dict)


@dataclass(kw_only=True)
class _Link:
    """Mutable state of one peer (private to MapExchange): its receiving side and replica."""

    peer: int
    out: _Out
    inbox: Transport | None  # None on a bus: messages come through the bus
    replica: MapSet
    pending_acks: list[int] = field(default_factory=list)
    wanted_thumbs: dict[int, float] = field(default_factory=dict)  # key -> last request time
    thumb_replies: list[int] = field(default_factory=list)
    seen_targets: set[int] = field(default_factory=set)
    bytes_received: int = 0
    messages_received: int = 0
    refused: int = 0
    received_by_kind: dict[str, int] = field(default_factory=dict)


class MapExchange:
    """One robot's side of the map sharing (a thin stateful shell; see the module docstring).

    Two wirings: a link per peer (:meth:`add_peer` with that link's transport: a full mesh),
    or one broadcast bus (``bus=`` at construction, then :meth:`add_peer` without a
    transport): every message goes out once on the bus and every peer hears it, so what a
    robot sends does not grow with the team; deltas are acknowledged by each peer and resent
    on the bus until all have.
    """

    def __init__(
        self,
        maps: MapSet,
        *,
        params: ExchangeParams | None = None,
        bus: Transport | None = None,
        now_s: float = 0.0,
    ) -> None:
        """Share ``maps`` (this robot's own map; its ``origin`` is the robot id).

        Args:
            maps: this robot's own map.
            params: budget and timers.
            bus: a broadcast transport (what is published reaches every peer; what is
                received comes from any peer); None: one transport per peer.
            now_s: the time the budget starts from (with a bus).
        """
        self.maps = maps
        self.robot = maps.origin
        self.params = params or ExchangeParams()
        self._links: dict[int, _Link] = {}
        self._targets: list[tuple[int, TargetBody]] = []
        self._target_id = 0
        self._bus: _Out | None = None
        self._bus_acked_s = -math.inf
        self.overheard_bytes = 0
        if bus is not None:
            p = self.params
            self._bus = _Out(
                transport=bus,
                bucket=TokenBucket(p.budget_bps, p.burst_bytes, now_s),
                peers=set(),
                receiver=BROADCAST,
            )

    # ----------------------------------------------------------------- set-up and queries
    def add_peer(
        self, peer: int, transport: Transport | None = None, *, now_s: float = 0.0
    ) -> None:
        """Link to robot ``peer``: through ``transport`` (this robot's end), or the bus."""
        if peer == self.robot or peer in self._links:
            raise ConfigError(f"robot {self.robot}: peer {peer} is this robot or already linked")
        p = self.params
        if self._bus is not None:
            if transport is not None:
                raise ConfigError(f"robot {self.robot}: on a bus, add peers without a transport")
            out = self._bus
            out.peers.add(peer)
        else:
            if transport is None:
                raise ConfigError(f"robot {self.robot}: peer {peer} needs a transport")
            out = _Out(
                transport=transport,
                bucket=TokenBucket(p.budget_bps, p.burst_bytes, now_s),
                peers={peer},
                receiver=peer,
            )
        self._links[peer] = _Link(
            peer=peer,
            out=out,
            inbox=None if self._bus is not None else transport,
            replica=MapSet(self.maps.params, origin=peer),
        )

    @property
    def peers(self) -> list[int]:
        """The linked robot ids, sorted."""
        return sorted(self._links)

    def replica(self, peer: int) -> MapSet:
        """Return this robot's copy of ``peer``'s map (thumbnails only where requested)."""
        return self._links[peer].replica

    def _outs(self) -> list[_Out]:
        if self._bus is not None:
            return [self._bus]
        return [self._links[p].out for p in sorted(self._links)]

    def synced(self, peer: int | None = None) -> bool:
        """Return True when the peer (every peer) has acknowledged the current map."""
        peers = list(self._links) if peer is None else [peer]
        v = self.maps.version
        for pr in peers:
            out = self._links[pr].out
            if out.sent_upto < v or out.unsent_deltas:
                return False
            if any(
                k is MessageKind.DELTA and pr in w for _, k, _, _, _, w in out.outstanding.values()
            ):
                return False
        return True

    def bytes_sent(self) -> int:
        """Return every byte this robot published (each bus message counted once)."""
        return sum(o.bytes_sent for o in self._outs())

    def stats(self) -> dict[int, LinkStats]:
        """Return the counts of every link.

        On a bus, the sending counts are the bus's (the same for every peer: one message
        reaches all); :meth:`bytes_sent` gives the robot's total either way.
        """
        out: dict[int, LinkStats] = {}
        for peer, lk in sorted(self._links.items()):
            o = lk.out
            out[peer] = LinkStats(
                peer=peer,
                bytes_sent=o.bytes_sent,
                bytes_received=lk.bytes_received,
                messages_sent=o.messages_sent,
                messages_received=lk.messages_received,
                resent=o.resent,
                refused=lk.refused,
                sent_by_kind=dict(o.sent_by_kind),
                received_by_kind=dict(lk.received_by_kind),
                landmarks_sent=o.landmarks_sent,
                landmark_bytes_sent=o.landmark_bytes_sent,
                landmark_messages_sent=o.landmark_messages_sent,
                unacked=sum(1 for *_, w in o.outstanding.values() if peer in w),
                queued=len(o.queue),
                sent_upto=o.sent_upto,
                synced=self.synced(peer),
            )
        return out

    def merged(
        self,
        *,
        world_T_robotframe: dict[int, ArrayLike | None] | None = None,
        params: MergeParams | None = None,
        rng: np.random.Generator | None = None,
    ) -> MergeResult:
        """Merge the own map and every replica (:func:`~vslam_fg.multirobot.merge.merge_maps`).

        Args:
            world_T_robotframe: robot id -> frame (None: unknown start); default: every
                robot maps in the world frame.
            params: merge parameters.
            rng: the alignment's draws (unknown starts).
        """
        maps = [self.maps] + [self._links[p].replica for p in self.peers]
        frames = None
        if world_T_robotframe is not None:
            frames = [world_T_robotframe.get(m.origin, np.zeros(3)) for m in maps]
        return merge_maps(maps, world_T_robotframe=frames, params=params, rng=rng)

    # ----------------------------------------------------------------- requests
    def request_thumbnails(self, peer: int, keys: Sequence[int]) -> None:
        """Ask ``peer`` for the thumbnails of keyframes ``keys`` (repeated until they arrive)."""
        lk = self._links[peer]
        for k in keys:
            lk.wanted_thumbs.setdefault(int(k), -np.inf)

    def send_target(
        self,
        peer: int,
        world_T_goal: ArrayLike,
        *,
        t_ns: int = 0,
        keyframe_key: int = -1,
    ) -> int:
        """Name a goal pose in the shared map for ``peer`` (delivered reliably); return its id."""
        self._target_id += 1
        body = TargetBody(
            target_id=self._target_id,
            t_ns=int(t_ns),
            world_T_goal=np.asarray(world_T_goal, np.float64).reshape(3),
            keyframe_key=int(keyframe_key),
        )
        self._enqueue(self._links[peer].out, peer, body, _PRIORITY[MessageKind.TARGET], {peer})
        return self._target_id

    def targets(self) -> list[tuple[int, TargetBody]]:
        """Return and forget the targets received: ``(sender, target)`` in arrival order."""
        out, self._targets = self._targets, []
        return out

    # ----------------------------------------------------------------- the step
    def step(self, now_s: float) -> None:
        """Receive everything waiting, then send what the budget allows, at time ``now_s``."""
        if self._bus is not None:
            self._receive_bus(now_s)
        else:
            for lk in self._links.values():
                self._receive(lk, now_s)
        for o in self._outs():
            self._plan_deltas(o, now_s)
        if self._bus is not None:
            self._plan_bus_acks(self._bus, now_s)
        for lk in self._links.values():
            self._plan_link(lk, now_s)
        for o in self._outs():
            self._send(o, now_s)

    def _enqueue(
        self,
        out: _Out,
        receiver: int,
        body: Body,
        priority: int,
        wait: set[int] | None = None,
        landmarks: int = 0,
    ) -> None:
        out.seq = (out.seq + 1) % 2**32
        msg = Message(sender=self.robot, receiver=receiver, seq=out.seq, body=body)
        data = encode_message(
            msg,
            appearance_bytes=self.maps.params.feature.appearance_bytes,
            max_bytes=self.params.max_message_bytes,
        )
        heapq.heappush(out.queue, (priority, out.seq, data, msg.kind, landmarks))
        if wait is not None:
            out.waiting[out.seq] = set(wait)
        if msg.kind is MessageKind.DELTA:
            out.unsent_deltas += 1

    def _plan_deltas(self, out: _Out, now_s: float) -> None:
        p = self.params
        v = self.maps.version
        if v > out.sent_upto and not out.unsent_deltas:
            payload = without_thumbnails(collect(self.maps, out.sent_upto))
            chunks = split_payload(
                payload,
                appearance_bytes=self.maps.params.feature.appearance_bytes,
                max_body_bytes=p.message_bytes - ENVELOPE_BYTES,
            )
            for c in chunks:
                body = DeltaBody(since=out.sent_upto, upto=v, payload=c)
                pri = 2 if c.landmarks.id.shape[0] or c.landmark_tombs.id.shape[0] else 3
                self._enqueue(
                    out, out.receiver, body, pri, out.peers, landmarks=int(c.landmarks.id.shape[0])
                )
            out.sent_upto = v
        for seq, (data, kind, last, pri, nlm, wait) in list(out.outstanding.items()):
            if now_s - last >= p.resend_after_s:
                del out.outstanding[seq]
                heapq.heappush(out.queue, (pri, seq, data, kind, nlm))
                out.waiting[seq] = wait
                out.resent += 1
                if kind is MessageKind.DELTA:
                    out.unsent_deltas += 1

    def _plan_bus_acks(self, bus: _Out, now_s: float) -> None:
        """Acknowledge what came from every peer in one BUS_ACK (at most every so often)."""
        if now_s - self._bus_acked_s < self.params.bus_ack_every_s:
            return
        pairs = sorted({(lk.peer, s) for lk in self._links.values() for s in lk.pending_acks})
        if not pairs:
            return
        for lk in self._links.values():
            lk.pending_acks = []
        self._bus_acked_s = now_s
        for a in range(0, len(pairs), 1024):
            chunk = np.array(pairs[a : a + 1024], np.int64)
            body = BusAckBody(peers=chunk[:, 0], seqs=chunk[:, 1])
            self._enqueue(bus, BROADCAST, body, _PRIORITY[MessageKind.BUS_ACK])

    def _plan_link(self, lk: _Link, now_s: float) -> None:
        p = self.params
        out = lk.out
        if lk.pending_acks and self._bus is None:  # on a bus: BUS_ACK (_plan_bus_acks)
            acks = sorted(set(lk.pending_acks))
            lk.pending_acks = []
            for a in range(0, len(acks), 256):
                body_a = AckBody(seqs=np.array(acks[a : a + 256], np.int64))
                self._enqueue(out, lk.peer, body_a, _PRIORITY[MessageKind.ACK])
        for k in [k for k in lk.wanted_thumbs if k in lk.replica.topo]:
            if lk.replica.topo.keyframe(k).thumbnail_jpeg:
                del lk.wanted_thumbs[k]
        due = [
            k
            for k, last in sorted(lk.wanted_thumbs.items())
            if now_s - last >= p.thumb_retry_s and k in lk.replica.topo
        ]
        if due:
            for k in due:
                lk.wanted_thumbs[k] = now_s
            for a in range(0, len(due), 64):
                body_r = ThumbRequestBody(keys=np.array(due[a : a + 64], np.int64))
                self._enqueue(out, lk.peer, body_r, _PRIORITY[MessageKind.THUMB_REQUEST])
        while lk.thumb_replies:
            keys, lk.thumb_replies = (
                lk.thumb_replies[: p.thumbs_per_reply],
                lk.thumb_replies[p.thumbs_per_reply :],
            )
            kfs = [self.maps.topo.keyframe(k) for k in keys if k in self.maps.topo]
            kfs = [kf for kf in kfs if kf.thumbnail_jpeg]
            if not kfs:
                continue
            stamps = [self.maps.topo.stamp(kf.key) for kf in kfs]
            body_t = ThumbReplyBody(
                keys=np.array([kf.key for kf in kfs], np.int64),
                versions=np.array([s[0] for s in stamps], np.int64),
                origins=np.array([s[1] for s in stamps], np.int64),
                jpegs=tuple(kf.thumbnail_jpeg for kf in kfs),
            )
            self._enqueue(out, lk.peer, body_t, _PRIORITY[MessageKind.THUMB_REPLY])

    def _send(self, out: _Out, now_s: float) -> None:
        while out.queue:
            pri, seq, data, kind, nlm = out.queue[0]
            if not out.bucket.take(len(data), now_s):
                break
            heapq.heappop(out.queue)
            out.transport.publish(data)
            out.bytes_sent += len(data)
            out.messages_sent += 1
            out.landmarks_sent += nlm
            out.sent_by_kind[kind.name] = out.sent_by_kind.get(kind.name, 0) + len(data)
            if kind is MessageKind.DELTA:
                out.unsent_deltas -= 1
                if pri == 2:
                    out.landmark_bytes_sent += len(data)
                    out.landmark_messages_sent += 1
            wait = out.waiting.pop(seq, None)
            if kind in _RELIABLE and wait:
                out.outstanding[seq] = (data, kind, now_s, pri, nlm, wait)

    def _receive(self, lk: _Link, now_s: float) -> None:
        assert lk.inbox is not None
        label = f"robot {self.robot} <- {lk.peer}"
        for _ in range(self.params.max_receive_per_step):
            data = lk.inbox.receive(0.0)
            if data is None:
                return
            lk.bytes_received += len(data)
            lk.messages_received += 1
            try:
                msg = self._decode(data, label)
                if msg.sender != lk.peer or msg.receiver not in (self.robot, BROADCAST):
                    raise FormatError(
                        label, f"message from {msg.sender} to {msg.receiver} on this link"
                    )
                self._handle(lk, msg, now_s)
            except FormatError as e:
                lk.refused += 1
                log.warning("refused: %s", e)
                continue
            k = msg.kind.name
            lk.received_by_kind[k] = lk.received_by_kind.get(k, 0) + len(data)

    def _receive_bus(self, now_s: float) -> None:
        assert self._bus is not None
        label = f"robot {self.robot} <- bus"
        for _ in range(self.params.max_receive_per_step):
            data = self._bus.transport.receive(0.0)
            if data is None:
                return
            try:
                msg = self._decode(data, label)
            except FormatError as e:
                log.warning("refused: %s", e)
                self.overheard_bytes += len(data)
                continue
            lk = self._links.get(msg.sender)
            if lk is None or msg.sender == self.robot:
                self.overheard_bytes += len(data)
                continue
            lk.bytes_received += len(data)
            lk.messages_received += 1
            if msg.receiver not in (self.robot, BROADCAST):
                continue  # addressed to another robot on the bus (its ack, its target)
            try:
                self._handle(lk, msg, now_s)
            except FormatError as e:
                lk.refused += 1
                log.warning("refused: %s", e)
                continue
            k = msg.kind.name
            lk.received_by_kind[k] = lk.received_by_kind.get(k, 0) + len(data)

    def _decode(self, data: bytes, label: str) -> Message:
        return decode_message(
            data,
            appearance_bytes=self.maps.params.feature.appearance_bytes,
            max_bytes=self.params.max_message_bytes,
            label=label,
        )

    def _handle(self, lk: _Link, msg: Message, now_s: float) -> None:
        b = msg.body
        if isinstance(b, DeltaBody):
            merge_records(lk.replica, b.payload)
            lk.replica.witness(b.upto)
            lk.pending_acks.append(msg.seq)
        elif isinstance(b, AckBody):
            self._take_acks(lk, b.seqs.tolist())
        elif isinstance(b, BusAckBody):
            self._take_acks(lk, b.seqs[b.peers == self.robot].tolist())
        elif isinstance(b, TargetBody):
            lk.pending_acks.append(msg.seq)
            if b.target_id not in lk.seen_targets:
                lk.seen_targets.add(b.target_id)
                self._targets.append((lk.peer, b))
        elif isinstance(b, ThumbRequestBody):
            for k in b.keys.tolist():
                if k not in lk.thumb_replies:
                    lk.thumb_replies.append(int(k))
        else:
            self._take_thumbnails(lk, b)

    def _take_acks(self, lk: _Link, seqs: list[int]) -> None:
        """Peer ``lk.peer`` received this robot's messages ``seqs``."""
        out = lk.out
        for s in seqs:
            ent = out.outstanding.get(int(s))
            if ent is not None:
                ent[5].discard(lk.peer)
                if not ent[5]:
                    del out.outstanding[int(s)]
            w = out.waiting.get(int(s))
            if w is not None:
                w.discard(lk.peer)

    def _take_thumbnails(self, lk: _Link, b: ThumbReplyBody) -> None:
        tp = self.maps.params.topo
        topo = lk.replica.topo
        for key, v, o, jpeg in zip(
            b.keys.tolist(), b.versions.tolist(), b.origins.tolist(), b.jpegs, strict=True
        ):
            if len(jpeg) > tp.thumb_max_bytes:
                log.warning("refused a %d-byte thumbnail of keyframe %d", len(jpeg), key)
                continue
            ver, org, state = topo.stamp(key)
            if state != 1 or (ver, org) != (v, o):
                continue  # the keyframe changed or is not here yet: ask again later
            kf = topo.keyframe(key)
            topo.upsert(
                Keyframe(
                    key=kf.key,
                    robot=kf.robot,
                    t_ns=kf.t_ns,
                    pose_xyt=kf.pose_xyt,
                    thumbnail_jpeg=jpeg,
                    uv_px=kf.uv_px,
                    landmark_id=kf.landmark_id,
                ),
                ver,
                org,
            )
            lk.wanted_thumbs.pop(key, None)
