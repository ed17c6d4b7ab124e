"""`cegt bench`: every case gives one JSON line with the keys the scale issue names."""

from __future__ import annotations

import json

import pytest

from cegt import bench
from cegt.bench import Case, measure

KEYS = {"case", "policy", "vehicles", "runs", "steps", "vehicle_steps_per_s", "peak_rss_mb"}


@pytest.mark.parametrize("case", [
    Case("case1", "cegt", 4, 20, 10, 2),
    Case("case1", "reference", 4, 1, 5, 1),
    Case("highway", "nash", 30, 1, 5, 1),
    Case("highway", "cegt", 50, 1, 10, 1, "streamed"),
    Case("highway", "sumo-krauss", 30, 1, 5, 1),
])
def test_a_case_measures_throughput_and_memory(case):
    row = json.loads(json.dumps(measure(case)))
    assert KEYS <= set(row)
    assert row["case"] == case.case and row["policy"] == case.policy
    if row["vehicle_steps_per_s"] is None:  # only a missing optional reference
        assert case.policy == "sumo-krauss" and "pip install" in row["note"]
        return
    assert row["vehicle_steps_per_s"] > 0 and row["peak_rss_mb"] > 0
    assert row["vehicle_steps_per_s"] == pytest.approx(
        case.vehicles * case.runs * case.steps / row["seconds"], rel=1e-3)


def test_the_case_list_covers_every_policy_both_references_and_the_memory_run():
    full = bench.cases()
    assert {c.policy for c in full} == set(bench.POLICIES) | {"reference", "sumo-krauss"}
    assert sorted({c.vehicles for c in full if c.case == "highway"}) == [100, 1000, 10000]
    assert any(c.recording == "streamed" and c.vehicles == 10000 and c.steps == 1000 for c in full)
    assert all(c.runs == 1000 for c in full if c.case == "case1" and c.policy != "reference")
