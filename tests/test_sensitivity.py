"""`cegt sensitivity` end to end: outputs, common random numbers, resume, bad input."""

from __future__ import annotations

import shutil

import pandas as pd
import pytest

from cegt.cli import main
from cegt.experiments.sensitivity import parse_param

# Its module fixtures are built on one xdist worker only (`--dist loadgroup`, pyproject.toml).
pytestmark = pytest.mark.xdist_group("test_sensitivity")

SWEEP = ["--param", "rewards.safety_base=-100:100:3", "--policy", "cegt,egt", "--runs", "3",
         "--duration", "1", "--scenario", "case1,case2", "--quiet"]


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "s"
    assert main(["sensitivity", *SWEEP, "--out", str(out)]) == 0
    return out


def _point_folders(out):
    return sorted(p.parent for p in (out / "data").rglob("manifest.json"))


def test_sweep_writes_table_rankings_and_figures(sweep_dir):
    for name in ("sensitivity.csv", "sensitivity.md", "rankings.csv", "sensitivity.json"):
        assert (sweep_dir / name).is_file(), name
    for scenario in ("case1", "case2"):
        png = sweep_dir / "figures" / f"{scenario}_rewards.safety_base.png"
        assert png.is_file() and png.stat().st_size > 5000
    assert len(_point_folders(sweep_dir)) == 6
    table = pd.read_csv(sweep_dir / "sensitivity.csv")
    assert len(table) == 2 * 3 * 2  # scenarios x points x policies
    assert sorted(table["rewards.safety_base"].unique()) == [-100, 0, 100]
    for m in ("collisions", "mean_speed", "total_reward", "time_ttc_below_4s"):
        assert (table[f"{m}_ci_low"] <= table[m] + 1e-9).all()
        assert (table[m] <= table[f"{m}_ci_high"] + 1e-9).all()
    rankings = pd.read_csv(sweep_dir / "rankings.csv")
    assert set(rankings.other) == {"egt"} and len(rankings) == 2 * 3 * 4


def test_every_point_starts_from_the_same_initial_states(sweep_dir):
    """Common random numbers: step 0 is identical at every point, for every policy."""
    starts = []
    for folder in _point_folders(sweep_dir):
        t = pd.read_parquet(folder / "trajectories.parquet")
        assert set(t.step) == {0}  # only the initial states are kept
        starts.append(t.sort_values(["policy", "run", "vehicle"])[["run", "vehicle", "x", "v",
                                                                   "lane"]]
                      .reset_index(drop=True))
    for other in starts[1:]:
        pd.testing.assert_frame_equal(starts[0], other)
    # ...and the swept value is what differs: the total reward moves with the safety base.
    table = pd.read_csv(sweep_dir / "sensitivity.csv")
    cegt = table[(table.policy == "cegt") & (table.scenario == "case1")]
    assert cegt.total_reward.nunique() == 3


def test_rerun_skips_complete_points_and_writes_the_same_bytes(sweep_dir):
    files = {p: p.stat().st_mtime_ns for p in (sweep_dir / "data").rglob("*.parquet")}
    outputs = {p: p.read_bytes() for p in [sweep_dir / "sensitivity.csv",
                                           sweep_dir / "rankings.csv",
                                           *(sweep_dir / "figures").glob("*.png")]}
    assert main(["sensitivity", *SWEEP, "--out", str(sweep_dir)]) == 0
    assert {p: p.stat().st_mtime_ns for p in files} == files
    for path, data in outputs.items():
        assert path.read_bytes() == data, path


def test_an_interrupted_sweep_redoes_only_the_missing_point(sweep_dir, tmp_path, capsys):
    out = tmp_path / "s"  # a copy: the shared sweep stays whole for the other tests
    shutil.copytree(sweep_dir, out)
    victim = _point_folders(out)[0]
    (victim / "manifest.json").unlink()
    table = (out / "sensitivity.csv").read_bytes()
    assert main(["sensitivity", *SWEEP[:-1], "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert sum(line.endswith(": done") for line in lines) == 1
    assert sum(line.endswith("complete, skipped") for line in lines) == 5
    assert (out / "sensitivity.csv").read_bytes() == table


def test_two_parameter_grid_draws_heatmaps(tmp_path):
    out = tmp_path / "grid"
    assert main(["sensitivity", "--param", "rewards.safety_base=-100:100:2", "--param",
                 "collision.d_safe=5:7:2", "--policy", "cegt,egt", "--runs", "2", "--duration",
                 "1", "--scenario", "case1", "--out", str(out), "--quiet"]) == 0
    table = pd.read_csv(out / "sensitivity.csv")
    assert len(table) == 4 * 2
    pairs = set(zip(table["rewards.safety_base"], table["collision.d_safe"], strict=True))
    assert pairs == {(-100, 5), (-100, 7), (100, 5), (100, 7)}
    assert (out / "figures" / "case1_rewards.safety_base_collision.d_safe.png").is_file()


@pytest.mark.parametrize("param, message", [
    ("rewards.nope=1:2", "unknown field"),
    ("nosection.x=1:2", "unknown section"),
    ("rewards.safety_base", "section.field=LOW:HIGH"),
    ("rewards.safety_base=1", "LOW:HIGH"),
    ("rewards.safety_base=a:2", "must be numbers"),
    ("rewards.safety_base=2:1", "must be <"),
    ("rewards.safety_base=1:2:1", "STEPS"),
    ("road.periodic=0:1", "not a numeric field"),
    ("rewards.gamma=0:0.5:2", "rewards.gamma"),
    ("rewards.safety_base=-1:1:3:log", "LOW > 0"),
    ("causal.cm=0.1:1:3:lin", "LOW:HIGH:STEPS:log"),
])
def test_bad_param_is_one_line_exit_2_and_nothing_written(tmp_path, capsys, param, message):
    out = tmp_path / "bad"
    assert main(["sensitivity", "--param", param, "--runs", "2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not out.exists()


def test_three_params_are_refused(tmp_path, capsys):
    args = ["sensitivity", "--out", str(tmp_path / "x")]
    for key in ("rewards.safety_base", "collision.d_safe", "causal.cm"):
        args += ["--param", f"{key}=1:2"]
    assert main(args) == 2
    assert "once" in capsys.readouterr().err


def test_integer_fields_are_swept_on_distinct_integers():
    assert parse_param("nash.max_iterations=1:3:5").values == (1, 2, 3)


def test_log_spacing():
    param = parse_param("causal.cm=0.01:1:3:log")
    assert param.values == (0.01, 0.1, 1.0) and param.log
