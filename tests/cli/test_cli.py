"""The command line as a user runs it: outputs, JSON summaries and one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vslam_fg.cli.main import main
from vslam_fg.io.dataset import read_dataset
from vslam_fg.io.tum import read_tum


@pytest.fixture(scope="module")
def arena_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "arena"
    assert main(["simulate", "arena", "--seed", "3", "--out", str(out), "--no-progress"]) == 0
    return out


def test_simulate_writes_a_readable_dataset(arena_dataset: Path) -> None:
    ds = read_dataset(arena_dataset)
    assert ds.meta["seed"] == "3"
    assert ds.meta["scenario"] == "arena"
    robot = next(iter(ds.robots.values()))
    assert robot.groundtruth is not None and robot.features is not None


def test_replay_scores_isam2_and_writes_tum(
    arena_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """iSAM2 on 40 s of the arena: online ATE well under the dead-reckoning drift."""
    out = tmp_path / "rep"
    rc = main(
        [
            "replay",
            str(arena_dataset),
            "--estimator",
            "isam2,dead_reckoning",
            "--max-seconds",
            "40",
            "--out",
            str(out),
            "--no-progress",
            "--no-plots",
        ]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)["summary"]
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["git"] and doc["estimators"] == ["isam2", "dead_reckoning"]
    tum = read_tum(out / "isam2" / "robot0.tum")
    assert tum.t_ns.shape[0] > 1000
    assert (out / "isam2" / "robot0_smoothed.tum").exists()
    # tolerance: 5 cm online ATE on 40 s (measured ~1 cm); it must beat dead reckoning
    assert summary["isam2"]["online_ate_raw_rmse_m"] < 0.05
    assert summary["isam2"]["smoothed_ate_raw_rmse_m"] < 0.05
    assert (
        summary["isam2"]["online_ate_raw_rmse_m"]
        < summary["dead_reckoning"]["online_ate_raw_rmse_m"]
    )
    assert np.isfinite(summary["isam2"]["nees_mean"])


def test_missing_dataset_is_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["replay", str(tmp_path / "nope"), "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and "nope" in err[0]


def test_unknown_estimator_is_one_line_error(
    arena_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["replay", str(arena_dataset), "--estimator", "ukf", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "ukf" in err[0]


def test_bad_scenario_is_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nworld = "arena"\nseed = "not a number"\n')
    rc = main(["simulate", str(bad), "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "bad.toml" in err[0]


def test_help_lists_the_commands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for cmd in ("simulate", "demo", "replay"):
        assert cmd in text


def test_replay_jobs_runs_the_estimators_in_workers_with_the_same_trajectories(
    arena_dataset: Path, tmp_path: Path
) -> None:
    base = ["replay", str(arena_dataset), "--estimator", "isam2,ekf,dead_reckoning"]
    base += ["--max-seconds", "20", "--no-progress", "--no-plots"]
    assert main([*base, "--out", str(tmp_path / "one")]) == 0
    assert main([*base, "--jobs", "3", "--out", str(tmp_path / "three")]) == 0
    for est in ("isam2", "ekf", "dead_reckoning"):
        one = (tmp_path / "one" / est / "robot0.tum").read_bytes()
        assert one == (tmp_path / "three" / est / "robot0.tum").read_bytes(), est
    rc = main([*base, "--jobs", "2", "--merge", "--out", str(tmp_path / "m")])
    assert rc == 2  # --jobs does not apply to the team graph


def test_replay_map_out_then_map_info_and_plot(
    arena_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The map a replay saves loads back with the counts the replay reported."""
    mp = tmp_path / "arena.vsfgmap"
    args = ["replay", str(arena_dataset), "--estimator", "isam2", "--max-seconds", "30"]
    args += ["--out", str(tmp_path / "r"), "--map-out", str(mp), "--no-progress", "--no-plots"]
    assert main(args) == 0
    saved = json.loads(capsys.readouterr().out)["maps"]["robot0"]
    assert saved["landmarks_inserted"] > 20 and saved["keyframes_inserted"] > 5
    assert main(["map", "info", str(mp)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["landmarks"] == saved["landmarks_inserted"]
    assert info["keyframes"] == saved["keyframes_inserted"]
    assert info["bytes_per_landmark"] <= 100
    png = tmp_path / "map.png"
    assert main(["map", "plot", str(mp), "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000


def test_corrupt_map_is_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.vsfgmap"
    bad.write_bytes(b"VSFG" + b"\x00" * 40)
    assert main(["map", "info", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.vsfgmap" in err[0]
