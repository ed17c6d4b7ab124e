"""`cegt stress` end to end (--quick), its table against a direct simulation, the variant
mechanism, resuming, and bad input (one line, exit 2, nothing written)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import cegt
from cegt.cli import main
from cegt.experiments import stress

VARIANT = "cegt-soft=cegt,dynamics.a_max=1.0"  # a variant over a field that exists
ARGS = ["stress", "--quick", "--scenes", "braking", "--policy", "cegt,idm,cegt-soft",
        "--variant", VARIANT, "--runs", "3", "--quiet"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("stress") / "out"
    assert main(ARGS + ["--out", str(out)]) == 0
    return out


def test_outputs_exist(folder):
    for name in ("stress.csv", "stress.parquet", "stress_runs.csv", "stress_runs.parquet",
                 "stress.html", "stress.json", "configs/braking.toml"):
        assert (folder / name).is_file(), name
    for metric in stress.METRICS:
        assert (folder / "figures" / f"{metric}.png").stat().st_size > 1000
        assert (folder / "figures" / f"{metric}.pdf").is_file()
    page = (folder / "stress.html").read_text()
    assert page.index("Summary") < page.index("<figure")  # the page opens with its summary
    assert "braking" in page and "cegt-soft" in page and cegt.__version__ in page
    table = pd.read_parquet(folder / "stress.parquet")
    assert set(table.metric) == set(stress.METRICS)
    assert set(table.policy) == {"cegt", "idm", "cegt-soft"}
    assert set(table[table.scene == "braking"].level) == {4.0, 8.0}
    assert (table.runs[table.metric == "collisions"] == 3).all()


def test_table_matches_a_direct_simulation_of_one_cell(folder):
    runs = pd.read_parquet(folder / "stress_runs.parquet")
    cell = runs[(runs.scene == "braking") & (runs.level == 8.0) & (runs.policy == "idm")]
    res = cegt.simulate("braking", policies="idm", runs=3, seed=0, duration=stress.QUICK_DURATION,
                        overrides=["scripted.deceleration=8.0"])
    measured = res.vehicles[res.vehicles.vehicle != 1]  # AV 1 is the scripted leader
    np.testing.assert_array_equal(cell.collisions, res.runs.collisions.astype(float))
    np.testing.assert_allclose(
        cell.min_ttc, np.minimum(measured.groupby("run").min_ttc.min(), stress.TTC_CAP))
    np.testing.assert_allclose(cell.ttc_below_4s,
                               measured.groupby("run").time_ttc_below_4s.mean())
    tr = res.trajectories
    first, last = tr[tr.step == 0], tr[tr.step == tr.step.max()]
    front = first[first.vehicle != 1].groupby("run").x.max()
    x0 = first.set_index(["run", "vehicle"]).x
    x1 = last.set_index(["run", "vehicle"]).x
    section = front.reindex(x0.index.get_level_values("run")).to_numpy()
    crossed = ((x0.to_numpy() < section) & (x1.to_numpy() >= section)
               & (x0.index.get_level_values("vehicle") != 1))
    per_run = pd.Series(crossed, index=x0.index).groupby("run").sum()
    np.testing.assert_allclose(cell.throughput, per_run * 3600.0 / stress.QUICK_DURATION)
    # string ratio: the 10th follower's speed range over the leader's, after the brake starts
    after = tr[tr.t >= res.config.scripted.start - 1e-9]
    ranks = first.assign(rank=first.groupby("run").x.rank(ascending=False)).set_index(
        ["run", "vehicle"])["rank"]
    span = after.groupby(["run", "vehicle"]).v.agg(np.ptp)
    tenth = ranks[ranks == stress.PLATOON + 1].index
    np.testing.assert_allclose(cell.string_ratio,
                               span.loc[tenth].to_numpy() / span.xs(1, level="vehicle"))


def test_variant_is_its_policy_with_the_overrides(folder):
    variant = (folder / "data/braking/4/cegt-soft/config.toml").read_text()
    plain = (folder / "data/braking/4/cegt/config.toml").read_text()
    assert "a_max = 1.0" in variant and "a_max = 3.0" in plain
    assert 'policies = [\n    "cegt",\n]' in variant
    runs = pd.read_parquet(folder / "stress_runs.parquet")
    a = runs[(runs.policy == "cegt") & (runs.scene == "braking")].decel_demand.to_numpy()
    b = runs[(runs.policy == "cegt-soft") & (runs.scene == "braking")].decel_demand.to_numpy()
    assert not np.array_equal(a, b)  # the override reached the simulation


def test_rerun_resumes_and_redoes_a_lost_cell(folder):
    cell = folder / "data/braking/8/idm"
    kept = (folder / "data/braking/4/cegt/measures.parquet").stat().st_mtime_ns
    before = pd.read_parquet(cell / stress.MEASURES)
    (cell / "manifest.json").unlink()  # an interrupted cell
    study = stress.make_study("braking", "cegt,idm,cegt-soft", 3, quick=True,
                              variants=[VARIANT])
    done = []
    runs = stress.run_study(study, folder, on_done=lambda e, skipped: done.append((e.name,
                                                                                   skipped)))
    assert sorted(name for name, skipped in done if not skipped) == ["braking/8/idm"]
    assert (cell / "manifest.json").is_file()
    pd.testing.assert_frame_equal(pd.read_parquet(cell / stress.MEASURES), before)
    assert len(runs) == 6 * 3
    assert (folder / "data/braking/4/cegt/measures.parquet").stat().st_mtime_ns == kept


def test_predictive_variants_wait_for_their_fields():
    missing = stress.variant_available(stress.VARIANTS["cegt+ca"][1])
    study = stress.make_study(quick=True, scenes="case1")
    if missing is None:  # the [prediction] section is in this build
        assert "cegt+ca" in study.policies
    else:
        assert "cegt+ca" not in study.policies and "prediction" in missing
        with pytest.raises(cegt.ConfigError, match="cegt\\+ca: variant not available"):
            stress.make_study(quick=True, scenes="case1", policies="cegt+ca")
    assert study.policies[:6] == stress.BASE_POLICIES


@pytest.mark.parametrize("args, words", [
    (["--scenes", "tornado"], "unknown scene"),
    (["--variant", "x=cegt,scripted.profile=zigzag", "--policy", "x"], "scripted.profile"),
    (["--variant", "x=cegt,bogus.field=1", "--policy", "x"], "bogus"),
    (["--policy", "greedy"], "greedy"),
    (["--runs", "0"], "--runs"),
])
def test_bad_input_is_one_line_exit_2_nothing_written(tmp_path, capsys, args, words):
    out = tmp_path / "never"
    assert main(["stress", "--quick", "--scenes", "case1"][:2] + args
                + (["--scenes", "case1"] if "--scenes" not in args else [])
                + ["--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err
    assert not out.exists()


def test_bad_profile_field_on_the_simulate_command(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["simulate", "--scenario", "braking", "--set", "scripted.profile=zigzag",
                 "--runs", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "scripted.profile" in err and "brake" in err
    assert not out.exists()
