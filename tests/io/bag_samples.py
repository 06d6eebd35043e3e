"""Small ROS 1 and ROS 2 bags written with rosbags itself, and the answers they hold.

:func:`write_sample_bag` writes a short drive: a unicycle driving arcs (so that its Odometry
poses are exactly what velocity odometry integrates back to), textured synthetic images, a
CameraInfo, Odometry and wheel JointStates. It returns the :class:`BagTruth` the import must
reproduce. ``tests/io/conftest.py`` registers this module as ``bag_samples``; the CLI tests
load it by path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from vslam_fg.geometry import se2
from vslam_fg.models.unicycle import WheelParams, integrate, unicycle_to_wheels

BagFormat = Literal["ros1", "db3", "mcap"]
ImageKind = Literal["mono8", "bgr8", "rgb8", "jpeg", "png"]

IMAGE_TOPIC = "/camera/image_raw"
INFO_TOPIC = "/camera/camera_info"
ODOM_TOPIC = "/odom"
JOINT_TOPIC = "/joint_states"
GROUNDTRUTH_TOPIC = "/mocap/pose"
#: the groundtruth's frame: map_T_odom (the Odometry frame seen from the motion capture)
MAP_T_ODOM = (0.2, -0.1, 0.3)
RIGHT_JOINT = "wheel_right_joint"
LEFT_JOINT = "wheel_left_joint"
WHEELS = WheelParams(wheel_radius_m=0.033, axle_length_m=0.16)
#: fx, fy, cx, cy of the sample camera
K_PX = (300.0, 310.0, 80.5, 60.25)
WIDTH_PX, HEIGHT_PX = 160, 120
#: the bag records each message this long after its stamp
LATENCY_NS = 1_500_000
#: the first stamp of the drive (a realistic epoch time)
T0_NS = 1_700_000_000_123_456_789


@dataclass
class BagTruth:
    """What a sample bag holds.

    Attributes:
        image_t_ns: (K,) image stamps, in time order.
        images: K images as the dataset must store them ((H, W) gray or (H, W, 3) BGR);
            for JPEG, the pixels before compression.
        odom_t_ns: (N,) Odometry stamps, in time order.
        odom_pose_xyt: (N, 3) the Odometry poses in the bag's odometry frame.
        wheel_rl_rad: (N, 2) the accumulated right and left wheel angles of the JointStates.
        start_xyt: the first pose.
        groundtruth_xyt: (N, 3) the groundtruth poses (at the odometry stamps), ``map_T_robot``.
    """

    image_t_ns: NDArray[np.int64]
    images: list[NDArray[np.uint8]]
    odom_t_ns: NDArray[np.int64]
    odom_pose_xyt: NDArray[np.float64]
    wheel_rl_rad: NDArray[np.float64]
    start_xyt: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    groundtruth_xyt: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))


def drive(
    n: int, dt_ns: int, start_xyt: tuple[float, float, float]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A unicycle driving arcs of varying speed and turn rate: (n, 3) poses, (n-1, 2) (ds, dth)."""
    k = np.arange(n - 1)
    dt = dt_ns * 1e-9
    v = 0.3 + 0.1 * np.sin(0.3 * k)
    w = 0.6 * np.sin(0.2 * k + 0.5)
    poses = [np.asarray(start_xyt, dtype=np.float64)]
    for i in range(n - 1):
        poses.append(integrate(poses[-1], v[i], w[i], dt))
    return np.stack(poses), np.column_stack([v * dt, w * dt])


def texture(rng: np.random.Generator, h: int, w: int, colour: bool) -> NDArray[np.uint8]:
    """A blocky random texture (corners the tracker can follow), uint8; colour as tinted grey."""
    small = rng.uniform(0, 255, size=(h // 8 + 2, w // 8 + 2))
    big = np.kron(small, np.ones((8, 8)))[:h, :w]
    grey = np.clip(big + rng.normal(0, 2, size=big.shape), 0, 255)
    if not colour:
        return grey.astype(np.uint8)
    tint = np.array([0.6, 0.8, 1.0])  # B, G, R gains: a warm, low-chroma colour image
    return np.clip(grey[:, :, None] * tint + 20.0, 0, 255).astype(np.uint8)


def frames(n: int, seed: int, colour: bool) -> list[NDArray[np.uint8]]:
    """n images of a texture sliding sideways, (H, W) or (H, W, 3) BGR."""
    rng = np.random.default_rng(seed)
    base = texture(rng, HEIGHT_PX, WIDTH_PX + 4 * n, colour)
    return [np.ascontiguousarray(base[:, 4 * i : 4 * i + WIDTH_PX]) for i in range(n)]


def _quaternion_z(yaw: float) -> tuple[float, float, float, float]:
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


class Messages:
    """Builds messages of one type store (ROS 1 headers have ``seq``, CameraInfo ``K``)."""

    def __init__(self, ros1: bool) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = ros1
        self.ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        self.t = self.ts.types

    def header(self, t_ns: int, frame: str, seq: int) -> Any:
        stamp = self.t["builtin_interfaces/msg/Time"](
            sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000
        )
        if self.ros1:
            return self.t["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame)
        return self.t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def image(self, t_ns: int, seq: int, img: NDArray[np.uint8], kind: ImageKind) -> Any:
        import cv2

        hdr = self.header(t_ns, "camera", seq)
        if kind in ("jpeg", "png"):
            ok, buf = cv2.imencode(".jpg" if kind == "jpeg" else ".png", img)
            assert ok
            return self.t["sensor_msgs/msg/CompressedImage"](
                header=hdr, format=kind, data=np.asarray(buf, dtype=np.uint8).reshape(-1)
            )
        pix = img[:, :, ::-1] if kind == "rgb8" else img
        ch = 1 if pix.ndim == 2 else 3
        # a row stride with 8 bytes of padding, as some drivers send
        step = pix.shape[1] * ch + 8
        rows = np.zeros((pix.shape[0], step), dtype=np.uint8)
        rows[:, : pix.shape[1] * ch] = pix.reshape(pix.shape[0], -1)
        return self.t["sensor_msgs/msg/Image"](
            header=hdr,
            height=pix.shape[0],
            width=pix.shape[1],
            encoding=kind,
            is_bigendian=0,
            step=step,
            data=rows.reshape(-1),
        )

    def camera_info(self, t_ns: int, seq: int, dist: list[float]) -> Any:
        fx, fy, cx, cy = K_PX
        k = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64)
        r = np.eye(3).reshape(-1)
        pm = np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64)
        roi = self.t["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        names = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
        arrays = dict(zip(names, (np.asarray(dist, dtype=np.float64), k, r, pm), strict=True))
        return self.t["sensor_msgs/msg/CameraInfo"](
            header=self.header(t_ns, "camera", seq),
            height=HEIGHT_PX,
            width=WIDTH_PX,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **arrays,
        )

    def odometry(self, t_ns: int, seq: int, pose: NDArray[np.float64]) -> Any:
        g = self.t
        qx, qy, qz, qw = _quaternion_z(float(pose[2]))
        p = g["geometry_msgs/msg/Pose"](
            position=g["geometry_msgs/msg/Point"](x=float(pose[0]), y=float(pose[1]), z=0.0),
            orientation=g["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        )
        zero = g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        return g["nav_msgs/msg/Odometry"](
            header=self.header(t_ns, "odom", seq),
            child_frame_id="base_link",
            pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=np.zeros(36)),
            twist=g["geometry_msgs/msg/TwistWithCovariance"](
                twist=g["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                covariance=np.zeros(36),
            ),
        )

    def pose_stamped(self, t_ns: int, seq: int, pose: NDArray[np.float64]) -> Any:
        g = self.t
        qx, qy, qz, qw = _quaternion_z(float(pose[2]))
        return g["geometry_msgs/msg/PoseStamped"](
            header=self.header(t_ns, "map", seq),
            pose=g["geometry_msgs/msg/Pose"](
                position=g["geometry_msgs/msg/Point"](x=float(pose[0]), y=float(pose[1]), z=0.0),
                orientation=g["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
            ),
        )

    def joints(self, t_ns: int, seq: int, right: float, left: float) -> Any:
        return self.t["sensor_msgs/msg/JointState"](
            header=self.header(t_ns, "", seq),
            name=["caster_joint", LEFT_JOINT, RIGHT_JOINT],
            position=np.array([0.0, left, right]),
            velocity=np.zeros(3),
            effort=np.zeros(3),
        )

    def serialize(self, msg: Any) -> bytes:
        typ = msg.__msgtype__
        return bytes(
            self.ts.serialize_ros1(msg, typ) if self.ros1 else self.ts.serialize_cdr(msg, typ)
        )


def write_sample_bag(
    path: Path,
    *,
    fmt: BagFormat = "ros1",
    image: ImageKind = "mono8",
    n_images: int = 6,
    odom_per_image: int = 4,
    camera_info: bool = True,
    distortion: list[float] | None = None,
    shuffle_odometry: bool = False,
    nan_odometry_at: int | None = None,
    groundtruth: bool = False,
    zero_joint_stamps: bool = False,
    zero_joint_stamp_at: int | None = None,
    jump_odometry_at: int | None = None,
    seed: int = 0,
) -> BagTruth:
    """Write a sample bag (a .bag file for ros1, a folder for db3 and mcap); return its truth.

    The images come at 10 Hz, Odometry and JointState ``odom_per_image`` times faster (at
    every image time too), all stamped ``T0_NS`` onwards; each message is recorded
    ``LATENCY_NS`` after its stamp.

    Args:
        path: the bag (``x.bag`` for ros1, a new folder otherwise).
        fmt: ROS 1, or ROS 2 with SQLite or MCAP storage.
        image: the raw encoding, or ``jpeg``/``png`` for CompressedImage.
        n_images: number of images.
        odom_per_image: odometry messages per image.
        camera_info: write a CameraInfo topic.
        distortion: the CameraInfo's D (default five zeros).
        shuffle_odometry: swap two odometry messages' order in the bag (stamps unchanged).
        nan_odometry_at: put NaN in the x of this odometry message (bag order).
        groundtruth: write PoseStamped groundtruth (``MAP_T_ODOM`` times the Odometry poses).
        zero_joint_stamps: leave the JointStates' header stamps zero (some drivers do).
        zero_joint_stamp_at: leave only this JointState's stamp zero.
        jump_odometry_at: move the Odometry poses 5 m ahead from this message on (a jump).
        seed: seed of the images.
    """
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    ros1 = fmt == "ros1"
    m = Messages(ros1)
    colour = image in ("bgr8", "rgb8", "jpeg")
    imgs = frames(n_images, seed, colour)
    img_dt = 100_000_000
    odo_dt = img_dt // odom_per_image
    assert odo_dt * odom_per_image == img_dt, "odometry at every image time"
    n_odo = (n_images - 1) * odom_per_image + 1
    img_t = T0_NS + img_dt * np.arange(n_images, dtype=np.int64)
    odo_t = T0_NS + odo_dt * np.arange(n_odo, dtype=np.int64)
    start = (1.5, -0.7, 2.8)
    poses, arcs = drive(n_odo, odo_dt, start)
    gt = se2.compose(np.broadcast_to(np.asarray(MAP_T_ODOM), poses.shape), poses)
    # wheel angles that drive the same arcs
    dr, dl = unicycle_to_wheels(WHEELS, arcs[:, 0], arcs[:, 1])
    wheels = np.concatenate([np.zeros((1, 2)), np.cumsum(np.column_stack([dr, dl]), axis=0)])
    wheels += np.array([10.0, -3.0])

    # (receive time, topic, message); a message is recorded LATENCY_NS after its stamp
    events: list[tuple[int, str, Any]] = []
    for i, t in enumerate(img_t):
        events.append((int(t) + LATENCY_NS, IMAGE_TOPIC, m.image(int(t), i, imgs[i], image)))
        if camera_info:
            dist = distortion if distortion is not None else [0.0] * 5
            events.append((int(t) + LATENCY_NS, INFO_TOPIC, m.camera_info(int(t), i, dist)))
    odo_msgs = []
    for i, t in enumerate(odo_t):
        pose = poses[i].copy()
        if nan_odometry_at == i:
            pose[0] = math.nan
        if jump_odometry_at is not None and i >= jump_odometry_at:
            pose[:2] += 5.0 * np.array([math.cos(pose[2]), math.sin(pose[2])])
        odo_msgs.append(m.odometry(int(t), i, pose))
        t_joint = 0 if zero_joint_stamps or zero_joint_stamp_at == i else int(t)
        events.append((int(t) + LATENCY_NS, JOINT_TOPIC, m.joints(t_joint, i, *wheels[i])))
        if groundtruth:
            events.append(
                (int(t) + LATENCY_NS, GROUNDTRUTH_TOPIC, m.pose_stamped(int(t), i, gt[i]))
            )
    if shuffle_odometry:
        # messages 3 and 4 recorded in swapped order: their stamps go backwards in the bag
        odo_msgs[3], odo_msgs[4] = odo_msgs[4], odo_msgs[3]
    events += [
        (int(t) + LATENCY_NS, ODOM_TOPIC, msg) for t, msg in zip(odo_t, odo_msgs, strict=True)
    ]
    events.sort(key=lambda e: e[0])
    types = {
        IMAGE_TOPIC: (
            "sensor_msgs/msg/CompressedImage"
            if image in ("jpeg", "png")
            else "sensor_msgs/msg/Image"
        ),
        INFO_TOPIC: "sensor_msgs/msg/CameraInfo",
        ODOM_TOPIC: "nav_msgs/msg/Odometry",
        JOINT_TOPIC: "sensor_msgs/msg/JointState",
        GROUNDTRUTH_TOPIC: "geometry_msgs/msg/PoseStamped",
    }
    if ros1:
        w1 = Writer1(path)
        w1.open()
        writer: Any = w1
    else:
        plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
        w2 = Writer2(path, version=9, storage_plugin=plugin)
        w2.open()
        writer = w2
    cons: dict[str, Any] = {}
    try:
        for topic, typ in types.items():
            if (topic == INFO_TOPIC and not camera_info) or (
                topic == GROUNDTRUTH_TOPIC and not groundtruth
            ):
                continue
            cons[topic] = writer.add_connection(topic, typ, typestore=m.ts)
        for t_recv, topic, msg in events:
            writer.write(cons[topic], t_recv, m.serialize(msg))
    finally:
        writer.close()
    return BagTruth(
        image_t_ns=img_t,
        images=imgs,
        odom_t_ns=odo_t,
        odom_pose_xyt=poses,
        wheel_rl_rad=wheels,
        start_xyt=np.asarray(start, dtype=np.float64),
        groundtruth_xyt=gt,
    )


def write_dataset_bag(folder: Path, robot: str, path: Path, *, fmt: BagFormat = "mcap") -> int:
    """Write one robot of a dataset folder as a bag; return the number of messages.

    Topics: ``/cam/image`` (Image, mono8 or bgr8 from the PNGs), ``/cam/info`` (CameraInfo,
    no distortion), ``/joints`` (JointState ``wl``/``wr``, the wheel_angles odometry) and
    ``/truth`` (PoseStamped groundtruth); each message recorded 1 ms after its stamp.
    """
    import cv2
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    from vslam_fg.io.dataset import read_dataset

    r = read_dataset(folder).robots[robot]
    cam = r.calibration.camera
    assert cam is not None and r.images is not None and r.groundtruth is not None
    assert r.odometry.kind == "wheel_angles"
    m = Messages(fmt == "ros1")
    events: list[tuple[int, str, Any]] = []
    k = np.array([cam.fx_px, 0, cam.cx_px, 0, cam.fy_px, cam.cy_px, 0, 0, 1.0])
    for i, (t, rel) in enumerate(zip(r.images.t_ns.tolist(), r.images.relpath, strict=True)):
        img = cv2.imread(str(Path(folder) / robot / rel), cv2.IMREAD_UNCHANGED)
        kind: ImageKind = "mono8" if img.ndim == 2 else "bgr8"
        events.append((t, "/cam/image", m.image(t, i, img, kind)))
        info = m.camera_info(t, i, [0.0] * 5)
        setattr(info, "K" if m.ros1 else "k", k)
        info.width, info.height = cam.width_px, cam.height_px
        events.append((t, "/cam/info", info))
    for i, (t, (wr, wl)) in enumerate(
        zip(r.odometry.t_ns.tolist(), r.odometry.values, strict=True)
    ):
        js = m.joints(t, i, float(wr), float(wl))
        js.name = ["caster", "wl", "wr"]
        events.append((t, "/joints", js))
    for i, (t, pose) in enumerate(
        zip(r.groundtruth.t_ns.tolist(), r.groundtruth.pose_xyt, strict=True)
    ):
        events.append((t, "/truth", m.pose_stamped(t, i, pose)))
    events.sort(key=lambda e: e[0])
    types = {
        "/cam/image": "sensor_msgs/msg/Image",
        "/cam/info": "sensor_msgs/msg/CameraInfo",
        "/joints": "sensor_msgs/msg/JointState",
        "/truth": "geometry_msgs/msg/PoseStamped",
    }
    if fmt == "ros1":
        writer: Any = Writer1(path)
    else:
        plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
    writer.open()
    try:
        cons = {
            topic: writer.add_connection(topic, typ, typestore=m.ts) for topic, typ in types.items()
        }
        for t, topic, msg in events:
            writer.write(cons[topic], t + 1_000_000, m.serialize(msg))
    finally:
        writer.close()
    return len(events)
