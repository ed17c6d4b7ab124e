"""The vectorised engine against the slow per-vehicle reference (tests/reference.py).

Random small scenarios (1-5 vehicles, 1-3 lanes, lane changers, both policies, random parameters
within their valid ranges) must give, on both engine paths (compiled kernels and pure numpy), the
same trajectories, rewards, causal quantities, decisions, collisions and per-run metrics to 1e-9.
Fixed scenarios make sure collisions, multi-pair contact, completed lane changes and the literal
`paper` presets are exercised. Set CEGT_EXAMPLES to run more random scenarios than the default 120.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cegt
from cegt.policies import make_policy
from cegt.simulate import simulate_batch

from . import reference as ref
from .conftest import finite, with_

TOL = 1e-9
RTOL = 1e-12  # for huge values only (a TTC with a closing speed of 1e-40 m/s)


def assert_close(engine, expected, what: str, rtol: float = RTOL) -> None:
    """Equal to TOL + rtol |expected|, NaN where NaN, the same infinity where infinite."""
    e = np.asarray(engine, dtype=float)
    f = np.asarray(expected, dtype=float)
    assert e.shape == f.shape, f"{what}: shape {e.shape} != {f.shape}"
    nan_e, nan_f = np.isnan(e), np.isnan(f)
    assert (nan_e == nan_f).all(), f"{what}: NaN at {np.argwhere(nan_e != nan_f)[:5].tolist()}"
    inf_e, inf_f = np.isinf(e), np.isinf(f)
    assert (inf_e == inf_f).all() and (e[inf_e] == f[inf_f]).all(), f"{what}: infinities differ"
    ok = ~(nan_e | inf_e)
    e, f = np.where(ok, e, 0.0), np.where(ok, f, 0.0)
    bad = np.abs(e - f) > TOL + rtol * np.abs(f)
    where = np.argwhere(bad)
    assert not bad.any(), (f"{what}: {bad.sum()} values differ, first at (step, vehicle) "
                           f"{where[0].tolist()}: engine {e[tuple(where[0])]!r} reference "
                           f"{f[tuple(where[0])]!r}")


def check(engine_paths, config: cegt.Config, policy: str, seed: int, runs: list[int]):
    """Run the reference and the engine (on each of its paths, `engine_paths.names`); assert
    every recorded quantity agrees; return the engine's batch (default path)."""
    expected = [ref.simulate_run(config, policy, seed, run) for run in runs]
    batches = []
    for path in engine_paths.names:
        with engine_paths.on(path):
            batch = simulate_batch(config, make_policy(policy, config), seed, np.array(runs))
        batches.append(batch)
        for b, (run, expect) in enumerate(zip(runs, expected, strict=True)):
            where = f"{path} run {run}"
            for key in ref.TRAJ:
                assert_close(batch.trajectories[key][:, b, :], expect.traj[key],
                             f"{where} {key}")
            for key in ("c_bar", "colliding_pairs", "collision_events"):
                assert_close(batch.steps[key][:, b], expect.steps[key], f"{where} steps.{key}")
            assert_close(batch.steps["e_causal"][:, b], expect.steps["e_causal"],
                         f"{where} steps.e_causal", rtol=1e-9)
            for key, value in expect.summary.items():
                assert_close(batch.run_summary[key][b], value, f"{where} runs.{key}")
            assert batch.vehicle_summary["collisions"][b].tolist() == expect.vehicle_events
    return batches[0]


# ---------------------------------------------------------------- random scenarios


@st.composite
def scenarios(draw):
    """A valid small configuration: platoon (case1/case2-like) or density placement."""
    base = cegt.preset(draw(st.sampled_from(["case1", "case2", "case1-paper", "case2-paper"])))
    n = draw(st.integers(1, 5))
    density = draw(st.integers(0, 5)) == 0
    n_lanes = draw(st.integers(1, 3)) if density else draw(st.integers(1, 2))
    if density:
        initial = ()
        lanes = [i % n_lanes for i in range(n)]  # before renumbering; targets need not be adjacent
    else:
        initial = tuple(draw(st.lists(st.integers(0, n_lanes - 1), min_size=n, max_size=n))) \
            if n_lanes > 1 and draw(st.booleans()) else ()
        lanes = list(initial) if initial else [0] * n
    changers = draw(st.lists(st.integers(1, n), unique=True, max_size=n)) if n_lanes > 1 else []
    if density:
        targets = [draw(st.integers(0, n_lanes - 1)) for _ in changers]
    else:
        targets = [1 - lanes[av - 1] for av in changers]
    dt = draw(st.sampled_from([0.05, 0.1, 0.2, 0.25]))
    steps = draw(st.integers(20, 60))
    v_lo, v_hi = sorted((draw(finite(0, 30)), draw(finite(0, 30))))
    g_lo, g_hi = sorted((draw(finite(0, 20)), draw(finite(0, 20))))
    v_min = draw(st.sampled_from([0.0, 0.0, 2.0]))
    v_max = draw(finite(max(v_min, 5.0), 35.0))
    paper = base.scenario.name.endswith("paper")
    a_min, a_max = (-math.inf, math.inf) if paper else (-draw(finite(0, 10)), draw(finite(0, 6)))
    return with_(
        base,
        road=dict(n_lanes=n_lanes),
        vehicles=dict(n_vehicles=n, placement="density" if density else "platoon",
                      density=draw(finite(20, 150)), speed_low=v_lo, speed_high=v_hi,
                      gap_low=g_lo, gap_high=g_hi, initial_lanes=initial,
                      lane_changers=tuple(changers), target_lanes=tuple(targets)),
        dynamics=dict(dt=dt, duration=steps * dt, v_min=v_min, v_max=v_max, a_min=a_min,
                      a_max=a_max),
        rewards=dict(safety_base=draw(finite(-200, 0)), efficiency_base=draw(finite(0, 20)),
                     gamma=draw(finite(0.05, 0.95)), lam=draw(finite(0.1, 2)),
                     collision_penalty=draw(finite(-300, 0)),
                     safety_horizon=dt if paper else draw(finite(0.05, 2.0))),
        causal=dict(w_c=draw(finite(0, 1)), cm=draw(finite(0, 0.5)), alpha=draw(finite(-0.3, 0.3)),
                    beta=draw(finite(0, 10)), window=draw(st.sampled_from([0, 0, 3, 5, 12]))),
        evolution=dict(p_imitation=draw(finite(0, 1)), vicinity=draw(finite(0, 100)),
                       sigma=draw(finite(0, 1)), trial_range=draw(st.sampled_from([0.0, 1.0, 2.0])),
                       trial_step=draw(st.sampled_from([0.1, 0.25, 0.5]))),
        lane_change=dict(probability=draw(st.sampled_from([0.1, 0.5, 1.0])),
                         time_gap=draw(finite(0, 1.5)), duration=draw(finite(0.3, 4.0))),
        collision=dict(d_safe=draw(finite(3, 9)), lateral_threshold=draw(finite(1.5, 3.5)),
                       slowdown=draw(finite(0.5, 1)), min_spacing=draw(finite(0, 1))),
    )


@settings(max_examples=int(os.environ.get("CEGT_EXAMPLES", 120)), deadline=None,
          database=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(config=scenarios(), policy=st.sampled_from(["cegt", "egt"]), seed=st.integers(0, 2**31),
       first_run=st.integers(0, 50))
def test_engine_matches_reference_on_random_scenarios(engine_paths, config, policy, seed, first_run):
    check(engine_paths, config, policy, seed, [first_run, first_run + 3])


# ---------------------------------------------------------------- fixed scenarios


@pytest.mark.parametrize("policy", ["cegt", "egt"])
@pytest.mark.parametrize("name", ["case1", "case2", "case1-paper", "case2-paper"])
def test_presets_match_reference(engine_paths, name, policy):
    config = with_(cegt.preset(name), dynamics=dict(duration=4.0))
    check(engine_paths, config, policy, 11, [0, 1, 9])


@pytest.mark.parametrize("policy", ["cegt", "egt"])
def test_colliding_platoon_matches_reference(engine_paths, policy):
    """Tiny gaps and fast followers: contact, several pairs at once, events and slowdowns."""
    config = with_(cegt.preset("case1-paper"),
                   vehicles=dict(n_vehicles=5, gap_low=0.0, gap_high=1.0, speed_low=5.0,
                                 speed_high=30.0),
                   collision=dict(d_safe=7.0), dynamics=dict(duration=5.0))
    batch = check(engine_paths, config, policy, 5, [0, 1, 2])
    assert batch.run_summary["collisions"].sum() > 0
    assert batch.run_summary["contact_steps"].sum() > batch.run_summary["collisions"].sum()
    assert (batch.steps["colliding_pairs"] >= 2).any(), "some step should have several pairs"
    assert (batch.trajectories["reward_collision"] <= 2 * config.rewards.collision_penalty).any()


@pytest.mark.parametrize("policy", ["cegt", "egt"])
def test_lane_changers_match_reference(engine_paths, policy):
    """Two lanes, three changers with certain starts and short manoeuvres that complete."""
    config = with_(cegt.preset("case2"),
                   vehicles=dict(n_vehicles=5, initial_lanes=(0, 1, 0, 1, 0),
                                 lane_changers=(2, 3, 5), target_lanes=(0, 1, 1), gap_low=2.0,
                                 gap_high=30.0),
                   lane_change=dict(probability=0.5, duration=1.5, time_gap=0.2),
                   dynamics=dict(duration=6.0))
    batch = check(engine_paths, config, policy, 2, [0, 1, 2, 3])
    changes = batch.run_summary["lane_changes"]
    assert changes.sum() > 0
    tr = batch.trajectories
    assert (tr["changing_lane"][1:] & (np.abs(tr["vy"][1:]) > 0)).any()
    finished = (tr["lane"][-1] != tr["lane"][0]).any()
    assert finished, "some change should have completed"


@pytest.mark.parametrize("policy", ["cegt", "egt"])
def test_lane_changer_collides_in_both_lanes(engine_paths, policy):
    """A changer between two lanes of close traffic: contact across the lane boundary."""
    config = with_(cegt.preset("case2-paper"),
                   vehicles=dict(n_vehicles=4, initial_lanes=(1, 0, 1, 0), lane_changers=(2,),
                                 target_lanes=(1,), gap_low=0.0, gap_high=2.0),
                   lane_change=dict(probability=1.0, time_gap=0.0, duration=2.0),
                   collision=dict(d_safe=4.0), dynamics=dict(duration=4.0))
    check(engine_paths, config, policy, 8, [0, 1, 2, 3, 4])


@pytest.mark.parametrize("policy", ["cegt", "egt"])
def test_density_three_lanes_matches_reference(engine_paths, policy):
    """Density placement renumbers vehicles front to back; changes two lanes away, one at a time."""
    config = with_(cegt.preset("highway"),
                   vehicles=dict(n_vehicles=6, density=60.0, lane_changers=(1, 6),
                                 target_lanes=(2, 0)),
                   lane_change=dict(probability=1.0, duration=0.5, time_gap=0.0),
                   dynamics=dict(duration=3.0))
    check(engine_paths, config, policy, 4, [0, 1])


@pytest.mark.parametrize("window", [0, 4])
def test_causal_window_and_strong_influence_match_reference(engine_paths, window):
    """Large w_c and a steep sigmoid: the causal term moves P_imitation and so the decisions.
    w_c is not 1, so an influence that leaves out the weight (eq. 5) differs from the reference."""
    config = with_(cegt.preset("case1"), causal=dict(w_c=0.6, beta=10.0, cm=0.05, window=window),
                   dynamics=dict(duration=6.0))
    batch = check(engine_paths, config, "cegt", 21, [0, 1, 2])
    p = batch.trajectories["p_imitation"][1:]
    assert np.nanstd(p) > 0.05


def test_public_tables_match_reference():
    """cegt.simulate's tables: rows (policy, run, step, vehicle 1..N) hold the reference values."""
    config = with_(cegt.preset("case2"), dynamics=dict(duration=3.0))
    results = cegt.simulate(config, policies="egt,cegt", runs=2, seed=6)
    n = config.vehicles.n_vehicles
    for policy in ("egt", "cegt"):
        for run in (0, 1):
            expect = ref.simulate_run(config, policy, 6, run)
            rows = results.trajectories.query("policy == @policy and run == @run")
            rows = rows.sort_values(["step", "vehicle"])
            assert rows.vehicle.tolist() == list(range(1, n + 1)) * (config.n_steps + 1)
            for key in ("x", "y", "v", "reward", "cum_reward", "causal_influence",
                        "p_imitation", "in_collision"):
                assert_close(rows[key].to_numpy().reshape(-1, n), expect.traj[key], key)
            names = {0: "initial", 1: "imitation", 2: "mutation"}
            assert rows.decision.astype(str).tolist() == [
                names[k] for step in expect.traj["kind"] for k in step]
            summary = results.runs.query("policy == @policy and run == @run").iloc[0]
            assert summary.collisions == expect.summary["collisions"]
            assert summary.total_reward == pytest.approx(expect.summary["total_reward"], abs=TOL)
