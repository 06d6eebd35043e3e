"""Single-image parking benchmark of the FOV-aware hybrid controller (issue 5).

Usage (from the repository root)::

    python experiments/servoing/parking.py [--out FILE] [--n-random N] [--seed S]

Ideal kinematics and a perfect pose (:func:`vslam_fg.control.hybrid.simulate_ideal`), goal at
the origin with heading 0. Task sets:

* ``grid``: the 88 starts of ``tests/control`` (11 positions x 8 headings) with 3 features,
  at ``d = 0`` and ``d = 0.1 m``;
* ``random``: seeded single-image tasks, 4-8 features 1.5-5 m ahead of the goal inside its
  FOV, starts 0.5-3 m from the goal from which a rotation in place brings every feature into
  view (others are redrawn and counted), ``d = 0.1 m``.

The reference length is the shortest FOV-feasible path for the feature *centroid*
(:func:`vslam_fg.control.shortest.shortest_fov_path_length`, camera over the axle). For
``d = 0`` every path that keeps all features in the (convex) cone keeps their centroid in it,
so this is a lower bound of the multi-feature optimum (up to the grid of ``shortest.py``,
which returns an upper bound of the single-feature optimum); for ``d = 0.1 m`` it is only an
approximate reference.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from vslam_fg.control.hybrid import HybridParams, simulate_ideal
from vslam_fg.control.planner import PlannerParams, heading_feasible
from vslam_fg.control.shortest import shortest_fov_path_length
from vslam_fg.geometry.se2 import wrap_angle
from vslam_fg.pipeline.job import git_hash

HERE = Path(__file__).resolve().parent
DT_S = 0.02
T_MAX_S = 120.0
GRID_FEATS = [[3.0, 0.0], [2.5, 0.4], [3.5, -0.4]]
GRID_POS = [(x, y) for x in (-2.0, -1.0, 0.0, 1.0) for y in (-1.5, 0.0, 1.5) if (x, y) != (0, 0)]
GRID_HEADINGS = [-math.pi + h * math.pi / 4 for h in range(8)]


def make_params(forward_m: float, rays: bool) -> HybridParams:
    """Return the controller parameters of a task (default planner, or with endpoint rays)."""
    if not rays:
        return HybridParams(forward_m=forward_m)
    return HybridParams(
        forward_m=forward_m, planner=PlannerParams(endpoint_rays=True, fallback_levels=1)
    )


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """Run one task and return its record."""
    params = make_params(task["forward_m"], task["rays"])
    start = np.asarray(task["start_xyt"], dtype=np.float64)
    feats = np.asarray(task["features_xy"], dtype=np.float64)
    res = simulate_ideal(start, feats, params, dt_s=DT_S, t_max_s=T_MAX_S)
    goal = np.zeros(3)
    shortest = shortest_fov_path_length(start, goal, feats.mean(axis=0), params.delta_rad)
    # every single feature's constraint is implied too: the largest of these is a tighter bound
    per_feature = max(shortest_fov_path_length(start, goal, f, params.delta_rad) for f in feats)
    bound = max(shortest, per_feature)
    pos_err = float(np.hypot(*res.final_xyt[:2]))
    return {
        **task,
        "reached": res.status == "reached",
        "status": res.status,
        "pos_err_m": pos_err,
        "heading_err_deg": abs(math.degrees(float(wrap_angle(res.final_xyt[2])))),
        "max_beta_deg": math.degrees(res.max_beta_rad),
        "n_switches": res.n_switches,
        "n_spiral": res.n_spiral,
        "n_replans": res.n_replans,
        "length_m": res.length_m,
        "shortest_m": shortest,
        "ratio": res.length_m / shortest if shortest > 1e-9 else None,
        "bound_m": bound,
        "ratio_bound": res.length_m / bound if bound > 1e-9 else None,
        "plan_ratio": (
            res.plan_length_m / shortest
            if res.plan_length_m is not None and shortest > 1e-9
            else None
        ),
        "plan_length_m": res.plan_length_m,
        "t_s": res.t_s,
    }


def grid_tasks() -> list[dict[str, Any]]:
    """Return the 88-start grid at d = 0 and d = 0.1 m."""
    return [
        {"set": f"grid_d{d:g}", "forward_m": d, "start_xyt": [x, y, h], "features_xy": GRID_FEATS}
        for d in (0.0, 0.1)
        for x, y in GRID_POS
        for h in GRID_HEADINGS
    ]


def random_tasks(
    rng: np.random.Generator, n: int, forward_m: float, params: HybridParams
) -> tuple[list[dict[str, Any]], int]:
    """Draw ``n`` FOV-feasible single-image tasks; return them and the number of rejections."""
    limit = params.delta_rad - params.planner.plan_margin_rad
    headings = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    tasks, rejected = [], 0
    while len(tasks) < n:
        k = int(rng.integers(4, 9))
        rng_m = rng.uniform(1.5, 5.0, k)
        # bearing from the goal camera (at (d, 0)), inside the goal's FOV with the plan margin
        bearing = rng.uniform(-limit, limit, k)
        feats = np.stack([forward_m + rng_m * np.cos(bearing), rng_m * np.sin(bearing)], axis=1)
        r = rng.uniform(0.5, 3.0)
        ang = rng.uniform(-math.pi, math.pi)
        start = np.array([r * math.cos(ang), r * math.sin(ang)])
        clear = float(np.min(np.hypot(*(feats - start).T))) >= params.planner.clearance_m + 0.2
        ok = clear and any(heading_feasible(start, h, feats, limit, forward_m) for h in headings)
        if not ok:
            rejected += 1
            continue
        tasks.append(
            {
                "set": "random",
                "forward_m": forward_m,
                "start_xyt": [
                    float(start[0]),
                    float(start[1]),
                    float(rng.uniform(-math.pi, math.pi)),
                ],
                "features_xy": feats.tolist(),
            }
        )
    return tasks, rejected


def summarise(recs: list[dict[str, Any]]) -> dict[str, Any]:
    """Return medians, p95, maxima and counts of a list of task records."""

    def stats(key: str) -> dict[str, float]:
        vals = np.array([r[key] for r in recs if r[key] is not None], dtype=np.float64)
        return {
            "median": float(np.median(vals)),
            "p95": float(np.percentile(vals, 95)),
            "max": float(np.max(vals)),
        }

    return {
        "n": len(recs),
        "reached": sum(r["reached"] for r in recs),
        "planned": sum(r["plan_length_m"] is not None for r in recs),
        "fov_violations": sum(
            r["max_beta_deg"] > math.degrees(HybridParams().delta_rad) for r in recs
        ),
        **{
            k: stats(k)
            for k in (
                "pos_err_m",
                "heading_err_deg",
                "max_beta_deg",
                "n_switches",
                "n_spiral",
                "ratio",
                "ratio_bound",
                "plan_ratio",
                "length_m",
                "t_s",
            )
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=HERE / "parking.json")
    ap.add_argument("--n-random", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--planner-rays",
        action="store_true",
        help="planner with endpoint rays and one finer-grid fallback (PlannerParams)",
    )
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    args = ap.parse_args()
    t0 = time.perf_counter()
    rev = git_hash(HERE)
    rng = np.random.default_rng(args.seed)
    rand, rejected = random_tasks(rng, args.n_random, 0.1, HybridParams(forward_m=0.1))
    tasks = [{**t, "rays": args.planner_rays} for t in grid_tasks() + rand]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        recs = list(pool.map(run_task, tasks, chunksize=4))
    sets = sorted({r["set"] for r in recs})
    summary = {s: summarise([r for r in recs if r["set"] == s]) for s in sets}
    summary["random"]["rejected_starts"] = rejected
    wall = time.perf_counter() - t0
    out = {
        "git": rev,
        "seed": args.seed,
        "config": {
            "dt_s": DT_S,
            "t_max_s": T_MAX_S,
            "n_random": args.n_random,
            "random_forward_m": 0.1,
            "planner_rays": args.planner_rays,
            "hybrid_params": repr(make_params(0.1, args.planner_rays)),
            "grid_features_xy": GRID_FEATS,
        },
        "wall_s": wall,
        "summary": summary,
        "tasks": recs,
    }
    args.out.write_text(json.dumps(out, indent=1))
    print(
        json.dumps({"git": rev, "seed": args.seed, "wall_s": round(wall, 1), **summary}, indent=1)
    )


if __name__ == "__main__":
    main()
