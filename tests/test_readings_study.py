"""`cegt readings` on a tiny grid, its statistics on hand-made pairs, and the gaps objective of
`cegt calibrate --objective gaps`."""

from __future__ import annotations

import csv
import json

import numpy as np
import pandas as pd
import pytest

from cegt.cli import main
from cegt.config import ConfigError
from cegt.experiments import calibrate, readings

# Its module fixtures are built on one xdist worker only (`--dist loadgroup`, pyproject.toml).
pytestmark = pytest.mark.xdist_group("test_readings_study")

TINY = ["--quick", "--runs", "4", "--constants", "default", "--readings", "baseline,R1-beta50",
        "--quiet"]


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("readings") / "r"
    assert main(["readings", "--out", str(out), *TINY]) == 0
    return out


def test_table_has_a_row_per_cell_and_metric(study_dir):
    table = pd.read_csv(study_dir / "readings.csv")
    assert list(table.columns) == readings.TABLE_COLUMNS
    cells = table[["constants", "case", "reading", "against"]].drop_duplicates()
    assert len(cells) == 1 * 2 * 2 * 2
    assert set(table.reading) == {"baseline", "R1-beta50"} and set(table.case) == {"case1",
                                                                                   "case2"}
    assert set(table.against) == set(readings.AGAINST)
    assert (table.groupby(["case", "reading", "against"]).metric.apply(tuple)
            == readings.METRICS).all()
    assert (table.n == 4).all()
    assert set(table.direction) == {"less", "greater"}
    text = (study_dir / "readings.md").read_text()
    assert text.count("| default | case") == 8 and "Against `egt-matched`" in text
    for name in ("readings.html", "figures/readings.png", "figures/readings.pdf", "readings.json"):
        assert (study_dir / name).is_file(), name
    assert "data:image/png;base64," in (study_dir / "readings.html").read_text()


def test_cells_pair_cegt_and_egt_on_the_same_initial_states(study_dir):
    from cegt.results import load_results

    res = load_results(study_dir / "data/default/case2/R1-beta50")
    start = res.trajectories[res.trajectories.step == 0]
    mine = start[start.policy == "cegt"].sort_values(["run", "vehicle"])
    theirs = start[start.policy == "egt"].sort_values(["run", "vehicle"])
    assert np.array_equal(mine[["x", "v"]].to_numpy(), theirs[["x", "v"]].to_numpy())
    assert res.config.causal.beta == 50.0
    assert "total_reward_no_causal" in res.runs.columns
    # The matched control: EGT alone, same switches and initial states, imitating at CEGT's rate.
    control = load_results(study_dir / "data/default/case2/R1-beta50/matched")
    assert set(control.runs.policy) == {"egt"} and control.config.causal.beta == 50.0
    assert control.config.evolution.p_imitation == readings.matched_rate(res) != 0.5
    first = control.trajectories[control.trajectories.step == 0].sort_values(["run", "vehicle"])
    assert np.array_equal(first[["x", "v"]].to_numpy(), mine[["x", "v"]].to_numpy())


def test_rerun_skips_complete_cells_and_redoes_a_broken_one(study_dir, capsys):
    table = (study_dir / "readings.csv").read_bytes()
    assert main(["readings", "--out", str(study_dir), *TINY[:-1]]) == 0
    log = capsys.readouterr().out
    assert log.count("complete, skipped") == 4 and ": done" not in log
    assert (study_dir / "readings.csv").read_bytes() == table
    (study_dir / "data/default/case1/baseline/manifest.json").unlink()
    assert main(["readings", "--out", str(study_dir), *TINY[:-1]]) == 0
    log = capsys.readouterr().out
    assert log.count("complete, skipped") == 3
    assert "default/case1/baseline: done" in log
    assert (study_dir / "readings.csv").read_bytes() == table
    (study_dir / "data/default/case2/baseline/matched/manifest.json").unlink()  # no control
    assert main(["readings", "--out", str(study_dir), *TINY[:-1]]) == 0
    log = capsys.readouterr().out
    assert log.count("complete, skipped") == 3 and "default/case2/baseline: done" in log
    assert (study_dir / "readings.csv").read_bytes() == table


def test_unknown_reading_or_constants_is_refused(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["readings", "--out", str(out), "--readings", "R9", "--quiet"]) == 2
    assert "--readings R9: unknown" in capsys.readouterr().err
    assert main(["readings", "--out", str(out), "--constants", "nope", "--quiet"]) == 2
    assert "--constants nope: unknown" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(ConfigError, match="name at least one"):
        readings.make_study(readings=",")


def test_every_reading_names_existing_switches():
    for reading in readings.READINGS:
        assert readings.available(reading, "case1"), reading.name


# ---------------------------------------------------------------- statistics


def test_rank_biserial_by_hand():
    # Non-zero differences 1, -2, 3: ranks 1, 2, 3; T+ = 4, T- = 2; r = (4 - 2) / 6.
    assert readings.rank_biserial(np.array([1.0, -2.0, 3.0, 0.0])) == pytest.approx(1 / 3)
    assert readings.rank_biserial(np.array([-1.0, -1.0, -3.0])) == -1.0
    assert readings.rank_biserial(np.zeros(5)) == 0.0
    # Ties among the non-zero differences take their average rank: |d| = 2, 2, 1 -> 2.5, 2.5, 1.
    assert readings.rank_biserial(np.array([2.0, -2.0, 1.0, 0.0])) == pytest.approx(1 / 6)
    rows = np.array([[1.0, -2.0, 3.0, 0.0], [0.0, 0.0, 0.0, 0.0], [-1.0, -1.0, -3.0, 2.0]])
    assert np.allclose(readings.rank_biserial(rows),
                       [readings.rank_biserial(r) for r in rows])


def test_compare_judges_in_the_paper_direction():
    rng = np.random.Generator(np.random.PCG64(3))
    egt = rng.uniform(1.0, 3.0, 40)
    cegt = egt - rng.uniform(0.2, 0.6, 40)  # CEGT lower on every run
    fewer = readings.compare(cegt, egt, "less", seed=1)
    diff = cegt - egt
    assert fewer["holds"] and not fewer["worse"] and fewer["p_value"] < 1e-6
    assert fewer["mean_diff"] == pytest.approx(diff.mean())
    assert fewer["diff_ci_low"] <= diff.mean() <= fewer["diff_ci_high"] < 0
    assert fewer["rank_biserial"] == -1.0 and fewer["rb_ci_high"] == -1.0
    # Judged as a reward (more is better) the same pairs say CEGT is worse.
    more = readings.compare(cegt, egt, "greater", seed=1)
    assert not more["holds"] and more["worse"] and more["p_value"] > 0.99
    same = readings.compare(egt, egt, "less", seed=1)
    assert not same["holds"] and not same["worse"] and same["p_value"] == 1.0


# ---------------------------------------------------------------- the gaps objective


def _perfect() -> dict:
    metrics = {}
    for case, k, k_egt in (("case1", 1.5, 2.8), ("case2", 0.4, 2.5)):
        metrics.update({f"{case}_collisions": k, f"{case}_egt_collisions": k_egt,
                        f"{case}_av_speed": 12.0, f"{case}_causal_bound": 0.05,
                        f"{case}_settling": 2.0})
    metrics["case1_reward_gap"] = calibrate.TARGET_REWARD_RATIO - 1.0
    return metrics


def test_gaps_objective_is_zero_at_the_paper_and_grows_with_each_miss():
    metrics = _perfect()
    out = calibrate.gap_terms(metrics)
    assert out["objective"] == 0.0 and out["matches"] == len(calibrate.term_names("gaps")) == 11
    misses = {"case1_egt_collisions": 2.8 - 0.7,   # one tolerance (25 %) off
              "case2_egt_collisions": 2.5 + 0.625,
              "case1_reward_gap": calibrate.TARGET_REWARD_RATIO - 1.0 - calibrate.SCALE_REWARD_RATIO,
              "case2_collisions": 0.4 + 0.25,
              "case1_av_speed": 16.0}
    previous = 0.0
    for n, (key, value) in enumerate(misses.items(), 1):
        metrics[key] = value
        out = calibrate.gap_terms(metrics)
        assert out["objective"] == pytest.approx(n) and out["objective"] > previous, key
        previous = out["objective"]
    metrics["case1_egt_collisions"] = 0.0  # EGT as safe as the defaults: a large miss
    assert calibrate.gap_terms(metrics)["objective"] > previous + 10


def test_beats_needs_both_cases_and_the_reward():
    row = {"case1_collisions": 1.0, "case1_egt_collisions": 2.0, "case1_p_collisions": 0.01,
           "case2_collisions": 0.3, "case2_egt_collisions": 1.0, "case2_p_collisions": 0.01,
           "case1_p_reward": 0.01, "case1_reward_gap": 0.4}
    assert calibrate.beats(row)
    assert not calibrate.beats({**row, "case2_p_collisions": 0.2})
    assert not calibrate.beats({**row, "case1_p_reward": 0.2})


def test_gaps_space_keeps_the_default_space_and_adds_the_readings():
    space = calibrate.gaps_space()
    keys = [d.key for d in space]
    assert keys[:len(calibrate.SPACE)] == [d.key for d in calibrate.SPACE]
    assert {"evolution.p_imitation", "causal.adjustment", "causal.reward_history",
            "causal.positions", "metrics.collision_count"} <= set(keys)
    beta = next(d for d in space if d.key == "causal.beta")
    assert beta.high == 50.0
    switch = next(d for d in space if d.key == "rewards.penalty_in_trials")
    assert switch.value(0.0) is True and switch.value(0.99) is False
    assert switch.parse("False") is False and switch.unit(switch.value(0.7)) == 0.75
    assert "objective" not in calibrate.Settings().as_dict(5)  # old folders still resume


def test_gaps_calibration_end_to_end(tmp_path, capsys):
    out = tmp_path / "g"
    args = ["calibrate", "--objective", "gaps", "--out", str(out), "--budget", "3", "--runs", "2",
            "--duration", "0.5"]
    assert main([*args, "--quiet"]) == 0
    with open(out / "evaluations.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3 and "causal.adjustment" in rows[0] and "case1_z_reward_gap" in rows[0]
    best = json.loads((out / "best.json").read_text())
    assert best["command"].endswith("--objective gaps")
    text = (out / "case1-gaps.toml").read_text()
    assert text.startswith("# case1-gaps") and "CEGT beats EGT" in (out / "calibration.md") \
        .read_text()
    assert (out / "figures/projections.png").is_file()
    assert set(best["matched"]) == {"case1", "case2"}
    assert "the matched control" in (out / "calibration.md").read_text()
    assert main(args) == 0  # the rerun reads the switches back and evaluates nothing again
    assert "evaluation(s)" not in capsys.readouterr().out
