"""`cegt calibrate` end to end on a tiny budget; the shipped calibrated presets; `--preset`."""

from __future__ import annotations

import csv
import dataclasses
import json

import pytest

from cegt import scenarios
from cegt.cli import main
from cegt.config import Config, ConfigError
from cegt.experiments import calibrate
from cegt.experiments.paper import paper_experiments, preset_cases

# Its module fixtures are built on one xdist worker only (`--dist loadgroup`, pyproject.toml).
pytestmark = pytest.mark.xdist_group("test_calibrate")

TINY = ["--budget", "6", "--runs", "3", "--duration", "1", "--quiet"]
BASELINE_SECTIONS = ("nash", "stackelberg", "idm", "mobil")


@pytest.fixture(scope="module")
def calib_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("calib") / "c"
    assert main(["calibrate", "--out", str(out), *TINY]) == 0
    return out


def _rows(folder):
    with open(folder / "evaluations.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_outputs_and_presets(calib_dir):
    for name in ("evaluations.csv", "best.json", "calibration.json", "calibration.md",
                 "case1-calibrated.toml", "case2-calibrated.toml", "figures/convergence.png",
                 "figures/projections.png"):
        assert (calib_dir / name).is_file(), name
    rows = _rows(calib_dir)
    assert [int(r["index"]) for r in rows] == list(range(6))
    assert rows[0]["phase"] == "default" and {r["phase"] for r in rows[1:4]} == {"lhs"}
    best = json.loads((calib_dir / "best.json").read_text())
    assert best["objective"] == min(float(r["objective"]) for r in rows)
    text = (calib_dir / "case2-calibrated.toml").read_text()
    assert text.startswith("# case2-calibrated") and "# command: cegt calibrate" in text
    config = scenarios.resolve(str(calib_dir / "case2-calibrated.toml"))
    assert config.scenario.name == "case2-calibrated" and config.road.n_lanes == 2
    for key, value in best["values"].items():
        section, name = key.split(".")
        assert getattr(getattr(config, section), name) == value
    for section in BASELINE_SECTIONS:  # the baselines' own parameters are never calibrated
        assert getattr(config, section) == getattr(Config(), section)


def test_objective_simulates_only_cegt(monkeypatch):
    seen = []
    real = calibrate.simulate

    def spy(*args, policies=None, **kwargs):
        seen.append(policies)
        return real(*args, policies=policies, **kwargs)
    monkeypatch.setattr(calibrate, "simulate", spy)
    result = calibrate.evaluate(calibrate.default_values(), calibrate.Settings(2, 0, 1.0))
    assert seen == ["cegt", "cegt"] and result["objective"] >= 0
    assert {d.key.split(".")[0] for d in calibrate.SPACE}.isdisjoint(BASELINE_SECTIONS)


def test_rerun_and_interrupted_run_reach_the_same_answer(calib_dir, tmp_path, capsys):
    evaluations = (calib_dir / "evaluations.csv").read_bytes()
    best = (calib_dir / "best.json").read_bytes()
    assert main(["calibrate", "--out", str(calib_dir), *TINY[:-1]]) == 0
    assert "evaluation(s)" not in capsys.readouterr().out  # nothing was evaluated again
    assert (calib_dir / "evaluations.csv").read_bytes() == evaluations
    assert (calib_dir / "best.json").read_bytes() == best
    # Interrupted after three evaluations: the rerun computes only the other three.
    cut = tmp_path / "cut"
    cut.mkdir()
    lines = evaluations.decode().splitlines(keepends=True)
    (cut / "evaluations.csv").write_text("".join(lines[:4]))
    (cut / "calibration.json").write_bytes((calib_dir / "calibration.json").read_bytes())
    assert main(["calibrate", "--out", str(cut), *TINY[:-1]]) == 0
    log = capsys.readouterr().out
    done = [int(line.split(": ")[1].split()[0]) for line in log.splitlines()
            if "evaluation(s)" in line]
    assert sum(done) == 3, log
    assert (cut / "evaluations.csv").read_bytes() == evaluations
    assert json.loads((cut / "best.json").read_text())["values"] == \
        json.loads(best)["values"]


def test_other_settings_in_the_same_folder_are_refused(calib_dir, capsys):
    assert main(["calibrate", "--out", str(calib_dir), "--budget", "7", *TINY[2:]]) == 2
    assert "other settings (budget)" in capsys.readouterr().err


def test_objective_terms():
    metrics = {}
    for case, k in (("case1", 1.5), ("case2", 0.4)):
        metrics.update({f"{case}_collisions": k, f"{case}_av_speed": 12.0,
                        f"{case}_causal_bound": 0.08, f"{case}_settling": 2.0})
    assert calibrate.terms(metrics)["objective"] == 0.0
    metrics["case1_collisions"] = 1.5 + 0.375  # one tolerance off
    metrics["case2_settling"] = 3.5  # one scale (0.5 s) off
    out = calibrate.terms(metrics)
    assert out["objective"] == pytest.approx(2.0) and out["matches"] == 8


def test_paper_preset_selects_the_case_presets():
    assert preset_cases() == ("case1", "case2")
    assert preset_cases("paper") == ("case1-paper", "case2-paper")
    with pytest.raises(ConfigError, match="--preset nope"):
        preset_cases("nope")
    names = {e.name: e.scenario for e in paper_experiments(2, 2, True, "paper")}
    assert names["case1"] == "case1-paper" and names["case2_p300"] == "case2-paper"


@pytest.mark.skipif("case1-calibrated" not in scenarios.PRESETS, reason="no calibrated preset")
def test_shipped_calibrated_presets_are_valid_and_share_their_constants():
    one, two = scenarios.preset("case1-calibrated"), scenarios.preset("case2-calibrated")
    assert (one.road.n_lanes, two.road.n_lanes) == (1, 2)
    for section in BASELINE_SECTIONS:
        assert getattr(one, section) == getattr(Config(), section)
    shared = [d.key.split(".") for d in calibrate.SPACE]
    assert [getattr(getattr(one, s), f) for s, f in shared] == \
        [getattr(getattr(two, s), f) for s, f in shared]
    assert dataclasses.replace(one, scenario=two.scenario, road=two.road,
                               vehicles=two.vehicles) == two


def test_side_by_side_table_keeps_claims_in_order():
    import pandas as pd

    from cegt.experiments.job import comparison_markdown
    from cegt.experiments.reproduction import comparison_table

    base = pd.DataFrame({"claim": ["a", "b"], "experiment": ["case1", "case1"],
                         "figure": ["Fig. 9", "Fig. 9"], "paper": ["1.5", "CEGT < egt"],
                         "ours": [0.0, -0.2], "verdict": ["not reproduced", "reproduced"]})
    other = base.assign(ours=[1.4, 0.1], verdict=["reproduced", "not reproduced"])
    both = comparison_table({"default": base, "calibrated": other})
    assert list(both["verdict (calibrated)"]) == ["reproduced", "not reproduced"]
    text = comparison_markdown(both, ["default", "calibrated"])
    assert "- calibrated: reproduced 1, not reproduced 1" in text
    with pytest.raises(ValueError, match="other claims"):
        comparison_table({"default": base, "calibrated": other.iloc[::-1]})


def test_paper_refuses_a_bad_preset_or_beside_before_simulating(tmp_path, capsys):
    out = tmp_path / "p"
    assert main(["paper", "--preset", "nope", "--out", str(out), "--quiet"]) == 2
    assert "--preset nope" in capsys.readouterr().err
    assert main(["paper", "--beside", str(tmp_path / "none"), "--out", str(out), "--quiet"]) == 2
    assert "not a finished `cegt paper` folder" in capsys.readouterr().err
    assert not (out / "data").exists()
