"""The job behind ``vslam-fg import-bag``: a ROS 1 or ROS 2 bag into a dataset folder."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from vslam_fg.errors import ConfigError
from vslam_fg.io.rosbag import BagImportParams, BagTopics


def import_bag(
    bag: str | Path,
    out: str | Path,
    topics: BagTopics,
    params: BagImportParams | None = None,
    *,
    force: bool = False,
) -> dict[str, Any]:
    """Read a bag (:func:`vslam_fg.io.rosbag.read_bag`) and write it as a dataset folder.

    The output is checked before the bag is read, the images are decoded into a temporary
    folder that is always removed, and the dataset is written by
    :func:`~vslam_fg.io.dataset.write_dataset`, which builds it in a hidden sibling folder
    and swaps it into place: an error at any point leaves no output folder (or the old one).

    Args:
        bag: a ROS 1 ``.bag`` file or a ROS 2 bag folder.
        out: the dataset folder to write (a new one; an earlier dataset only with ``force``).
        topics: the topics to read.
        params: what the bag does not say.
        force: replace a dataset vslam_fg wrote at ``out``.

    Returns:
        A JSON-able summary: the output folder, the dataset's counts and the reader's report.

    Raises:
        FormatError: the bag cannot be imported (one line naming the bag and the topic).
        ConfigError: contradicting parameters, or odometry the dataset format cannot store
            (named with the bag and the topic).
        DatasetExistsError: ``out`` may not be written.
    """
    from vslam_fg.io.dataset import check_dataset_output, write_dataset
    from vslam_fg.io.rosbag import read_bag

    bag_path, out_path = Path(bag), Path(out)
    if bag_path.exists() and (
        out_path.resolve() == bag_path.resolve() or bag_path.resolve() in out_path.resolve().parents
    ):
        raise ConfigError(f"--out {out_path}: overlaps the bag {bag_path}")
    check_dataset_output(out_path, overwrite=force)
    with tempfile.TemporaryDirectory(prefix="vslam-fg-bag-") as tmp:
        got = read_bag(bag_path, topics, tmp, params)
        try:
            written = write_dataset(got.dataset, out_path, image_root=tmp, overwrite=force)
        except ConfigError as exc:
            text = str(exc)
            topic = (
                topics.odometry
                if " odometry" in text
                else topics.groundtruth
                if " groundtruth" in text and topics.groundtruth is not None
                else topics.image
            )
            raise ConfigError(f"{bag_path}: topic {topic}: {exc}") from None
    robot = next(iter(got.dataset.robots.values()))
    return {
        "dataset": str(written),
        "robot": robot.name,
        "odometry_kind": robot.odometry.kind,
        **got.report,
    }
