"""Each heavy dependency has one owning package (DESIGN.md)."""

from __future__ import annotations

import json
import subprocess
import sys

HEAVY = ("matplotlib", "cv2", "serial")


def _loaded_after(modules: list[str]) -> set[str]:
    code = (
        "import importlib, json, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        "print(json.dumps(sorted({k.split('.')[0] for k in sys.modules})))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(json.loads(out.stdout))


def test_core_imports_no_matplotlib_cv2_or_serial() -> None:
    core = [
        "vslam_fg.geometry.se2",
        "vslam_fg.geometry.camera",
        "vslam_fg.models.unicycle",
        "vslam_fg.models.odometry",
        "vslam_fg.io.dataset",
        "vslam_fg.io.mrclam",
        "vslam_fg.io.tum",
        "vslam_fg.sim.simulator",
        "vslam_fg.eval.metrics",
        "vslam_fg.estimation.isam2",
        "vslam_fg.estimation.ekf_localization",
        "vslam_fg.estimation.lms",
        "vslam_fg.jobs.replay",
        "vslam_fg.pipeline.loop",
        "vslam_fg.pipeline.navigation",
        "vslam_fg.maps",
        "vslam_fg.control.hybrid",
    ]
    loaded = _loaded_after(core)
    assert not (loaded & set(HEAVY)), sorted(loaded & set(HEAVY))


def test_gtsam_stays_behind_estimation() -> None:
    loaded = _loaded_after(
        [
            "vslam_fg.geometry.camera",
            "vslam_fg.io.dataset",
            "vslam_fg.sim.simulator",
            "vslam_fg.maps",
        ]
    )
    assert "gtsam" not in loaded


def test_rosbags_and_cv2_load_only_when_a_bag_is_read() -> None:
    loaded = _loaded_after(["vslam_fg.io.rosbag", "vslam_fg.jobs.import_bag", "vslam_fg.cli.main"])
    assert "rosbags" not in loaded
    assert "cv2" not in loaded
