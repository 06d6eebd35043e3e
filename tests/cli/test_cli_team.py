"""``vslam-fg team replay`` (MR.CLAM, a minute of two robots) and ``team simulate`` (office).

The MR.CLAM cases skip, with the reason, when ``VSLAM_FG_DATA`` is unset or the dataset is
missing.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import vslam_fg.sim
from vslam_fg.cli.main import main
from vslam_fg.geometry import se2
from vslam_fg.io.mrclam import read_mrclam
from vslam_fg.io.tum import read_tum
from vslam_fg.maps import load_maps

SCENARIOS = Path(vslam_fg.sim.__file__).parent / "scenarios"

#: tolerance: team smoothed aligned ATE, first 60 s of robot1 + robot2 (measured 0.16 m)
TEAM_ATE_TOL_M = 0.3
#: tolerance: robot2's start placed from shared landmarks and sightings (measured 0.11 m,
#: 1.5 deg off the Vicon start poses)
FRAME_TOL_M = 0.25
FRAME_TOL_DEG = 3.0
#: tolerance: aligned ATE of 30 s of a simulated office robot (measured 0.5-1.1 mm)
SIM_ATE_TOL_M = 0.01
#: tolerance: merged-map landmark RMSE against the simulated world (measured 0.043 m)
SIM_LANDMARK_TOL_M = 0.1


def _mrclam() -> Path:
    root = os.environ.get("VSLAM_FG_DATA")
    if not root:
        pytest.skip("VSLAM_FG_DATA not set (point it at the shared data folder to run)")
    folder = Path(root) / "mrclam" / "MRCLAM_Dataset6"
    if not folder.is_dir():
        pytest.skip(f"MR.CLAM Dataset6 not found at {folder}")
    return folder


def _first_minute_of_two(folder: Path) -> list[str]:
    """``team replay`` of the first 60 s of robot1 and robot2."""
    return ["team", "replay", str(folder), "--robots", "robot1,robot2", "--max-seconds", "60"]


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    assert main([*argv, "--no-progress"]) == 0
    doc: dict[str, Any] = json.loads(capsys.readouterr().out)
    return doc


def test_team_replay_known_starts_with_sightings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One graph for two robots is no worse than each alone; every sighting is a factor."""
    out = tmp_path / "team"
    doc = _run(
        [*_first_minute_of_two(_mrclam()), "--sightings", "--out", str(out)],
        capsys,
    )
    assert doc["robots"] == ["robot1", "robot2"] and doc["starts"] == "known"
    team, single = doc["team"]["smoothed_ate_aligned_mean_m"], doc["single"]
    assert 0.0 < team < TEAM_ATE_TOL_M
    assert team <= single["smoothed_ate_aligned_mean_m"] + 0.01
    s = doc["sightings"]
    assert s["as_factors"] and s["in_graph"] > 0 and s["in_graph"] == s["sightings"]
    assert set(doc["per_robot"]) == {"team_isam2", "isam2"}
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["merged"]["smoothed_ate_aligned_mean_m"] == team
    tum = read_tum(out / "team_isam2" / "robot1_smoothed.tum")
    assert 50.0 < (tum.t_ns[-1] - tum.t_ns[0]) * 1e-9 <= 60.0
    assert (out / "team_map.png").stat().st_size > 10_000


def test_replay_merge_is_the_team_replay(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``replay DIR --robots ... --merge --sightings`` gives the team replay's numbers."""
    folder = _mrclam()
    common = ["--robots", "robot1,robot2", "--max-seconds", "30", "--sightings", "--no-plots"]
    team = _run(["team", "replay", str(folder), *common, "--out", str(tmp_path / "t")], capsys)
    merged = _run(["replay", str(folder), *common, "--merge", "--out", str(tmp_path / "r")], capsys)
    assert merged["team"] == team["team"] and merged["per_robot"] == team["per_robot"]
    assert merged["sightings"]["in_graph"] == team["sightings"]["in_graph"] > 0


def test_team_word_after_team_is_a_scenario() -> None:
    """``team [SCENARIO] ...`` reads as ``team simulate [SCENARIO] ...``; commands stay."""
    from vslam_fg.cli.main import build_parser, team_shorthand

    parser = build_parser()
    for argv, scenario in (
        (["team", "office_team", "--robots", "2"], "office_team"),
        (["-v", "team", "--robots", "2"], "office_team"),
    ):
        args = parser.parse_args(team_shorthand(argv))
        assert args.team_command == "simulate" and args.scenario == scenario
        assert args.robots == 2
    for argv in (["team", "replay", "x"], ["team", "share", "m", "--peers", "1", "--out", "o"]):
        assert team_shorthand(argv) == argv
    assert team_shorthand(["team"]) == ["team"]


def test_team_replay_unknown_starts_places_robot2_at_its_vicon_start(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = _mrclam()
    out = tmp_path / "team"
    flags = ["--sightings", "--unknown-starts", "--no-baseline", "--no-plots"]
    doc = _run([*_first_minute_of_two(folder), *flags, "--out", str(out)], capsys)
    assert doc["starts"] == "unknown" and doc["unaligned"] == [] and doc["single"] is None
    frames = json.loads((out / "metrics.json").read_text())["frames"]
    assert frames["robot1"] == [0.0, 0.0, 0.0]
    ds, _ = read_mrclam(folder)
    r1, r2 = (ds.robots[n].groundtruth for n in ("robot1", "robot2"))
    assert r1 is not None and r2 is not None
    truth = se2.between(r1.pose_xyt[0], r2.pose_xyt[0])
    err = np.asarray(frames["robot2"]) - truth
    assert math.hypot(err[0], err[1]) < FRAME_TOL_M
    assert abs(math.degrees(float(se2.wrap_angle(err[2])))) < FRAME_TOL_DEG


def test_team_simulate_two_robots_share_on_lossy_links(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """30 % loss: every robot holds the same merged map, the lossless one, the union."""
    # the built-in office_team cut to 30 s (--max-seconds would still simulate all 900 s)
    text = (SCENARIOS / "office_team.toml").read_text()
    assert "max_duration_s = 900.0" in text
    scenario = tmp_path / "office_team_30s.toml"
    scenario.write_text(text.replace("max_duration_s = 900.0", "max_duration_s = 30.0"))
    out = tmp_path / "team"
    flags = ["--robots", "2", "--loss", "0.3", "--seed", "0", "--no-plots"]
    doc = _run(["team", "simulate", str(scenario), *flags, "--out", str(out)], capsys)
    assert doc["scenario"] == "office_team" and doc["robots"] == ["robot0", "robot1"]
    assert doc["merged_equal_across_robots"] is True
    assert doc["links_within_budget"] is True
    assert doc["lossless_comparison"]["within_tolerance"] is True
    assert set(doc["bytes_sent"]) == {"0->1", "1->0"}
    assert all(v > 0 for v in doc["bytes_sent"].values())
    for robot in ("robot0", "robot1"):
        ate = doc["per_robot"]["isam2"][robot]
        assert 0.0 < ate["smoothed_ate_aligned_m"] < SIM_ATE_TOL_M
    assert doc["merged_landmarks"]["rmse_m"] < SIM_LANDMARK_TOL_M
    # the merged map is the union of the robots' maps (ids and keyframes)
    a, b = (load_maps(out / "maps" / f"{n}.vsfgmap") for n in ("robot0", "robot1"))
    merged = load_maps(out / "merged.vsfgmap")
    assert set(merged.features.ids.tolist()) == set(a.features.ids.tolist()) | set(
        b.features.ids.tolist()
    )
    n_kf = [len(list(m.topo.keyframes())) for m in (a, b, merged)]
    assert n_kf[2] == n_kf[0] + n_kf[1] == doc["merged_map"]["keyframes"]
