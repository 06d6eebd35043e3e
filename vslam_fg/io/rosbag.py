"""Importer of ROS 1 and ROS 2 bags (through ``rosbags``, no ROS install) as a vslam_fg dataset.

A ROS 1 bag is one ``.bag`` file; a ROS 2 bag is a folder holding ``metadata.yaml`` and its
SQLite (``.db3``) or MCAP (``.mcap``) storage. :func:`read_bag` reads one camera's images, its
calibration and one odometry topic, writes the images as PNG files and returns a one-robot
:class:`~vslam_fg.records.Dataset`; :func:`vslam_fg.jobs.import_bag.import_bag` writes it with
:func:`~vslam_fg.io.dataset.write_dataset` (``vslam-fg import-bag``).

Mapping onto the records (frames as in DESIGN.md):

* **Times.** Each message's ``header.stamp`` (integer ns). A topic whose stamps are all zero
  (unset: some drivers never stamp) takes the bag's receive times instead, with a warning and
  a count in the report; zero stamps before the first set one are time 0 (a simulation clock
  starts there), and a zero stamp after a set one is refused. A topic
  whose stamps are out of order is sorted by stamp (stable), with a warning and a count in
  the report. Two images at one stamp are refused; two odometry messages at one stamp are
  dropped as one when they agree and refused when they differ.
* **Images.** ``sensor_msgs/msg/Image`` in ``mono8``, ``bgr8``, ``rgb8``, ``8UC1`` or
  ``8UC3`` (other encodings are refused), or ``sensor_msgs/msg/CompressedImage`` holding a
  JPEG or a PNG. Each becomes a lossless PNG ``images/NNNNNN.png`` (gray stays gray, colour is
  stored as colour; the tracker reads them as gray). A JPEG is stored as its decoded pixels.
* **Calibration.** The first ``sensor_msgs/msg/CameraInfo`` gives ``fx = K[0]``,
  ``fy = K[4]``, ``cx = K[2]``, ``cy = K[5]`` and the image size; without a CameraInfo topic,
  the caller gives them (``--fx --fy --cx --cy``), the size coming from the first image. The
  dataset's camera is a plain pinhole, with no place for distortion: when ``D`` is not all
  zero (``plumb_bob`` or ``rational_polynomial``), **the images are undistorted** with
  ``K`` and ``D`` (OpenCV), keeping ``K`` as the camera matrix, and the report and the
  dataset's ``meta`` say so; other distortion models with a non-zero ``D`` are refused.
* **Odometry.** ``nav_msgs/msg/Odometry``: the planar pose ``(x, y, yaw)`` of each message
  (``yaw`` from the quaternion; roll and pitch are dropped and their largest value
  reported), expressed in the frame of the *first* message (the dataset's world frame is the
  robot's first odometry pose). Consecutive poses become arcs ``(ds, dtheta)`` (the lateral
  part, which no unicycle arc explains, is dropped and its largest value reported), stored
  as ``velocity`` samples ``(v, omega) = (ds, dtheta) / dt`` held until the next message
  (the last sample is zero): integrating them gives back the message poses (to rounding)
  when the robot moved along arcs. The twist fields are not used. Or
  ``sensor_msgs/msg/JointState``: the positions (rad) of the named left and right wheel
  joints, stored as ``wheel_angles`` (which need the wheel radius and the axle length).
* **Groundtruth.** None, unless a groundtruth topic is named (``nav_msgs/msg/Odometry``,
  ``geometry_msgs/msg/PoseStamped`` or ``PoseWithCovarianceStamped``, e.g. motion capture):
  its planar poses, in its own frame, sorted and checked like the odometry. The replay then
  starts every estimator at its first pose and scores against it.
* **Not written.** No features (the replay's image front end tracks the images), no
  landmarks.

Every problem is one :class:`~vslam_fg.errors.FormatError` line naming the bag (and the topic,
and the message index counted from 0 in the bag's order, where there is one): a missing topic,
a topic of another message type, an empty bag or topic, a corrupt or truncated bag, NaN or
infinite values, an unsupported encoding or distortion model, images of different sizes.
"""

from __future__ import annotations

import logging
import math
import os
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vslam_fg.errors import ConfigError, FormatError
from vslam_fg.files import atomic_write_bytes
from vslam_fg.geometry import se2
from vslam_fg.geometry.camera import CameraMount, PinholeCamera
from vslam_fg.io.dataset_format import NAME_RE, RESERVED_NAMES
from vslam_fg.io.rosbag_convert import (
    check_finite,
    check_speeds,
    image_pixels,
    odometry_values,
    planar_pose,
    stamp_ns,
    stamp_order,
    velocity_from_poses,
    wheel_angles,
)
from vslam_fg.models.unicycle import WheelParams
from vslam_fg.records import (
    Dataset,
    ImageIndex,
    OdometryStream,
    RobotCalibration,
    RobotData,
    Trajectory,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
U8Array = NDArray[np.uint8]

log = logging.getLogger(__name__)

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
ODOMETRY_TYPES = ("nav_msgs/msg/Odometry", "sensor_msgs/msg/JointState")
GROUNDTRUTH_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
)
#: the distortion models the importer can undo (OpenCV's radial-tangential model)
UNDISTORT_MODELS = ("plumb_bob", "rational_polynomial")
#: nominal wheels for Odometry topics (velocity odometry does not use them)
NOMINAL_WHEELS = WheelParams(wheel_radius_m=0.05, axle_length_m=0.3)


@dataclass(frozen=True, kw_only=True)
class BagTopics:
    """The topics of a bag to import.

    Attributes:
        image: ``sensor_msgs/msg/Image`` or ``sensor_msgs/msg/CompressedImage`` topic.
        odometry: ``nav_msgs/msg/Odometry`` or ``sensor_msgs/msg/JointState`` topic.
        camera_info: ``sensor_msgs/msg/CameraInfo`` topic (None: intrinsics given instead).
        groundtruth: optional ``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/PoseStamped`` or
            ``PoseWithCovarianceStamped`` topic of true poses (e.g. a motion-capture system).
    """

    image: str
    odometry: str
    camera_info: str | None = None
    groundtruth: str | None = None


@dataclass(frozen=True, kw_only=True)
class BagImportParams:
    """What the bag does not say.

    Attributes:
        robot: robot name of the dataset (its folder name).
        intrinsics: ``(fx, fy, cx, cy)`` in pixels, when there is no CameraInfo topic.
        left_joint: name of the left wheel joint (JointState odometry).
        right_joint: name of the right wheel joint (JointState odometry).
        wheels: wheel radius and axle length (required for JointState odometry; default:
            :data:`NOMINAL_WHEELS`, unused by the velocity odometry of Odometry topics).
        mount: where the camera sits on the robot.
        min_depth_m: the camera's closest useful depth.
        max_depth_m: the camera's farthest useful depth.
        max_seconds: import only the messages received in the first S seconds of the bag
            (bag receive time, from the bag's first message); None: all.
    """

    robot: str = "robot"
    intrinsics: tuple[float, float, float, float] | None = None
    left_joint: str | None = None
    right_joint: str | None = None
    wheels: WheelParams | None = None
    mount: CameraMount = field(default_factory=CameraMount)
    min_depth_m: float = 0.1
    max_depth_m: float = 12.0
    max_seconds: float | None = None


@dataclass(frozen=True, kw_only=True)
class BagImport:
    """What :func:`read_bag` read.

    Attributes:
        dataset: the one-robot dataset (its images under ``image_root/<robot>/``).
        report: a JSON-able account of what was read, chosen and dropped.
    """

    dataset: Dataset
    report: dict[str, Any]


def _rosbags_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    # the readers' own errors, and what a damaged record makes their parsers raise
    return (
        AnyReaderError,
        Reader1Error,
        Reader2Error,
        SerdeError,
        TypesysError,
        struct.error,
        KeyError,
        IndexError,
        ValueError,
        UnicodeDecodeError,
        EOFError,
    )


@contextmanager
def _damaged(bag: Path, what: str) -> Iterator[None]:
    """Turn the reader's errors inside the block into one FormatError line naming the bag."""
    try:
        yield
    except FormatError:
        raise
    except _rosbags_errors() as exc:
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise FormatError(
            bag, f"{what}: cannot read the bag (corrupt or truncated?): {text[:160]}"
        ) from None


def _open_reader(bag: Path) -> Any:
    """Return an (unopened) ``AnyReader`` of a ROS 1 bag file or a ROS 2 bag folder."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not os.path.lexists(bag):
        raise FormatError(bag, "no such file or folder (expected a ROS 1 .bag or a ROS 2 bag)")
    if bag.is_dir():
        if not (bag / "metadata.yaml").is_file():
            raise FormatError(
                bag, "not a ROS 2 bag: the folder has no metadata.yaml (a ROS 1 bag is a file)"
            )
    elif bag.is_file():
        if bag.suffix in (".db3", ".mcap"):
            raise FormatError(
                bag,
                f"a ROS 2 bag is a folder: give {bag.parent} (the folder holding metadata.yaml), "
                f"not its {bag.suffix} storage file",
            )
        if bag.suffix != ".bag":
            raise FormatError(
                bag,
                "expected a ROS 1 bag file named *.bag, or a ROS 2 bag folder "
                "(metadata.yaml with .db3 or .mcap storage)",
            )
    else:
        raise FormatError(bag, "expected a ROS 1 .bag file or a ROS 2 bag folder")
    with _damaged(bag, "opening"):
        # the default type store serves ROS 2 bags that embed no message definitions
        return AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))


@dataclass(frozen=True, kw_only=True)
class _CameraInfo:
    k: FloatArray
    dist: FloatArray
    model: str
    width_px: int
    height_px: int

    @property
    def distorted(self) -> bool:
        """Whether any distortion coefficient is non-zero."""
        return bool(np.any(self.dist != 0.0))


def _read_camera_info(bag: Path, reader: Any, topic: str, connections: list[Any]) -> _CameraInfo:
    with _damaged(bag, f"topic {topic}"):
        for index, (con, _t, raw) in enumerate(reader.messages(connections=connections)):
            msg = reader.deserialize(raw, con.msgtype)
            # ROS 2 names the fields k and d, ROS 1 K and D
            k = np.asarray(getattr(msg, "k", None) if hasattr(msg, "k") else msg.K, np.float64)
            dist = np.asarray(getattr(msg, "d", None) if hasattr(msg, "d") else msg.D, np.float64)
            k, dist = k.reshape(-1), dist.reshape(-1)
            if k.size != 9:
                raise FormatError(bag, f"topic {topic}: message {index}: K has {k.size} values")
            for j, v in enumerate(k):
                check_finite(bag, topic, index, **{f"K[{j}]": float(v)})
            for j, v in enumerate(dist):
                check_finite(bag, topic, index, **{f"D[{j}]": float(v)})
            return _CameraInfo(
                k=k.reshape(3, 3),
                dist=dist,
                model=str(msg.distortion_model),
                width_px=int(msg.width),
                height_px=int(msg.height),
            )
    raise FormatError(bag, f"topic {topic}: no messages")


def read_bag(
    bag: str | os.PathLike[str],
    topics: BagTopics,
    image_root: str | os.PathLike[str],
    params: BagImportParams | None = None,
) -> BagImport:
    """Read a ROS 1 or ROS 2 bag as a one-robot dataset (see the module docs).

    Args:
        bag: a ROS 1 ``.bag`` file or a ROS 2 bag folder.
        topics: the image, odometry and (optional) camera-info topics.
        image_root: the images are written as ``image_root/<robot>/images/NNNNNN.png``
            (through the atomic writer); pass the same folder to ``write_dataset``.
        params: what the bag does not say (default :class:`BagImportParams`).

    Returns:
        The dataset and the report.

    Raises:
        FormatError: one line naming the bag (and the topic, and the message) for a missing
            topic, another message type, an empty bag or topic, a damaged bag, NaN or inf, an
            unsupported encoding or distortion, images of different sizes.
        ConfigError: parameters that contradict the bag (intrinsics given twice or not at
            all, JointState odometry without joint names or wheels).
    """
    p = params if params is not None else BagImportParams()
    path = Path(bag)
    if not NAME_RE.match(p.robot) or p.robot in RESERVED_NAMES:
        raise ConfigError(
            f"robot name {p.robot!r}: expected a folder name matching {NAME_RE.pattern}"
        )
    if (topics.camera_info is None) == (p.intrinsics is None):
        raise ConfigError(
            "give the camera intrinsics either as a CameraInfo topic (--camera-info-topic) "
            "or as --fx --fy --cx --cy, not both and not neither"
        )
    reader = _open_reader(path)
    with _damaged(path, "opening"):
        reader.open()
    try:
        return _read_open(path, reader, topics, Path(image_root), p)
    finally:
        with _damaged(path, "closing"):
            reader.close()


def _connections(bag: Path, reader: Any, topic: str, allowed: tuple[str, ...]) -> list[Any]:
    if reader.message_count == 0:
        raise FormatError(bag, f"the bag is empty (no messages; asked for topic {topic})")
    cons = [c for c in reader.connections if c.topic == topic]
    if not cons:
        have = sorted({c.topic for c in reader.connections})
        shown = ", ".join(have[:8]) + (f" and {len(have) - 8} more" if len(have) > 8 else "")
        raise FormatError(bag, f"no topic {topic} in the bag (it has {shown})")
    types = sorted({c.msgtype for c in cons})
    bad = [t for t in types if t not in allowed]
    if bad:
        raise FormatError(
            bag, f"topic {topic} holds {', '.join(bad)}; expected {' or '.join(allowed)}"
        )
    if len(types) > 1:
        raise FormatError(bag, f"topic {topic} mixes message types {', '.join(types)}")
    if sum(int(c.msgcount) for c in cons) == 0:
        raise FormatError(bag, f"topic {topic}: no messages")
    return cons


@dataclass
class _Samples:
    """One topic's samples as read, in the bag's order: stamps, message indices, values."""

    t_ns: list[int] = field(default_factory=list)
    bag_t_ns: list[int] = field(default_factory=list)
    index: list[int] = field(default_factory=list)
    values: list[tuple[float, ...]] = field(default_factory=list)

    def add(self, t_ns: int, bag_t_ns: int, index: int, *values: float) -> None:
        """Append one message's sample: its header stamp, its bag time, its index, values."""
        self.t_ns.append(t_ns)
        self.bag_t_ns.append(bag_t_ns)
        self.index.append(index)
        self.values.append(values)

    def arrays(
        self, bag: Path, topic: str, width: int, report: dict[str, Any]
    ) -> tuple[IntArray, IntArray, FloatArray]:
        """Return (N,) times (:func:`_times`), (N,) message indices and (N, width) values."""
        n = len(self.t_ns)
        vals = np.asarray(self.values, dtype=np.float64) if width else np.zeros((n, 0))
        index = np.asarray(self.index, dtype=np.int64)
        t = _times(
            bag,
            topic,
            np.asarray(self.t_ns, dtype=np.int64),
            np.asarray(self.bag_t_ns, dtype=np.int64),
            index,
            report,
        )
        return t, index, vals.reshape(n, width)


def _times(
    bag: Path,
    topic: str,
    stamp_ns: IntArray,
    bag_t_ns: IntArray,
    index: IntArray,
    report: dict[str, Any],
) -> IntArray:
    """A topic's times: its header stamps, or its bag times when every stamp is zero (unset).

    Zero stamps before the first set one are kept as time 0 (a simulation clock starts
    there); a zero stamp after a set one is refused.
    """
    zero = stamp_ns == 0
    if stamp_ns.size and bool(zero.all()):
        log.warning("%s: topic %s: every header stamp is zero; using the bag time", bag, topic)
        report.setdefault("stamps_from_bag_time", {})[topic] = int(stamp_ns.size)
        return bag_t_ns
    first_set = int(np.argmax(~zero)) if stamp_ns.size else 0
    late = np.flatnonzero(zero[first_set:])
    if late.size:
        i = first_set + int(late[0])
        raise FormatError(
            bag,
            f"topic {topic}: message {int(index[i])} has a zero (unset) header stamp after set "
            "ones (a topic's stamps must be all set, or all zero to use the bag time)",
        )
    return stamp_ns


@dataclass
class _Streams:
    """What one pass over the bag's messages collected (images already written as PNG)."""

    images: _Samples = field(default_factory=_Samples)
    relpath: list[str] = field(default_factory=list)
    odometry: _Samples = field(default_factory=_Samples)
    groundtruth: _Samples = field(default_factory=_Samples)
    image_shape: tuple[int, ...] | None = None
    encodings: set[str] = field(default_factory=set)
    tilt_max_rad: float = 0.0


def _read_messages(
    bag: Path,
    reader: Any,
    topics: BagTopics,
    connections: list[Any],
    image_dir: Path,
    info: _CameraInfo | None,
    joints: tuple[str, str] | None,
    stop: int | None,
) -> _Streams:
    """One pass over the chosen topics: decode (and undistort) and write the images, collect
    the odometry and groundtruth samples."""
    from vslam_fg.perception.images import encode_png, undistort

    out = _Streams()
    counters: dict[str, int] = {}
    for con, t_bag, raw in reader.messages(connections=connections, stop=stop):
        topic = str(con.topic)
        index = counters.get(topic, 0)
        counters[topic] = index + 1
        msg = reader.deserialize(raw, con.msgtype)
        t, tb = stamp_ns(msg), int(t_bag)
        if topic == topics.image:
            img, encoding = image_pixels(bag, topic, index, str(con.msgtype), msg)
            out.encodings.add(encoding)
            if out.image_shape is None:
                out.image_shape = img.shape
            elif img.shape != out.image_shape:
                raise FormatError(
                    bag,
                    f"topic {topic}: message {index}: image of shape {img.shape}, the first "
                    f"was {out.image_shape} (one camera has one image size)",
                )
            if info is not None and info.distorted:
                img = undistort(img, info.k, info.dist)
            name = f"{len(out.relpath):06d}.png"
            atomic_write_bytes(image_dir / name, encode_png(img))
            out.relpath.append(f"images/{name}")
            out.images.add(t, tb, index)
        elif topic == topics.odometry and joints is not None:
            out.odometry.add(t, tb, index, *wheel_angles(bag, topic, index, msg, joints), 0.0)
        elif topic == topics.odometry:
            x, y, yaw, tilt = planar_pose(bag, topic, index, msg.pose.pose, "pose.pose")
            out.tilt_max_rad = max(out.tilt_max_rad, tilt)
            out.odometry.add(t, tb, index, x, y, yaw)
        else:
            is_odo = con.msgtype == "nav_msgs/msg/Odometry"
            pose_msg = msg.pose.pose if is_odo else msg.pose
            field_name = "pose.pose" if is_odo else "pose"
            x, y, yaw, _tilt = planar_pose(bag, topic, index, pose_msg, field_name)
            out.groundtruth.add(t, tb, index, x, y, yaw)
    return out


def _image_index(bag: Path, topic: str, streams: _Streams, report: dict[str, Any]) -> ImageIndex:
    """The images sorted by stamp; two images at one stamp are refused."""
    t_ns, index, _ = streams.images.arrays(bag, topic, 0, report)
    if t_ns.size == 0:
        raise FormatError(bag, f"topic {topic}: no messages in the import window")
    order = stamp_order(bag, topic, t_ns, report)
    it = t_ns[order]
    if it.size > 1 and np.any(np.diff(it) == 0):
        i = int(np.flatnonzero(np.diff(it) == 0)[0])
        raise FormatError(
            bag,
            f"topic {topic}: messages {int(index[order[i]])} and {int(index[order[i + 1]])} "
            f"have the same stamp {int(it[i])} ns (one image per time)",
        )
    return ImageIndex(t_ns=it, relpath=tuple(streams.relpath[int(i)] for i in order))


def _odometry(
    bag: Path,
    topic: str,
    streams: _Streams,
    p: BagImportParams,
    joints: bool,
    meta: dict[str, str],
    report: dict[str, Any],
) -> tuple[OdometryStream, WheelParams]:
    """The odometry stream (velocity from Odometry poses, or wheel angles) and the wheels."""
    t_ns, index, vals = streams.odometry.arrays(bag, topic, 3, report)
    if t_ns.size == 0:
        raise FormatError(bag, f"topic {topic}: no messages in the import window")
    ot, ovals, oidx = odometry_values(bag, topic, t_ns, index, vals, report)
    if joints:
        assert p.wheels is not None
        meta["odometry"] = (
            f"JointState positions of {p.right_joint} (right) and {p.left_joint} (left), rad"
        )
        report["odometry"] = {"kind": "wheel_angles", "messages": int(ot.size)}
        return OdometryStream(t_ns=ot, kind="wheel_angles", values=ovals[:, :2].copy()), p.wheels
    start = [float(v) for v in ovals[0]]
    pose = se2.between(np.broadcast_to(np.asarray(start), ovals.shape), ovals)
    values, lateral = velocity_from_poses(ot, pose)
    check_speeds(bag, topic, values, oidx)
    lat = float(np.abs(lateral).max()) if lateral.size else 0.0
    tilt_deg = math.degrees(streams.tilt_max_rad)
    meta["odometry"] = (
        "Odometry poses in the frame of the first one, differenced into arcs, as velocity "
        "samples (v, omega) held until the next message; the lateral motion is dropped "
        f"(largest {lat:.3g} m per message); roll and pitch dropped (largest tilt "
        f"{tilt_deg:.3g} deg)"
    )
    meta["odometry_start"] = (
        f"the first Odometry pose (x, y, yaw) = ({start[0]!r}, {start[1]!r}, {start[2]!r}) "
        "in the bag's odometry frame is this dataset's origin"
    )
    report["odometry"] = {
        "kind": "velocity",
        "messages": int(ot.size),
        "largest_lateral_m": lat,
        "largest_tilt_deg": tilt_deg,
        "first_pose_xyt": start,
    }
    wheels = p.wheels if p.wheels is not None else NOMINAL_WHEELS
    return OdometryStream(t_ns=ot, kind="velocity", values=values), wheels


def _groundtruth(
    bag: Path,
    topic: str,
    msgtype: str,
    streams: _Streams,
    meta: dict[str, str],
    report: dict[str, Any],
) -> Trajectory:
    t_ns, index, vals = streams.groundtruth.arrays(bag, topic, 3, report)
    if t_ns.size == 0:
        raise FormatError(bag, f"topic {topic}: no messages in the import window")
    gt, gvals, _ = odometry_values(bag, topic, t_ns, index, vals, report, min_rows=1)
    meta["groundtruth"] = (
        f"{msgtype} poses on {topic} (x, y and the yaw of the quaternion), in that topic's frame"
    )
    report["groundtruth"] = {"messages": int(gt.size), "type": msgtype}
    return Trajectory(t_ns=gt, pose_xyt=gvals)


def _camera(
    bag: Path,
    topics: BagTopics,
    info: _CameraInfo | None,
    shape: tuple[int, ...],
    p: BagImportParams,
    meta: dict[str, str],
) -> PinholeCamera:
    """The pinhole camera: CameraInfo's K (or the given intrinsics) and the images' size."""
    h, w = int(shape[0]), int(shape[1])
    if info is not None:
        if (info.width_px, info.height_px) not in ((0, 0), (w, h)):
            raise FormatError(
                bag,
                f"topic {topics.camera_info}: CameraInfo says {info.width_px}x{info.height_px}, "
                f"the images on {topics.image} are {w}x{h}",
            )
        fx, fy, cx, cy = (float(info.k[0, 0]), float(info.k[1, 1]), info.k[0, 2], info.k[1, 2])
        meta["camera"] = f"CameraInfo on {topics.camera_info} (K; image size {w}x{h})"
        if info.distorted:
            meta["undistorted"] = (
                f"the images were undistorted with CameraInfo's {info.model} D = "
                f"{[float(v) for v in info.dist]} (OpenCV), keeping K as the camera matrix"
            )
    else:
        assert p.intrinsics is not None
        fx, fy, cx, cy = p.intrinsics
        meta["camera"] = f"given intrinsics (no CameraInfo); image size {w}x{h} from the images"
    try:
        return PinholeCamera(
            fx_px=float(fx),
            fy_px=float(fy),
            cx_px=float(cx),
            cy_px=float(cy),
            width_px=w,
            height_px=h,
            min_depth_m=p.min_depth_m,
            max_depth_m=p.max_depth_m,
        )
    except ConfigError as exc:
        where = f"topic {topics.camera_info}: " if topics.camera_info else ""
        raise FormatError(bag, f"{where}impossible intrinsics: {exc}") from None


def _read_open(
    bag: Path, reader: Any, topics: BagTopics, image_root: Path, p: BagImportParams
) -> BagImport:
    img_cons = _connections(bag, reader, topics.image, IMAGE_TYPES)
    odo_cons = _connections(bag, reader, topics.odometry, ODOMETRY_TYPES)
    odo_type = str(odo_cons[0].msgtype)
    joints = odo_type == "sensor_msgs/msg/JointState"
    if joints and (p.left_joint is None or p.right_joint is None):
        raise ConfigError(
            f"topic {topics.odometry} is JointState: name the wheel joints with --left-joint "
            "and --right-joint"
        )
    if joints and p.wheels is None:
        raise ConfigError(
            f"topic {topics.odometry} is JointState: wheel angles need --wheel-radius and "
            "--axle-length"
        )
    info: _CameraInfo | None = None
    if topics.camera_info is not None:
        cons = _connections(bag, reader, topics.camera_info, (CAMERA_INFO_TYPE,))
        info = _read_camera_info(bag, reader, topics.camera_info, cons)
        if info.distorted and info.model not in UNDISTORT_MODELS:
            raise FormatError(
                bag,
                f"topic {topics.camera_info}: distortion model {info.model!r} with non-zero D "
                f"is not supported (the importer undistorts {' and '.join(UNDISTORT_MODELS)})",
            )
    gt_cons: list[Any] = []
    if topics.groundtruth is not None:
        if topics.groundtruth in (topics.image, topics.odometry):
            raise ConfigError(
                f"--groundtruth-topic {topics.groundtruth}: is also the image or odometry topic"
            )
        gt_cons = _connections(bag, reader, topics.groundtruth, GROUNDTRUTH_TYPES)
    stop = None
    if p.max_seconds is not None:
        stop = int(reader.start_time) + round(p.max_seconds * 1e9)
    names = [topics.image, topics.odometry] + ([topics.groundtruth] if gt_cons else [])
    with _damaged(bag, f"topics {', '.join(str(n) for n in names)}"):
        streams = _read_messages(
            bag,
            reader,
            topics,
            img_cons + odo_cons + gt_cons,
            image_root / p.robot / "images",
            info,
            (str(p.right_joint), str(p.left_joint)) if joints else None,
            stop,
        )

    report: dict[str, Any] = {"stamps_from_bag_time": {}}
    meta: dict[str, str] = {
        "source": "ROS bag",
        "bag": str(bag),
        "image_topic": topics.image,
        "odometry_topic": topics.odometry,
        "times": "header stamps (the bag's receive time for a topic whose stamps are all zero)",
    }
    images = _image_index(bag, topics.image, streams, report)
    odometry, wheels = _odometry(bag, topics.odometry, streams, p, joints, meta, report)
    groundtruth = None
    if topics.groundtruth is not None:
        groundtruth = _groundtruth(
            bag, topics.groundtruth, str(gt_cons[0].msgtype), streams, meta, report
        )
    assert streams.image_shape is not None
    camera = _camera(bag, topics, info, streams.image_shape, p, meta)
    meta["mount"] = (
        f"camera {p.mount.forward_m} m ahead of the axle, {p.mount.height_m} m above the floor "
        "(given, not read from the bag)"
    )
    meta["wheels"] = f"R={wheels.wheel_radius_m} m, L={wheels.axle_length_m} m" + (
        " (given)" if p.wheels is not None else " (nominal; unused by velocity odometry)"
    )
    robot = RobotData(
        name=p.robot,
        calibration=RobotCalibration(camera=camera, mount=p.mount, wheels=wheels),
        odometry=odometry,
        groundtruth=groundtruth,
        images=images,
    )
    it, ot = images.t_ns, odometry.t_ns
    report.update(
        {
            "bag": str(bag),
            "images": {
                "messages": int(it.size),
                "type": str(img_cons[0].msgtype),
                "encodings": sorted(streams.encodings),
                "size_px": [camera.width_px, camera.height_px],
                "undistorted": info is not None and info.distorted,
            },
            "camera": {
                "fx_px": camera.fx_px,
                "fy_px": camera.fy_px,
                "cx_px": camera.cx_px,
                "cy_px": camera.cy_px,
                "from": "camera_info" if info is not None else "arguments",
            },
            "span_s": float(max(it[-1], ot[-1]) - min(it[0], ot[0])) * 1e-9,
        }
    )
    report["odometry"]["type"] = odo_type
    name = bag.name[: -len(".bag")] if bag.name.endswith(".bag") else bag.name
    log.info("read bag %s: %d images, %d odometry samples", bag, it.size, ot.size)
    return BagImport(
        dataset=Dataset(name=name or "bag", robots={p.robot: robot}, meta=meta), report=report
    )
