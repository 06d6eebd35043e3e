"""The ROS bag importer against bags written by rosbags itself, with known answers.

Each bag holds a unicycle driving arcs (``bag_samples.drive``), textured images, a CameraInfo,
Odometry and wheel JointStates. The import must give back the images (pixel for pixel, JPEG
within a tolerance), the stamps to the nanosecond, the intrinsics exactly and the Odometry
poses (integrated back from the velocity samples) to rounding.
"""

from __future__ import annotations

import logging
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
from bag_samples import (
    GROUNDTRUTH_TOPIC,
    IMAGE_TOPIC,
    INFO_TOPIC,
    JOINT_TOPIC,
    K_PX,
    LATENCY_NS,
    LEFT_JOINT,
    ODOM_TOPIC,
    RIGHT_JOINT,
    WHEELS,
    BagTruth,
    write_sample_bag,
)

from vslam_fg.errors import ConfigError, FormatError
from vslam_fg.geometry import se2
from vslam_fg.io.dataset import read_dataset
from vslam_fg.io.rosbag import BagImportParams, BagTopics
from vslam_fg.io.rosbag_convert import raw_pixels, velocity_from_poses, yaw_from_quaternion
from vslam_fg.jobs.import_bag import import_bag
from vslam_fg.records import RobotData
from vslam_fg.sim.render_images import dead_reckoning

#: Odometry poses integrated back from the velocity samples, m and rad
POSE_TOL = 1e-9
#: mean absolute difference of a JPEG-compressed sample image (OpenCV's quality 95) to its
#: source, grey levels (measured 2.4 for the tinted colour images, 1.1 for grey)
JPEG_MEAN_TOL = 3.0

TOPICS = BagTopics(image=IMAGE_TOPIC, odometry=ODOM_TOPIC, camera_info=INFO_TOPIC)


def _bag(tmp_path: Path, fmt: str) -> Path:
    return tmp_path / ("in.bag" if fmt == "ros1" else "in_bag")


def _robot(out: Path) -> RobotData:
    return read_dataset(out).robots["robot"]


def _relative(truth: BagTruth) -> np.ndarray:
    p = truth.odom_pose_xyt
    return se2.between(np.broadcast_to(p[0], p.shape), p)


def _pose_error(a: np.ndarray, b: np.ndarray) -> float:
    d = np.asarray(a - b, dtype=np.float64)
    d[:, 2] = se2.wrap_angle(d[:, 2])
    return float(np.abs(d).max())


def _stored_images(out: Path, robot: RobotData) -> list[np.ndarray]:
    assert robot.images is not None
    return [
        cv2.imread(str(out / "robot" / rel), cv2.IMREAD_UNCHANGED) for rel in robot.images.relpath
    ]


@pytest.mark.parametrize(
    ("fmt", "image"),
    [
        ("ros1", "mono8"),
        ("ros1", "rgb8"),
        ("db3", "bgr8"),
        ("db3", "jpeg"),
        ("mcap", "png"),
        ("mcap", "mono8"),
    ],
)
def test_round_trip_images_stamps_intrinsics_odometry(fmt: str, image: str, tmp_path: Path) -> None:
    bag = _bag(tmp_path, fmt)
    truth = write_sample_bag(bag, fmt=fmt, image=image)  # type: ignore[arg-type]
    out = tmp_path / "ds"
    doc = import_bag(bag, out, TOPICS)
    assert doc["dataset"] == str(out)
    robot = _robot(out)
    # images: count, stamps to the ns, pixels
    assert robot.images is not None
    np.testing.assert_array_equal(robot.images.t_ns, truth.image_t_ns)
    stored = _stored_images(out, robot)
    assert len(stored) == len(truth.images) == 6
    for got, want in zip(stored, truth.images, strict=True):
        assert got.shape == want.shape
        if image == "jpeg":
            diff = np.abs(got.astype(np.float64) - want.astype(np.float64))
            assert diff.mean() < JPEG_MEAN_TOL
            # exactly the pixels the JPEG in the bag decodes to
            _ok, buf = cv2.imencode(".jpg", want)
            np.testing.assert_array_equal(got, cv2.imdecode(buf, cv2.IMREAD_UNCHANGED))
        else:
            np.testing.assert_array_equal(got, want)
    # intrinsics
    cam = robot.calibration.camera
    assert cam is not None
    assert (cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px) == K_PX
    assert (cam.width_px, cam.height_px) == (160, 120)
    # odometry: the stamps, and the poses integrated back (in the first pose's frame)
    assert robot.odometry.kind == "velocity"
    np.testing.assert_array_equal(robot.odometry.t_ns, truth.odom_t_ns)
    back = dead_reckoning(robot)
    np.testing.assert_array_equal(back.t_ns, truth.odom_t_ns)
    assert _pose_error(back.pose_xyt, _relative(truth)) < POSE_TOL
    assert doc["odometry"]["first_pose_xyt"] == pytest.approx(list(truth.start_xyt), abs=0)
    assert robot.groundtruth is None and robot.features is None


def test_joint_state_gives_wheel_angles_and_the_same_drive(tmp_path: Path) -> None:
    bag = _bag(tmp_path, "db3")
    truth = write_sample_bag(bag, fmt="db3")
    out = tmp_path / "ds"
    params = BagImportParams(left_joint=LEFT_JOINT, right_joint=RIGHT_JOINT, wheels=WHEELS)
    topics = BagTopics(image=IMAGE_TOPIC, odometry=JOINT_TOPIC, camera_info=INFO_TOPIC)
    doc = import_bag(bag, out, topics, params)
    robot = _robot(out)
    assert doc["odometry_kind"] == robot.odometry.kind == "wheel_angles"
    np.testing.assert_array_equal(robot.odometry.t_ns, truth.odom_t_ns)
    # stored with repr: bit-exact
    np.testing.assert_array_equal(robot.odometry.values, truth.wheel_rl_rad)
    assert robot.calibration.wheels == WHEELS
    back = dead_reckoning(robot)
    assert _pose_error(back.pose_xyt, _relative(truth)) < POSE_TOL


def test_joint_state_needs_joint_names_and_wheels(tmp_path: Path) -> None:
    bag = _bag(tmp_path, "ros1")
    write_sample_bag(bag, fmt="ros1")
    topics = BagTopics(image=IMAGE_TOPIC, odometry=JOINT_TOPIC, camera_info=INFO_TOPIC)
    with pytest.raises(ConfigError, match="--left-joint"):
        import_bag(bag, tmp_path / "a", topics, BagImportParams(wheels=WHEELS))
    with pytest.raises(ConfigError, match="--wheel-radius"):
        import_bag(bag, tmp_path / "b", topics, BagImportParams(left_joint="l", right_joint="r"))
    with pytest.raises(FormatError, match=r"message 0: no joint 'nope'"):
        import_bag(
            bag,
            tmp_path / "c",
            topics,
            BagImportParams(left_joint="nope", right_joint=RIGHT_JOINT, wheels=WHEELS),
        )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.bag"]


def test_out_of_order_odometry_is_sorted_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    bag = _bag(tmp_path, "ros1")
    truth = write_sample_bag(bag, fmt="ros1", shuffle_odometry=True)
    with caplog.at_level(logging.WARNING, logger="vslam_fg.io.rosbag"):
        doc = import_bag(bag, tmp_path / "ds", TOPICS)
    assert doc["sorted_topics"] == {ODOM_TOPIC: 1}
    assert any("out of order" in r.getMessage() for r in caplog.records)
    robot = _robot(tmp_path / "ds")
    np.testing.assert_array_equal(robot.odometry.t_ns, truth.odom_t_ns)
    assert _pose_error(dead_reckoning(robot).pose_xyt, _relative(truth)) < POSE_TOL


def test_distorted_images_are_undistorted_with_the_camera_info(tmp_path: Path) -> None:
    bag = _bag(tmp_path, "mcap")
    dist = [-0.25, 0.08, 0.001, -0.002, 0.0]
    truth = write_sample_bag(bag, fmt="mcap", distortion=dist)
    doc = import_bag(bag, tmp_path / "ds", TOPICS)
    assert doc["images"]["undistorted"] is True
    ds = read_dataset(tmp_path / "ds")
    assert "undistorted" in ds.meta["undistorted"]
    robot = ds.robots["robot"]
    fx, fy, cx, cy = K_PX
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    for got, src in zip(_stored_images(tmp_path / "ds", robot), truth.images, strict=True):
        np.testing.assert_array_equal(got, cv2.undistort(src, k, np.array(dist), None, k))
    cam = robot.calibration.camera
    assert cam is not None and (cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px) == K_PX


def test_intrinsics_from_arguments_without_camera_info(tmp_path: Path) -> None:
    bag = _bag(tmp_path, "ros1")
    write_sample_bag(bag, fmt="ros1", camera_info=False)
    topics = BagTopics(image=IMAGE_TOPIC, odometry=ODOM_TOPIC)
    params = BagImportParams(intrinsics=(200.0, 201.0, 79.0, 59.0), robot="koala")
    doc = import_bag(bag, tmp_path / "ds", topics, params)
    assert doc["camera"]["from"] == "arguments"
    cam = read_dataset(tmp_path / "ds").robots["koala"].calibration.camera
    assert cam is not None
    assert (cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px) == (200.0, 201.0, 79.0, 59.0)
    assert (cam.width_px, cam.height_px) == (160, 120)
    with pytest.raises(ConfigError, match="--camera-info-topic"):
        import_bag(bag, tmp_path / "ds2", topics)


def _one_line(exc: pytest.ExceptionInfo[BaseException]) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


def _no_output(tmp_path: Path, keep: set[str]) -> None:
    assert {p.name for p in tmp_path.iterdir()} == keep


def test_nan_odometry_names_the_topic_and_message(tmp_path: Path) -> None:
    bag = _bag(tmp_path, "db3")
    write_sample_bag(bag, fmt="db3", nan_odometry_at=5)
    with pytest.raises(FormatError) as exc:
        import_bag(bag, tmp_path / "ds", TOPICS)
    msg = _one_line(exc)
    assert msg.startswith(str(bag))
    assert f"topic {ODOM_TOPIC}: message 5: pose.pose.position.x is nan" in msg
    _no_output(tmp_path, {"in_bag"})


@pytest.mark.parametrize(
    ("topics", "expect"),
    [
        (
            BagTopics(image="/nope", odometry=ODOM_TOPIC, camera_info=INFO_TOPIC),
            "no topic /nope in the bag (it has /camera/camera_info, /camera/image_raw",
        ),
        (
            BagTopics(image=IMAGE_TOPIC, odometry="/odometry", camera_info=INFO_TOPIC),
            "no topic /odometry",
        ),
        (
            BagTopics(image=ODOM_TOPIC, odometry=ODOM_TOPIC, camera_info=INFO_TOPIC),
            f"topic {ODOM_TOPIC} holds nav_msgs/msg/Odometry; expected sensor_msgs/msg/Image",
        ),
        (
            BagTopics(image=IMAGE_TOPIC, odometry=ODOM_TOPIC, camera_info=IMAGE_TOPIC),
            "expected sensor_msgs/msg/CameraInfo",
        ),
    ],
)
def test_bad_topics_are_one_line_naming_the_bag(
    topics: BagTopics, expect: str, tmp_path: Path
) -> None:
    bag = _bag(tmp_path, "ros1")
    write_sample_bag(bag, fmt="ros1", n_images=2)
    with pytest.raises(FormatError) as exc:
        import_bag(bag, tmp_path / "ds", topics)
    msg = _one_line(exc)
    assert msg.startswith(f"{bag}: ") and expect in msg, msg
    _no_output(tmp_path, {"in.bag"})


@pytest.mark.parametrize("fmt", ["ros1", "db3", "mcap"])
def test_truncated_bag_is_one_line(fmt: str, tmp_path: Path) -> None:
    bag = _bag(tmp_path, fmt)
    write_sample_bag(bag, fmt=fmt, n_images=3)  # type: ignore[arg-type]
    data = bag if fmt == "ros1" else next(p for p in bag.iterdir() if p.suffix != ".yaml")
    raw = data.read_bytes()
    data.write_bytes(raw[: len(raw) * 2 // 3])
    with pytest.raises(FormatError) as exc:
        import_bag(bag, tmp_path / "ds", TOPICS)
    msg = _one_line(exc)
    assert msg.startswith(f"{bag}: ") and "corrupt or truncated" in msg, msg
    _no_output(tmp_path, {bag.name})


def test_empty_and_missing_bags_are_one_line(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer

    empty = tmp_path / "empty.bag"
    with Writer(empty):
        pass
    with pytest.raises(FormatError, match="the bag is empty"):
        import_bag(empty, tmp_path / "ds", TOPICS)
    with pytest.raises(FormatError, match="no such file or folder"):
        import_bag(tmp_path / "none.bag", tmp_path / "ds", TOPICS)
    (tmp_path / "notes.txt").write_text("x\n")
    with pytest.raises(FormatError, match=r"\*\.bag"):
        import_bag(tmp_path / "notes.txt", tmp_path / "ds", TOPICS)
    (tmp_path / "x.db3").write_bytes(b"")
    with pytest.raises(FormatError, match="a ROS 2 bag is a folder"):
        import_bag(tmp_path / "x.db3", tmp_path / "ds", TOPICS)
    (tmp_path / "folder").mkdir()
    with pytest.raises(FormatError, match=r"no metadata\.yaml"):
        import_bag(tmp_path / "folder", tmp_path / "ds", TOPICS)
    _no_output(tmp_path, {"empty.bag", "notes.txt", "x.db3", "folder"})


def test_existing_output_is_refused_before_reading_then_replaced_with_force(
    tmp_path: Path,
) -> None:
    bag = _bag(tmp_path, "ros1")
    write_sample_bag(bag, fmt="ros1", n_images=3)
    import_bag(bag, tmp_path / "ds", TOPICS)
    from vslam_fg.io.dataset_format import DatasetExistsError

    with pytest.raises(DatasetExistsError, match="--force"):
        import_bag(bag, tmp_path / "ds", TOPICS)
    doc = import_bag(bag, tmp_path / "ds", TOPICS, force=True)
    assert doc["images"]["messages"] == 3


def test_max_seconds_keeps_the_first_seconds_of_the_bag(tmp_path: Path) -> None:
    bag = _bag(tmp_path, "ros1")
    truth = write_sample_bag(bag, fmt="ros1", n_images=6)
    import_bag(bag, tmp_path / "ds", TOPICS, BagImportParams(max_seconds=0.25))
    robot = _robot(tmp_path / "ds")
    assert robot.images is not None
    # receive times are stamp + 1.5 ms: images at 0, 0.1, 0.2 s; odometry every 25 ms
    np.testing.assert_array_equal(robot.images.t_ns, truth.image_t_ns[:3])
    np.testing.assert_array_equal(robot.odometry.t_ns, truth.odom_t_ns[:10])


def test_raw_encodings_other_than_8_bit_are_refused() -> None:
    msg = types.SimpleNamespace(encoding="mono16", height=2, width=2, step=4, data=np.zeros(8))
    with pytest.raises(FormatError, match=r"topic /c: message 7: image encoding 'mono16'"):
        raw_pixels(Path("x.bag"), "/c", 7, msg)
    short = types.SimpleNamespace(encoding="bgr8", height=2, width=2, step=6, data=np.zeros(6))
    with pytest.raises(FormatError, match="holds 6 bytes"):
        raw_pixels(Path("x.bag"), "/c", 0, short)


def test_yaw_and_velocity_helpers_known_answers() -> None:
    yaw, tilt = yaw_from_quaternion(0.0, 0.0, np.sin(0.4), np.cos(0.4))
    assert yaw == pytest.approx(0.8, abs=1e-15) and tilt == pytest.approx(0.0, abs=1e-7)
    # a 90-degree roll: yaw 0, tilt pi/2
    yaw, tilt = yaw_from_quaternion(np.sin(np.pi / 4), 0.0, 0.0, np.cos(np.pi / 4))
    assert yaw == pytest.approx(0.0, abs=1e-15) and tilt == pytest.approx(np.pi / 2, abs=1e-12)
    # a quarter circle of radius 1 in 2 s: v = pi/4 m/s, omega = pi/4 rad/s
    t = np.array([0, 2_000_000_000], dtype=np.int64)
    vw, lateral = velocity_from_poses(t, np.array([[0.0, 0.0, 0.0], [1.0, 1.0, np.pi / 2]]))
    np.testing.assert_allclose(vw, [[np.pi / 4, np.pi / 4], [0.0, 0.0]], atol=1e-15)
    assert abs(lateral[0]) < 1e-15


def test_groundtruth_topic_gives_the_groundtruth_stream(tmp_path: Path) -> None:
    bag = _bag(tmp_path, "db3")
    truth = write_sample_bag(bag, fmt="db3", groundtruth=True)
    topics = BagTopics(
        image=IMAGE_TOPIC,
        odometry=ODOM_TOPIC,
        camera_info=INFO_TOPIC,
        groundtruth=GROUNDTRUTH_TOPIC,
    )
    doc = import_bag(bag, tmp_path / "ds", topics)
    assert doc["groundtruth"] == {
        "messages": truth.odom_t_ns.size,
        "type": "geometry_msgs/msg/PoseStamped",
    }
    robot = _robot(tmp_path / "ds")
    assert robot.groundtruth is not None
    np.testing.assert_array_equal(robot.groundtruth.t_ns, truth.odom_t_ns)
    assert _pose_error(robot.groundtruth.pose_xyt, truth.groundtruth_xyt) < POSE_TOL
    # dead reckoning from the first groundtruth pose follows the groundtruth
    assert _pose_error(dead_reckoning(robot).pose_xyt, truth.groundtruth_xyt) < POSE_TOL


def test_zero_stamps_fall_back_to_the_bag_time(tmp_path: Path) -> None:
    bag = _bag(tmp_path, "ros1")
    truth = write_sample_bag(bag, fmt="ros1", zero_joint_stamps=True)
    params = BagImportParams(left_joint=LEFT_JOINT, right_joint=RIGHT_JOINT, wheels=WHEELS)
    topics = BagTopics(image=IMAGE_TOPIC, odometry=JOINT_TOPIC, camera_info=INFO_TOPIC)
    doc = import_bag(bag, tmp_path / "ds", topics, params)
    assert doc["stamps_from_bag_time"] == {JOINT_TOPIC: truth.odom_t_ns.size}
    robot = _robot(tmp_path / "ds")
    np.testing.assert_array_equal(robot.odometry.t_ns, truth.odom_t_ns + LATENCY_NS)
    assert robot.images is not None
    np.testing.assert_array_equal(robot.images.t_ns, truth.image_t_ns)
    # one unset stamp among set ones is refused, naming the message
    bag2 = tmp_path / "one.bag"
    write_sample_bag(bag2, fmt="ros1", zero_joint_stamp_at=3)
    with pytest.raises(FormatError, match=f"topic {JOINT_TOPIC}: message 3 has a zero"):
        import_bag(bag2, tmp_path / "ds2", topics, params)


def test_odometry_jump_is_refused_naming_the_two_messages(tmp_path: Path) -> None:
    bag = _bag(tmp_path, "ros1")
    write_sample_bag(bag, fmt="ros1", jump_odometry_at=7)
    with pytest.raises(FormatError) as exc:
        import_bag(bag, tmp_path / "ds", TOPICS)
    msg = _one_line(exc)
    assert msg.startswith(f"{bag}: topic {ODOM_TOPIC}: messages 6 to 7: the robot moves at 200.4")
    assert "a jump in the odometry?" in msg
    _no_output(tmp_path, {"in.bag"})
