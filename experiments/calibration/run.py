"""Measure the calibration errors on simulated data with known answers (issue #14, part 5).

Usage (from the repository root)::

    python experiments/calibration/run.py [--seeds 0 1 2 3 4] [--out FILE.json]

Per seed: a checkerboard video of 20 views rendered with known intrinsics
(``vslam-fg calibrate camera``), and a 30-s arena drive with a mount (0.16 m forward, 0.27 m
high) and wheels (R 42.0 mm, L 310 mm) that differ from the nominal ones its dataset TOML holds
(0.10 m, 0.30 m; 41.25 mm, 300 mm), calibrated by ``vslam-fg calibrate extrinsic`` without and
with ``--wheels``. The errors against the truth go to the JSON file (default
``experiments/calibration/results.json``).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import tempfile
import time
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

import numpy as np

from vslam_fg.cli.main import main as cli
from vslam_fg.files import write_json
from vslam_fg.geometry.camera import CameraMount, PinholeCamera
from vslam_fg.io.dataset import write_dataset
from vslam_fg.io.landmarks import write_landmarks
from vslam_fg.models.unicycle import WheelParams
from vslam_fg.sim.render_board import random_views, write_board_video
from vslam_fg.sim.scenario import load_scenario
from vslam_fg.sim.simulator import simulate

HERE = Path(__file__).resolve().parent
TRUTH_CAM = PinholeCamera(
    fx_px=600.0, fy_px=612.0, cx_px=328.0, cy_px=236.0, width_px=640, height_px=480
)
TRUE_MOUNT = CameraMount(forward_m=0.16, height_m=0.27)
TRUE_WHEELS = WheelParams(wheel_radius_m=0.0420, axle_length_m=0.310, ticks_per_rev=23400)
NOMINAL_MOUNT = CameraMount(forward_m=0.10, height_m=0.30)
NOMINAL_WHEELS = WheelParams(wheel_radius_m=0.04125, axle_length_m=0.30, ticks_per_rev=23400)


def _run(argv: list[str]) -> dict[str, Any]:
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = cli(argv)
    if rc != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({rc})")
    doc: dict[str, Any] = json.loads(buf.getvalue())
    return doc


def one_seed(seed: int, root: Path) -> dict[str, Any]:
    """Calibrate the camera, the mount and the wheels of one seed; return the errors."""
    rng = np.random.default_rng(seed)
    views = random_views(TRUTH_CAM, 9, 6, 0.03, 20, rng)
    video = write_board_video(root / "board.avi", TRUTH_CAM, views, 9, 6, 0.03, rng)
    cam = _run(["calibrate", "camera", str(video), "--board", "9x6", "--square", "0.03"])
    k = cam["intrinsics"]
    cam_err = {n: k[n] / getattr(TRUTH_CAM, n) - 1.0 for n in ("fx_px", "fy_px", "cx_px", "cy_px")}

    sc = load_scenario("arena")
    rb = dataclasses.replace(sc.robots[0], mount=TRUE_MOUNT, wheels=TRUE_WHEELS)
    ds = simulate(dataclasses.replace(sc, robots=(rb,), max_duration_s=30.0), seed=seed)
    assert ds.landmarks is not None
    known = write_landmarks(root / "known.csv", ds.landmarks)
    out: dict[str, Any] = {
        "seed": seed,
        "camera_rel_err": cam_err,
        "camera_std_px": {n: k[f"{n}_std"] for n in cam_err},
        "camera_rms_px": cam["rms_px"],
    }
    for wheels in (False, True):
        robots = {
            n: dataclasses.replace(
                r,
                groundtruth=None,
                track_truth=None,
                calibration=dataclasses.replace(
                    r.calibration,
                    mount=NOMINAL_MOUNT,
                    wheels=NOMINAL_WHEELS if wheels else TRUE_WHEELS,
                ),
            )
            for n, r in ds.robots.items()
        }
        folder = root / f"ds_{int(wheels)}"
        write_dataset(dataclasses.replace(ds, robots=robots, landmarks=None), folder)
        argv = ["calibrate", "extrinsic", str(folder), "--landmarks", str(known)]
        t0 = time.process_time()
        doc = _run(argv + (["--wheels"] if wheels else []))
        m = doc["robot_T_cam"]
        dt = np.array([m["forward_m"] - 0.16, m["lateral_m"], m["height_m"] - 0.27])
        res: dict[str, Any] = {
            "cpu_s": time.process_time() - t0,
            "trans_err_m": dt.tolist(),
            "trans_err_norm_m": float(np.linalg.norm(dt)),
            "trans_std_m": [m["forward_std_m"], m["lateral_std_m"], m["height_std_m"]],
            "angle_err_deg": [m["yaw_deg"], m["pitch_deg"], m["roll_deg"]],
            "angle_std_deg": [m["yaw_std_deg"], m["pitch_std_deg"], m["roll_std_deg"]],
            "rms_px": doc["rms_px"],
        }
        if wheels:
            w = doc["wheels"]
            res["radius_rel_err"] = w["wheel_radius_m"] / 0.0420 - 1.0
            res["radius_rel_std"] = w["wheel_radius_std_m"] / 0.0420
            res["axle_rel_err"] = w["axle_length_m"] / 0.310 - 1.0
            res["axle_rel_std"] = w["axle_length_std_m"] / 0.310
        out["extrinsic_wheels" if wheels else "extrinsic"] = res
    return out


def main() -> None:
    """Run the seeds and write the JSON summary."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--out", type=Path, default=HERE / "results.json")
    args = ap.parse_args()
    runs = []
    for seed in args.seeds:
        with tempfile.TemporaryDirectory(prefix="vslam-fg-calib-") as d:
            r = one_seed(seed, Path(d))
        runs.append(r)
        e, w = r["extrinsic"], r["extrinsic_wheels"]
        print(
            f"seed {seed}: camera max |rel err| "
            f"{max(abs(v) for v in r['camera_rel_err'].values()):.2%}; mount |dt| "
            f"{e['trans_err_norm_m'] * 1000:.1f} mm, max |angle| "
            f"{max(abs(a) for a in e['angle_err_deg']):.3f} deg; with wheels |dt| "
            f"{w['trans_err_norm_m'] * 1000:.1f} mm, R {w['radius_rel_err']:+.3%}, "
            f"L {w['axle_rel_err']:+.3%}"
        )
    summary = {
        "camera_max_rel_err": max(abs(v) for r in runs for v in r["camera_rel_err"].values()),
        "mount_max_trans_err_m": max(
            r[k]["trans_err_norm_m"] for r in runs for k in ("extrinsic", "extrinsic_wheels")
        ),
        "mount_max_angle_err_deg": max(
            abs(a)
            for r in runs
            for k in ("extrinsic", "extrinsic_wheels")
            for a in r[k]["angle_err_deg"]
        ),
        "radius_max_rel_err": max(abs(r["extrinsic_wheels"]["radius_rel_err"]) for r in runs),
        "axle_max_rel_err": max(abs(r["extrinsic_wheels"]["axle_rel_err"]) for r in runs),
    }
    print(json.dumps(summary, indent=2))
    write_json(args.out, {"summary": summary, "runs": runs, "note": __doc__.splitlines()[0]})


if __name__ == "__main__":
    main()
