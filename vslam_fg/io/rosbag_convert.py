"""Message conversions of the bag importer (:mod:`vslam_fg.io.rosbag`): stamps, planar poses,
pixels, wheel joints and odometry samples, each checked (finite, supported) with a one-line
:class:`~vslam_fg.errors.FormatError` naming the bag, the topic and the message index.

These read one deserialised ``rosbags`` message (or arrays of them) and know nothing of the
bag's storage; :mod:`vslam_fg.io.rosbag` opens the bag, picks the topics and builds the
dataset.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vslam_fg.errors import FormatError
from vslam_fg.geometry import se2
from vslam_fg.io.dataset_format import DEFAULT_LIMITS
from vslam_fg.perception.geometry_check import arc_from_increment

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
U8Array = NDArray[np.uint8]

log = logging.getLogger(__name__)

#: raw encodings accepted, and their channel count
RAW_ENCODINGS = {"mono8": 1, "8UC1": 1, "bgr8": 3, "8UC3": 3, "rgb8": 3}


#: a quaternion whose norm is below this is no rotation
MIN_QUATERNION_NORM = 1e-6


def check_finite(bag: Path, topic: str, index: int, **values: float) -> None:
    for name, v in values.items():
        if not math.isfinite(v):
            raise FormatError(
                bag, f"topic {topic}: message {index}: {name} is {v} (expected a finite number)"
            )


def stamp_ns(msg: Any) -> int:
    """Return the message's header stamp in integer ns."""
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> tuple[float, float]:
    """Return the yaw (about z) of a unit quaternion and its tilt (rad, off vertical z)."""
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    # the body z axis in the world: its angle to the world z axis
    zz = 1.0 - 2.0 * (x * x + y * y)
    return yaw, math.acos(max(-1.0, min(1.0, zz)))


def planar_pose(
    bag: Path, topic: str, index: int, pose: Any, field: str
) -> tuple[float, float, float, float]:
    """Return ``(x, y, yaw, tilt)`` of a ``geometry_msgs/msg/Pose`` (finite, a rotation)."""
    pos, q = pose.position, pose.orientation
    vals = {
        f"{field}.position.x": float(pos.x),
        f"{field}.position.y": float(pos.y),
        f"{field}.orientation.x": float(q.x),
        f"{field}.orientation.y": float(q.y),
        f"{field}.orientation.z": float(q.z),
        f"{field}.orientation.w": float(q.w),
    }
    check_finite(bag, topic, index, **vals)
    qx, qy, qz, qw = (float(q.x), float(q.y), float(q.z), float(q.w))
    if math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw) < MIN_QUATERNION_NORM:
        raise FormatError(
            bag, f"topic {topic}: message {index}: the orientation quaternion is zero (no rotation)"
        )
    yaw, tilt = yaw_from_quaternion(qx, qy, qz, qw)
    return float(pos.x), float(pos.y), yaw, tilt


def raw_pixels(bag: Path, topic: str, index: int, msg: Any) -> U8Array:
    enc = str(msg.encoding)
    if enc not in RAW_ENCODINGS:
        raise FormatError(
            bag,
            f"topic {topic}: message {index}: image encoding {enc!r} is not supported "
            f"(supported: {', '.join(RAW_ENCODINGS)})",
        )
    ch = RAW_ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if h <= 0 or w <= 0 or step < w * ch or data.size < step * h:
        raise FormatError(
            bag,
            f"topic {topic}: message {index}: {w}x{h} {enc} image with step {step} holds "
            f"{data.size} bytes (expected step >= {w * ch} and {step * h} bytes)",
        )
    rows = data[: step * h].reshape(h, step)[:, : w * ch]
    img = rows.reshape(h, w) if ch == 1 else rows.reshape(h, w, 3)
    if enc == "rgb8":
        img = img[:, :, ::-1]
    return np.ascontiguousarray(img)


def compressed_pixels(bag: Path, topic: str, index: int, msg: Any) -> U8Array:
    from vslam_fg.perception.images import decode_image

    fmt = str(msg.format).lower()
    if not any(k in fmt for k in ("jpeg", "jpg", "png")):
        raise FormatError(
            bag,
            f"topic {topic}: message {index}: compressed format {str(msg.format)!r} is not "
            "supported (expected jpeg or png)",
        )
    img = decode_image(bytes(np.asarray(msg.data, dtype=np.uint8).tobytes()))
    if img is None:
        raise FormatError(
            bag,
            f"topic {topic}: message {index}: the {fmt.split(';')[-1].strip()} data is not "
            "a decodable 8-bit gray or colour image",
        )
    return img


def stamp_order(bag: Path, topic: str, t_ns: IntArray, report: dict[str, Any]) -> IntArray:
    """Return the stable sort order of a topic's stamps; warn and count when it is not 0..N-1."""
    back = int(np.count_nonzero(np.diff(t_ns) < 0)) if t_ns.size > 1 else 0
    if back:
        log.warning(
            "%s: topic %s: %d messages are out of order by header stamp; sorted by stamp",
            bag,
            topic,
            back,
        )
        report.setdefault("sorted_topics", {})[topic] = back
    return np.argsort(t_ns, kind="stable").astype(np.int64)


def odometry_values(
    bag: Path,
    topic: str,
    t_ns: IntArray,
    index: IntArray,
    values: FloatArray,
    report: dict[str, Any],
    *,
    min_rows: int = 2,
) -> tuple[IntArray, FloatArray, IntArray]:
    """Sort pose or odometry samples by time, drop identical repeats, refuse conflicting ones."""
    order = stamp_order(bag, topic, t_ns, report)
    t, idx, vals = t_ns[order], index[order], values[order]
    if t.size > 1:
        same = np.flatnonzero(np.diff(t) == 0)
        conflict = [int(i) for i in same if not np.array_equal(vals[i], vals[i + 1])]
        if conflict:
            i = conflict[0]
            raise FormatError(
                bag,
                f"topic {topic}: messages {int(idx[i])} and {int(idx[i + 1])} have the same "
                f"stamp {int(t[i])} ns and different values (one sample per time)",
            )
        if same.size:
            log.warning("%s: topic %s: dropped %d repeated messages", bag, topic, same.size)
            report.setdefault("dropped_repeats", {})[topic] = int(same.size)
            keep = np.ones(t.size, dtype=bool)
            keep[same + 1] = False
            t, idx, vals = t[keep], idx[keep], vals[keep]
    if t.size < min_rows:
        raise FormatError(
            bag, f"topic {topic}: {t.size} message(s) in the import window (it needs {min_rows})"
        )
    return t, vals, idx


def velocity_from_poses(t_ns: IntArray, pose_xyt: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Velocity samples whose held integration passes through the poses (where arcs can).

    Args:
        t_ns: (N,) strictly increasing times.
        pose_xyt: (N, 3) planar poses.

    Returns:
        (N, 2) ``(v_mps, omega_radps)`` held from each time to the next (the last is zero),
        and (N-1,) the lateral offsets (m) no arc explains, dropped.
    """
    ds, dth, lateral = arc_from_increment(se2.between(pose_xyt[:-1], pose_xyt[1:]))
    dt = np.diff(t_ns).astype(np.float64) * 1e-9
    vw = np.column_stack([ds / dt, dth / dt])
    return np.concatenate([vw, np.zeros((1, 2))]), lateral


def check_speeds(bag: Path, topic: str, vw: FloatArray, index: IntArray) -> None:
    """Refuse a speed or yaw rate the dataset format would refuse, naming the two messages."""
    lim = DEFAULT_LIMITS
    bad = np.flatnonzero(
        (np.abs(vw[:, 0]) > lim.max_speed_mps) | (np.abs(vw[:, 1]) > lim.max_yaw_rate_radps)
    )
    if bad.size:
        i = int(bad[0])
        raise FormatError(
            bag,
            f"topic {topic}: messages {int(index[i])} to {int(index[i + 1])}: the robot moves "
            f"at {vw[i, 0]:.4g} m/s, {vw[i, 1]:.4g} rad/s (the dataset format's limits are "
            f"{lim.max_speed_mps:g} m/s and {lim.max_yaw_rate_radps:g} rad/s: a jump in the "
            "odometry?)",
        )


def image_pixels(bag: Path, topic: str, index: int, msgtype: str, msg: Any) -> tuple[U8Array, str]:
    """Return the pixels of an Image or CompressedImage message and its encoding."""
    if msgtype == "sensor_msgs/msg/Image":
        return raw_pixels(bag, topic, index, msg), str(msg.encoding)
    return compressed_pixels(bag, topic, index, msg), str(msg.format)


def wheel_angles(
    bag: Path, topic: str, index: int, msg: Any, joints: tuple[str, str]
) -> tuple[float, float]:
    """Return the positions (rad) of the named joints of a JointState message."""
    names = [str(n) for n in msg.name]
    pos = np.asarray(msg.position, dtype=np.float64).reshape(-1)
    vals: list[float] = []
    for joint in joints:
        if joint not in names:
            raise FormatError(
                bag,
                f"topic {topic}: message {index}: no joint {joint!r} (it has "
                f"{', '.join(names[:8]) or 'none'})",
            )
        j = names.index(joint)
        if j >= pos.size:
            raise FormatError(
                bag, f"topic {topic}: message {index}: joint {joint!r} has no position"
            )
        vals.append(float(pos[j]))
    check_finite(bag, topic, index, **dict(zip(joints, vals, strict=True)))
    return vals[0], vals[1]
