"""`cegt bench`: every case gives one JSON line with the keys the scale issue names."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cegt import bench, bench_limit, rewards
from cegt.api import resolve_config
from cegt.bench import Case, measure
from cegt.policies.base import trial_offsets
from cegt.state import initial_state

KEYS = {"case", "policy", "vehicles", "runs", "steps", "vehicle_steps_per_s", "peak_rss_mb"}


@pytest.mark.parametrize("case", [
    Case("case1", "cegt", 4, 20, 10, 2),
    Case("case1", "reference", 4, 1, 5, 1),
    Case("highway", "nash", 30, 1, 5, 1),
    Case("highway", "cegt", 50, 1, 10, 1, "streamed"),
    Case("highway", "sumo-krauss", 30, 1, 5, 1),
    Case("highway", "sumo-bridge", 30, 1, 5, 1),
    Case("case1", "limit", 4, 20, 10, 2),
    Case("highway", "mixed", 30, 1, 5, 1),
    Case("highway", "external", 30, 1, 5, 1),
    Case("rl", "cegt", 21, 3, 2, 1),
    Case("rl", "engine", 21, 3, 2, 1),
    Case("rl", "highway-env", 21, 1, 2, 1),
])
def test_a_case_measures_throughput_and_memory(case):
    row = json.loads(json.dumps(measure(case)))
    assert KEYS <= set(row)
    assert row["case"] == case.case and row["policy"] == case.policy
    if row["vehicle_steps_per_s"] is None:  # only a missing optional reference
        assert case.policy.startswith("sumo-") and "pip install" in row["note"]
        return
    assert row["vehicle_steps_per_s"] > 0 and row["peak_rss_mb"] > 0
    frames = bench.bench_rl.FRAMES if case.case == "rl" else 1  # engine steps per env step
    assert row["vehicle_steps_per_s"] == pytest.approx(
        case.vehicles * case.runs * case.steps * frames / row["seconds"], rel=1e-3)
    if case.case == "rl":
        assert row["env_steps_per_s"] == pytest.approx(case.runs * case.steps / row["seconds"],
                                                       rel=1e-3)


def test_the_case_list_covers_every_policy_both_references_and_the_memory_run():
    full = bench.cases()
    assert {c.policy for c in full} == set(bench.POLICIES) | {
        "reference", "sumo-krauss", "sumo-bridge", "limit", "mixed", "external", "highway-env",
        "engine"}
    assert {(c.policy, c.runs) for c in full if c.case == "rl"} == {
        ("highway-env", 1), ("cegt", 1024), ("engine", 1024), ("cegt", 1)}
    assert {c.policy for c in bench.cases(quick=True)} == {c.policy for c in full}
    assert sorted({c.vehicles for c in full if c.case == "highway"}) == [25, 100, 1000, 10000]
    assert ("realtraffic", "cegt", 25) in {(c.case, c.policy, c.vehicles) for c in full}
    assert any(c.recording == "streamed" and c.vehicles == 10000 and c.steps == 1000 for c in full)
    assert all(c.runs == 1000 for c in full if c.case == "case1" and c.policy != "reference")
    assert {(c.case, c.policy, c.vehicles) for c in full} >= {
        ("case1", "limit", 4), ("highway", "mixed", 1000), ("highway", "external", 1000),
        ("highway", "sumo-krauss", 1000), ("highway", "sumo-bridge", 1000),
        ("highway", "stackelberg", 10000)}


def test_the_mixed_case_mixes_and_the_external_case_drives_with_the_example():
    mixed = Case("highway", "mixed", 30, 1, 5, 1)
    config = resolve_config("highway", "cegt", 1, 0, 0.5, mixed.overrides())
    assert config.drivers.share == 0.3 and config.drivers.background == "idm"
    assert bench._external_driver() == bench.EXTERNAL  # found in the source tree


def test_the_limit_kernel_takes_the_best_trial_of_the_safety_and_efficiency_terms():
    """One step of the kernel against the same rule written with the reward functions."""
    config = resolve_config("case1", "cegt", 50, 0, 1.0)
    state = initial_state(config, 0, np.arange(50))
    x, v = bench_limit.run(config, state.x, state.v, 1)
    dyn, r, ev = config.dynamics, config.rewards, config.evolution
    x1 = state.x + state.v * dyn.dt
    np.testing.assert_array_equal(x, x1)
    gap = np.full(x1.shape, np.inf)
    gap[:, 1:] = x1[:, :-1] - x1[:, 1:] - config.vehicles.length
    v_leader = np.zeros_like(state.v)
    v_leader[:, 1:] = state.v[:, :-1]
    trials = state.v[..., None] + trial_offsets(ev.trial_range, ev.trial_step)
    v_avg = (state.v.sum(axis=1)[:, None, None] - state.v[..., None] + trials) / x1.shape[1]
    d = rewards.predicted_gap(gap[..., None], v_leader[..., None], trials, r.safety_horizon)
    score = rewards.safety(d, r.safety_base) + rewards.efficiency(trials, v_avg, r.efficiency_base)
    score = np.where((trials >= dyn.v_min) & (trials <= dyn.v_max), score, -np.inf)
    best = np.take_along_axis(trials, score.argmax(axis=-1)[..., None], -1)[..., 0]
    want = np.clip(np.clip(best, state.v + dyn.a_min * dyn.dt, state.v + dyn.a_max * dyn.dt),
                   dyn.v_min, dyn.v_max)
    np.testing.assert_allclose(v, want, rtol=0, atol=1e-12)
    assert not np.array_equal(v, state.v)  # the choice moved the speeds


def _row(case, policy, vehicles, speed, recording="memory", runs=1):
    return {"case": case, "policy": policy, "vehicles": vehicles, "recording": recording,
            "runs": runs, "vehicle_steps_per_s": speed}


def test_the_ratios_are_computed_from_the_rows_of_the_run():
    rows = [_row("case1", "cegt", 4, 1000.0), _row("case1", "nash", 4, 250.0),
            _row("case1", "stackelberg", 4, 100.0), _row("case1", "idm", 4, 2000.0),
            _row("case1", "limit", 4, 2500.0),
            _row("highway", "cegt", 1000, 300.0), _row("highway", "idm", 1000, 600.0),
            _row("highway", "mixed", 1000, 150.0), _row("highway", "external", 1000, 90.0),
            _row("highway", "sumo-krauss", 1000, 50.0),
            _row("highway", "sumo-bridge", 1000, 40.0),
            _row("rl", "highway-env", 21, 10.0), _row("rl", "cegt", 21, 20_000.0, runs=1024),
            _row("rl", "engine", 21, 25_000.0, runs=1024), _row("rl", "cegt", 21, 50.0),
            _row("highway", "cegt", 10000, 1.0, "streamed"),  # not a memory run: ignored
            _row("highway", "stackelberg", 10000, None)]  # not measured
    got = {(r["ratio"], r["where"]): (r["value"], r["met"]) for r in bench.ratios(rows)}
    assert got == {
        ("nash/cegt", "case1, 4 vehicles"): (0.25, True),
        ("stackelberg/cegt", "case1, 4 vehicles"): (0.1, False),
        ("idm/cegt", "case1, 4 vehicles"): (2.0, True),
        ("idm/cegt", "highway, 1000 vehicles"): (2.0, True),
        ("idm/sumo-krauss", "highway, 1000 vehicles"): (12.0, True),
        ("stackelberg/sumo-krauss", "highway, 10000 vehicles"): (None, None),
        ("external/sumo-krauss", "highway, 1000 vehicles"): (1.8, False),
        ("sumo-bridge/sumo-krauss", "highway, 1000 vehicles"): (0.8, False),
        ("mixed/slower pure", "highway, 1000 vehicles"): (0.5, False),
        ("cegt/limit", "case1, 4 vehicles"): (0.4, False),
        ("rl 1024 envs/highway-env", "rl, 21 vehicles, 1024 envs"): (2000.0, True),
        ("rl 1 env/highway-env", "rl, 21 vehicles, 1 envs"): (5.0, False),
        ("rl env layer/engine", "rl, 21 vehicles, 1024 envs"): (0.8, True),
        ("realtraffic/highway", "realtraffic, 25 vehicles"): (None, None)}
    assert all(r["target"].startswith(">= ") for r in bench.ratios(rows))
    (mix,) = [r for r in bench.ratios(rows) if r["ratio"] == "mixed/slower pure"]
    assert mix["slower"] == "cegt"  # 300 against idm's 600


def test_a_run_prints_every_row_then_the_ratios_and_writes_them(monkeypatch, tmp_path):
    tiny = [Case("case1", "cegt", 4, 4, 5, 1), Case("case1", "limit", 4, 4, 5, 1)]
    monkeypatch.setattr(bench, "cases", lambda quick=False: tiny)
    printed = []
    bench.run(quick=True, json_path=str(tmp_path / "b.jsonl"), echo=printed.append)
    lines = [json.loads(t) for t in printed]
    assert [r["policy"] for r in lines[:2]] == ["cegt", "limit"]
    assert [r["ratio"] for r in lines[2:]] == [t[0] for t in bench.TARGETS]
    (limit,) = [r for r in lines[2:] if r["ratio"] == "cegt/limit"]
    assert limit["value"] == pytest.approx(  # the ratio is printed to 4 decimals
        lines[0]["vehicle_steps_per_s"] / lines[1]["vehicle_steps_per_s"], rel=1e-3, abs=5e-5)
    assert [json.loads(t) for t in (tmp_path / "b.jsonl").read_text().splitlines()] == lines


def test_scenes_rows_hold_every_scene_and_its_ratio_to_the_highway(tmp_path):
    printed = []
    rows = bench.scenes(vehicles=12, repetitions=1, drivers=("idm", "human"),
                        scene_names=("lanedrop",), json_path=str(tmp_path / "s.jsonl"),
                        echo=printed.append)
    assert [r["driver"] for r in rows] == ["idm", "human"]
    for row in rows:
        assert row["highway"] > 0 and row["lanedrop"] > 0
        assert row["lanedrop/highway"] == pytest.approx(row["lanedrop"] / row["highway"], 1e-3)
        assert row["met"] == (row["lanedrop/highway"] >= bench.SCENE_TARGET)
        assert (row["runs"], row["steps"]) == (2, 30)
    written = (tmp_path / "s.jsonl").read_text().splitlines()
    assert [json.loads(line) for line in written] == rows == [json.loads(p) for p in printed]
