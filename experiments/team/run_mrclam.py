"""MR.CLAM dataset 6: the five robots in one team graph, against single-robot SLAM.

Usage (from the repository root)::

    python experiments/team/run_mrclam.py [--data FOLDER] [--cases known,known_sightings,...]
        [--max-seconds S] [--out DIR]

Cases (each one ``team_replay_job`` run, the built-in ``mrclam`` configuration, iSAM2,
scored at 1 Hz against Vicon):

* ``known``: known starts (every robot at its first Vicon pose), landmarks shared, no
  robot-to-robot factors; also runs each robot alone (the single-robot baseline);
* ``known_sightings``: the same plus the robot-to-robot sightings as Cauchy-robust
  range-bearing factors between the robots' poses;
* ``unknown`` / ``unknown_sightings``: no start given; robot1's frame is the team's, the
  others are placed from shared barcodes and sightings (RANSAC SE(2)), then admitted;
* ``known_sightings_wrong20`` / ``unknown_sightings_wrong20``: 20 % of the sightings name
  a wrong robot (seeded);
* ``*_calibrated``: the same with each robot's range-bearing offsets (bearing, range)
  estimated in the team graph.

Writes ``OUT/<case>/`` (the job's run folder: trajectories, ``metrics.json``, the team
figure) and ``experiments/team/results/mrclam.json`` (the tables, config, seed, git hash)
plus ``mrclam.md`` (the tables of README.md).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

from vslam_fg.config import to_table
from vslam_fg.files import atomic_write_text, write_json
from vslam_fg.jobs.common import git_hash
from vslam_fg.jobs.team import team_replay_job
from vslam_fg.pipeline.setup import load_replay_config

HERE = Path(__file__).resolve().parent
SEED = 0
CASES: dict[str, dict[str, Any]] = {
    "known": {"sightings": False, "unknown_starts": False, "wrong": 0.0},
    "known_sightings": {"sightings": True, "unknown_starts": False, "wrong": 0.0},
    "unknown": {"sightings": False, "unknown_starts": True, "wrong": 0.0},
    "unknown_sightings": {"sightings": True, "unknown_starts": True, "wrong": 0.0},
    "known_sightings_wrong20": {"sightings": True, "unknown_starts": False, "wrong": 0.2},
    "unknown_sightings_wrong20": {"sightings": True, "unknown_starts": True, "wrong": 0.2},
    "known_calibrated": {"sightings": False, "unknown_starts": False, "wrong": 0.0, "cal": True},
    "known_sightings_calibrated": {
        "sightings": True,
        "unknown_starts": False,
        "wrong": 0.0,
        "cal": True,
    },
    "unknown_calibrated": {"sightings": False, "unknown_starts": True, "wrong": 0.0, "cal": True},
    "unknown_sightings_calibrated": {
        "sightings": True,
        "unknown_starts": True,
        "wrong": 0.0,
        "cal": True,
    },
}


def _f(v: Any, nd: int = 3) -> str:
    return "-" if v is None else f"{float(v):.{nd}f}"


def table(rows: list[dict[str, Any]], merged: dict[str, Any], single: dict[str, Any]) -> str:
    """Render one case's per-robot comparison as markdown."""
    out = [
        "| robot | single-robot smoothed aligned ATE | team smoothed aligned ATE | "
        "single online aligned | team online aligned | single landmark RMSE | "
        "team landmark RMSE (its landmarks) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['robot']} | {_f(r['single_smoothed_aligned_m'])} | "
            f"{_f(r['team_smoothed_aligned_m'])} | {_f(r['single_online_aligned_m'])} | "
            f"{_f(r['team_online_aligned_m'])} | {_f(r['single_landmark_rmse_m'])} | "
            f"{_f(r['team_landmark_rmse_m'])} |"
        )
    lm = merged.get("landmarks") or {}
    lm_merged = (lm.get("raw") or lm.get("aligned") or {}).get("rmse_m")
    best = min(
        (r["single_landmark_rmse_m"] for r in rows if r.get("single_landmark_rmse_m")), default=None
    )
    out.append(
        f"| **mean / merged** | {_f(single.get('smoothed_ate_aligned_mean_m'))} | "
        f"**{_f(merged.get('smoothed_ate_aligned_mean_m'))}** | "
        f"{_f(single.get('online_ate_aligned_mean_m'))} | "
        f"{_f(merged.get('online_ate_aligned_mean_m'))} | "
        f"best {_f(best)} | **{_f(lm_merged)}** (merged) |"
    )
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Run the cases; return the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_data = Path(os.environ.get("VSLAM_FG_DATA", "")) / "mrclam" / "MRCLAM_Dataset6"
    ap.add_argument("--data", type=Path, default=default_data)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--max-seconds", type=float, default=None)
    ap.add_argument("--out", type=Path, default=HERE / "out" / "mrclam")
    ap.add_argument("--results", type=Path, default=HERE / "results")
    args = ap.parse_args(argv)
    git = git_hash(HERE)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    config = load_replay_config("mrclam")
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    bad = [c for c in cases if c not in CASES]
    if bad:
        ap.error(f"unknown case(s) {bad}; expected some of {', '.join(CASES)}")
    results_path = args.results / "mrclam.json"
    doc: dict[str, Any] = {"cases": {}}
    if results_path.is_file():
        import json

        doc = json.loads(results_path.read_text())
    single: dict[str, Any] = doc.get("baseline") or {}
    single_rows: dict[str, Any] = doc.get("single_rows") or {}
    for case in cases:
        c = CASES[case]
        t0 = time.perf_counter()
        m = team_replay_job(
            args.data,
            args.out / case,
            config,
            sightings=c["sightings"],
            unknown_starts=c["unknown_starts"],
            wrong_sightings_fraction=c["wrong"],
            calibrate=bool(c.get("cal", False)),
            seed=SEED,
            max_seconds=args.max_seconds,
            rate_hz=1.0,
            baseline=case == "known" or not single,
            force=True,
            command=f"experiments/team/run_mrclam.py --cases {case}",
        )
        if m.get("baseline"):
            single = m["baseline"]
            single_rows = {
                r["robot"]: {k: v for k, v in r.items() if k.startswith("single")}
                for r in m["comparison"]
            }
        rows = []
        for r in m["comparison"]:
            row = {**r, **single_rows.get(r["robot"], {})}
            raw = r.get("team_landmark_rmse_raw_m") is not None
            own = row.get("single_landmark_rmse_raw_m" if raw else "single_landmark_rmse_aligned_m")
            # a case run without the baseline takes the stored single-robot figure
            row["single_landmark_rmse_m"] = (
                own
                if own is not None
                else single_rows.get(r["robot"], {}).get("single_landmark_rmse_m")
            )
            rows.append(row)
        doc["cases"][case] = {
            "settings": c,
            "rows": rows,
            "merged": m["merged"],
            "sightings": m["sightings"],
            "alignment": m["alignment"],
            "unaligned": m["unaligned"],
            "rebuilds": m["rebuilds"],
            "calibrations": m.get("calibrations"),
            "team_wall_s": m["team_wall_s"],
            "case_wall_s": time.perf_counter() - t0,
            "git": m["git"],
        }
        doc.update(
            {
                "dataset": str(args.data),
                "config": to_table(config),
                "seed": SEED,
                "git": git,
                "max_seconds": args.max_seconds,
                "score_rate_hz": 1.0,
                "baseline": single,
                "single_rows": single_rows,
            }
        )
        write_json(results_path, doc)
        md = []
        for name, cd in doc["cases"].items():
            md.append(f"### {name}\n\n" + table(cd["rows"], cd["merged"], single))
        atomic_write_text(args.results / "mrclam.md", "\n".join(md))
        sys.stdout.write(f"{case}: mean team ATE {cd_mean(doc, case)}\n")
    return 0


def cd_mean(doc: dict[str, Any], case: str) -> str:
    """Return the case's mean smoothed aligned ATE as text."""
    return _f(doc["cases"][case]["merged"].get("smoothed_ate_aligned_mean_m"))


if __name__ == "__main__":
    raise SystemExit(main())
