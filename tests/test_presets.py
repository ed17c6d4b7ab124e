"""Every preset runs, seeded and short, and produces well-formed tables."""

from __future__ import annotations

import math

import numpy as np
import pytest

import cegt

RUNS, DURATION, SEED = 2, 1.0, 0
POLICIES = ("cegt", "egt")

TRAJECTORY_COLUMNS = {
    "policy", "run", "step", "t", "vehicle", "lane", "x", "y", "v", "a", "gap", "ttc",
    "ttc_signed", "reward", "reward_safety", "reward_efficiency", "reward_cooperation",
    "a_causal", "cum_reward", "causal_influence", "p_imitation", "decision", "in_collision",
    "changing_lane"}
RUN_COLUMNS = {
    "policy", "run", "seed", "collisions", "contact_steps", "min_gap", "min_ttc",
    "time_ttc_below_4s", "mean_speed", "total_reward", "lane_changes", "imitation_share"}


def test_the_papers_cases_are_presets():
    assert {"case1", "case2", "case1-paper", "case2-paper"} <= set(cegt.PRESETS)
    c1, c2 = cegt.preset("case1"), cegt.preset("case2")
    assert c1.road.n_lanes == 1 and c1.vehicles.n_vehicles == 4 and not c1.vehicles.lane_changers
    assert c2.road.n_lanes == 2 and c2.vehicles.lane_changers == (3,)
    assert c2.vehicles.target_lanes == (1,)
    for name in ("case1-paper", "case2-paper"):
        paper = cegt.preset(name)
        assert paper.dynamics.a_min == -math.inf and paper.dynamics.a_max == math.inf
        assert paper.rewards.safety_horizon == paper.dynamics.dt
    assert c1.dynamics.a_min == -6.0 and c1.dynamics.a_max == 3.0
    assert c1.rewards.safety_horizon == 1.0
    with pytest.raises(cegt.ConfigError, match="case3"):
        cegt.preset("case3")


@pytest.mark.parametrize("name", sorted(cegt.PRESETS))
def test_preset_smoke_run(name):
    config = cegt.preset(name)
    assert config.scenario.name == name
    results = cegt.simulate(name, policies=",".join(POLICIES), runs=RUNS, seed=SEED,
                            duration=DURATION)
    n, steps = config.vehicles.n_vehicles, results.config.n_steps
    assert steps == round(DURATION / config.dynamics.dt)
    assert results.config.dynamics.duration == DURATION and results.config.run.runs == RUNS
    tr, runs = results.trajectories, results.runs

    assert TRAJECTORY_COLUMNS <= set(tr.columns)
    assert RUN_COLUMNS <= set(runs.columns)
    assert len(tr) == len(POLICIES) * RUNS * (steps + 1) * n
    assert len(runs) == len(POLICIES) * RUNS
    assert len(results.vehicles) == len(POLICIES) * RUNS * n
    assert len(results.steps) == len(POLICIES) * RUNS * (steps + 1)
    assert set(tr.policy.astype(str)) == set(POLICIES) == set(runs.policy.astype(str))
    assert sorted(set(tr.run)) == list(range(RUNS)) and (runs.seed == SEED).all()
    assert sorted(set(tr.vehicle)) == list(range(1, n + 1))
    np.testing.assert_allclose(tr.t, tr.step * config.dynamics.dt)

    for key in ("x", "y", "v", "a", "reward", "cum_reward", "causal_influence"):
        assert np.isfinite(tr[key]).all(), key
    dyn = config.dynamics
    assert tr.v.between(dyn.v_min, dyn.v_max).all()
    assert tr.lane.between(0, config.road.n_lanes - 1).all()
    start = tr[tr.step == 0]
    assert (start.decision.astype(str) == "initial").all() and (start.reward == 0).all()
    # The policy's own vehicles (a scene's scripted vehicles have their own driver).
    later = tr[(tr.step > 0) & (tr.driver.astype(str) == tr.policy.astype(str))]
    assert len(later) and later.decision.astype(str).isin(["imitation", "mutation"]).all()
    egt = later[later.policy == "egt"]
    assert (egt.p_imitation == config.evolution.p_imitation).all() and (egt.a_causal == 0).all()
    # AV 1 is the front-most at t = 0 (docs/model.md D13), in its lane.
    first = start[(start.policy == "cegt") & (start.run == 0)].set_index("vehicle")
    for lane in set(first.lane):
        in_lane = first[first.lane == lane]
        assert in_lane.x.is_monotonic_decreasing

    assert (runs.collisions >= 0).all() and (runs.collisions <= runs.contact_steps).all()
    assert ((runs.imitation_share >= 0) & (runs.imitation_share <= 1)).all()
    assert (runs.mean_speed > 0).all()
    final = tr[tr.step == steps].groupby(["policy", "run"], observed=True).cum_reward.sum()
    np.testing.assert_allclose(runs.set_index(["policy", "run"]).total_reward.loc[final.index],
                               final.to_numpy())
    summary = results.summary()
    assert list(summary.index) == list(POLICIES) and (summary.runs == RUNS).all()
