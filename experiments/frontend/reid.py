"""Re-identification against a map: the rate and the precision on rendered revisits.

Usage (from the repository root)::

    python experiments/frontend/reid.py [--config experiments/frontend/reid.toml] \\
        [--out experiments/frontend/reid.json] [--seeds 0 1]

For each seed: simulate the office tour, build a map of the landmarks drawn along the
mapping drive (:func:`vslam_fg.sim.render_map.map_from_views`: positions with seeded noise,
ORB descriptors computed in the rendered images), render a revisit of the same stretch
offset by a seeded lateral shift and turn, detect fresh keypoints in each frame, and match
them against the map (:class:`vslam_fg.perception.reid.ReIdentifier`) with a pose estimate
(the truth perturbed by ``prior_std_xyt``) and without one. The renderer's landmark ids score
the accepted associations. The JSON holds the config, the seeds, the git hash and every
figure.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from vslam_fg.config import from_table, read_toml
from vslam_fg.geometry import se2
from vslam_fg.jobs.common import git_hash
from vslam_fg.perception.reid import ReIdentifier, ReIdParams
from vslam_fg.sim.render import camera_frames
from vslam_fg.sim.render_map import map_from_views, revisit_frames, score_revisit
from vslam_fg.sim.scenario import load_scenario
from vslam_fg.sim.simulator import simulate

HERE = Path(__file__).resolve().parent


def run_seed(cfg: dict[str, Any], seed: int) -> dict[str, Any]:
    """Map, revisit and score one seed."""
    span = tuple(float(x) for x in cfg["span_s"])
    sc = dataclasses.replace(load_scenario(cfg["scenario"]), max_duration_s=span[1] + 1.0)
    rd = sc.robots[0]
    robot = simulate(sc, seed=seed).robots[rd.name]
    assert robot.groundtruth is not None
    rng = np.random.default_rng(seed)

    def frames(every: int) -> Any:
        assert robot.groundtruth is not None
        t = robot.groundtruth.t_ns[0] + np.arange(
            int(span[0] * 1e9), int(span[1] * 1e9), round(every * 1e9 / rd.camera_rate_hz)
        )
        return camera_frames(robot, t)

    t0 = time.perf_counter()
    mf = frames(int(cfg["map_every"]))
    vm = map_from_views(
        sc.world,
        rd.camera,
        rd.mount,
        mf.pose_xyt,
        rng=rng,
        xyz_std_m=float(cfg["map_xyz_std_m"]),
        velocity_vw=mf.velocity_vw,
        max_incidence_deg=sc.features.max_incidence_deg,
    )
    offset = np.array(
        [
            0.0,
            rng.normal(0.0, float(cfg["revisit_lateral_std_m"])),
            math.radians(rng.normal(0.0, float(cfg["revisit_heading_std_deg"]))),
        ]
    )
    rf = frames(int(cfg["revisit_every"]))
    revisit = revisit_frames(
        sc.world,
        rd.camera,
        rd.mount,
        se2.compose(rf.pose_xyt, offset),
        velocity_vw=rf.velocity_vw,
        max_incidence_deg=sc.features.max_incidence_deg,
    )
    t1 = time.perf_counter()
    params = from_table(ReIdParams, cfg.get("reid", {}))
    out: dict[str, Any] = {
        "seed": seed,
        "landmarks_mapped": int(vm.landmark_id.shape[0]),
        "revisit_offset_xyt": offset.tolist(),
        "frames": len(revisit),
        "render_s": t1 - t0,
    }
    prior_std = tuple(float(x) for x in cfg["prior_std_xyt"])
    for mode, std in (("prior", prior_std), ("global", None)):
        reid = ReIdentifier(
            landmark_id=vm.landmark_id,
            xyz_m=vm.xyz_m,
            cov=vm.cov,
            descriptors=vm.descriptors,
            camera=rd.camera,
            mount=rd.mount,
            params=params,
            rng=np.random.default_rng(seed),
        )
        c0 = time.process_time()
        s, assocs, errs = score_revisit(
            sc.world,
            reid,
            revisit,
            mapped_id=vm.landmark_id,
            prior_std_xyt=std,  # type: ignore[arg-type]
            rng=np.random.default_rng(seed + 1000),
            truth_px=float(cfg["truth_px"]),
        )
        cpu = time.process_time() - c0
        out[mode] = {
            **dataclasses.asdict(s),
            "rate_detected": s.rate_detected,
            "rate_accepted": s.rate_accepted,
            "rate_in_view": s.rate_in_view,
            "precision": s.precision,
            "fix_error_m_median": float(np.median(errs[:, 0])) if errs.size else None,
            "fix_error_m_max": float(errs[:, 0].max()) if errs.size else None,
            "fix_error_deg_max": float(np.degrees(errs[:, 1].max())) if errs.size else None,
            "fixes_over_5cm": int(np.sum(errs[:, 0] > 0.05)),
            "rejected_gate": sum(a.n_rejected_gate for a in assocs),
            "rejected_descriptor": sum(a.n_rejected_descriptor for a in assocs),
            "rejected_verification": sum(a.n_rejected_verification for a in assocs),
            "match_cpu_ms_per_frame": 1e3 * cpu / max(len(revisit), 1),
        }
    return out


def _pooled(runs: list[dict[str, Any]], mode: str) -> dict[str, float]:
    tot = {
        k: sum(int(r[mode][k]) for r in runs)
        for k in ("detected", "detected_accepted", "in_view", "reidentified", "accepted", "wrong")
    }
    nan = math.nan
    return {
        "rate_detected": tot["reidentified"] / tot["detected"] if tot["detected"] else nan,
        "rate_accepted": (
            tot["reidentified"] / tot["detected_accepted"] if tot["detected_accepted"] else nan
        ),
        "rate_in_view": tot["reidentified"] / tot["in_view"] if tot["in_view"] else nan,
        "precision": 1 - tot["wrong"] / tot["accepted"] if tot["accepted"] else nan,
        "accepted": tot["accepted"],
        "wrong": tot["wrong"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=HERE / "reid.toml")
    ap.add_argument("--out", type=Path, default=HERE / "reid.json")
    ap.add_argument("--seeds", type=int, nargs="*", default=None, help="override the seeds")
    args = ap.parse_args()
    cfg = read_toml(args.config)
    seeds = args.seeds if args.seeds is not None else [int(s) for s in cfg["seeds"]]
    git = git_hash(HERE)  # the code that runs, not the tree at the end
    t0 = time.perf_counter()
    runs = []
    for seed in seeds:
        r = run_seed(cfg, seed)
        runs.append(r)
        p, g = r["prior"], r["global"]
        print(
            f"seed {seed}: prior rate {p['rate_accepted']:.3f} (all frames "
            f"{p['rate_detected']:.3f}) precision {p['precision']:.4f}; global rate "
            f"{g['rate_accepted']:.3f} ({g['rate_detected']:.3f}) precision {g['precision']:.4f}",
            flush=True,
        )
    doc = {
        "config": cfg,
        "config_path": str(args.config),
        "seeds": seeds,
        "git": git,
        "load_1min": os.getloadavg()[0],
        "wall_s": time.perf_counter() - t0,
        "pooled": {m: _pooled(runs, m) for m in ("prior", "global")},
        "runs": runs,
    }
    args.out.write_text(json.dumps(doc, indent=2, default=float) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
