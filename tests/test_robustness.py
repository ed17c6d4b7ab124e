"""Numerical robustness: a 100,000-step run whose causal influence matches a two-pass Pearson
computation, no NaN or infinity where a number is due, and extreme but valid parameters that run
for every policy.

`check_numbers` is the documented contract of the recorded tables (README, "Output format";
docs/model.md D15): every float column is finite, except
- `gap` and `ttc_signed`: NaN exactly where the vehicle has no leader;
- `ttc`: +inf without a leader or without a closing speed (never NaN, never negative);
- `ttc_signed`: +-inf only at exactly equal speeds;
- `p_imitation`: NaN at step 0 and for the policies that do not imitate (Nash, Stackelberg, IDM);
- per run / vehicle: `min_ttc` may be +inf, `min_gap` NaN when no vehicle ever had a leader,
  `imitation_share` NaN for the policies that do not imitate;
- `steps`: a policy's own diagnostics are NaN in the rows of the other policies.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import cegt
from cegt.cli import main
from cegt.config import POLICY_NAMES

from .conftest import with_

EVOLUTIONARY = ("cegt", "egt")
COMMON_STEP_COLUMNS = ("c_bar", "e_causal", "colliding_pairs", "collision_events")


def check_numbers(results: cegt.Results) -> None:
    """Assert the documented NaN / infinity contract on every table of `results`."""
    t = results.trajectories
    floats = [c for c in t.columns if pd.api.types.is_float_dtype(t[c])]
    special = {"gap", "ttc", "ttc_signed", "p_imitation"}
    for col in set(floats) - special:
        assert np.isfinite(t[col]).all(), f"trajectories.{col} has NaN or inf"
    no_leader = t.gap.isna()
    assert not np.isinf(t.gap).any()
    assert (t.ttc.notna()).all() and (t.ttc >= 0).all()
    assert np.isinf(t.ttc[no_leader]).all()
    assert (t.ttc_signed.isna() == no_leader).all()
    infinite = np.isinf(t.ttc_signed)  # only at a zero closing speed, where the TTC is inf too
    assert (t.ttc_signed[infinite] > 0).all() and np.isinf(t.ttc[infinite]).all()
    # By the vehicle's own driver: in a mix (`[drivers]`) a CEGT run's IDM vehicles have no
    # P_imitation, and a CEGT run with drivers.share = 0 has none at all.
    driver = t.driver if "driver" in t.columns else t.policy
    evolutionary = driver.astype(str).isin(EVOLUTIONARY) & (t.step > 0)
    p = t.p_imitation
    assert p[evolutionary].between(0, 1).all(), "p_imitation of CEGT/EGT outside [0, 1] or NaN"
    assert p[~evolutionary].isna().all()

    runs = results.runs
    for col in [c for c in runs.columns if pd.api.types.is_float_dtype(runs[c])]:
        values = runs[col]
        if col == "min_ttc":
            assert (values.notna() & (values >= 0)).all()
        elif col == "min_gap":
            assert not np.isinf(values).any()
        elif col == "imitation_share":
            v = results.vehicles
            drivers = v.driver if "driver" in v.columns else v.policy
            has_evo = (drivers.astype(str).isin(EVOLUTIONARY)
                       .groupby([v.policy.astype(str), v.run]).any())
            evo = pd.Series(list(zip(runs.policy.astype(str), runs.run, strict=True)),
                            index=runs.index).map(has_evo).astype(bool)
            assert values[evo].between(0, 1).all() and values[~evo].isna().all()
        else:
            assert np.isfinite(values).all(), f"runs.{col} has NaN or inf"
    veh = results.vehicles
    for col in [c for c in veh.columns if pd.api.types.is_float_dtype(veh[c])]:
        if col == "min_ttc":
            assert (veh[col].notna() & (veh[col] >= 0)).all()
        else:
            assert np.isfinite(veh[col]).all(), f"vehicles.{col} has NaN or inf"
    steps = results.steps
    for col in COMMON_STEP_COLUMNS:
        assert np.isfinite(steps[col].astype(float)).all(), f"steps.{col} has NaN or inf"
    for col in set(steps.columns) - set(COMMON_STEP_COLUMNS) - {"policy", "run", "step", "t"}:
        values = steps[col].astype(float)
        mine = values.notna().groupby(steps.policy.astype(str), observed=True).any()
        for policy, has in mine.items():  # a diagnostic is all numbers for its own policy
            rows = (steps.policy.astype(str) == policy) & (steps.step > 0)
            if has:
                assert np.isfinite(values[rows]).all(), f"steps.{col} of {policy}"


# ---------------------------------------------------------------- a long run


def two_pass_pearson(x: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Pearson correlation per column, by deviations from the exact mean, in extended precision."""
    x, r = x.astype(np.longdouble), r.astype(np.longdouble)
    dx, dr = x - x.mean(axis=0), r - r.mean(axis=0)
    return ((dx * dr).sum(axis=0) / np.sqrt((dx * dx).sum(axis=0) * (dr * dr).sum(axis=0))
            ).astype(float)


def test_hundred_thousand_steps_causal_influence_is_two_pass_pearson(tmp_path):
    """`cegt simulate` for 10,000 s (100,000 steps of 0.1 s), recorded and saved as usual: the
    influence from the running co-moments is w_c * Pearson(x(1..t), r_s(1..t)) to 1e-9 per vehicle
    at every checkpoint, and the long tables hold no number that is not due."""
    out = tmp_path / "long"
    assert main(["simulate", "--scenario", "case1", "--policy", "cegt", "--runs", "1",
                 "--duration", "10000", "--quiet", "--out", str(out)]) == 0
    res = cegt.load_results(out)
    t = res.trajectories
    steps = res.config.n_steps
    assert steps == 100_000 and len(t) == (steps + 1) * 4
    n = res.config.vehicles.n_vehicles
    x = t.x.to_numpy().reshape(steps + 1, n)
    reward = t.reward.to_numpy().reshape(steps + 1, n)
    influence = t.causal_influence.to_numpy().reshape(steps + 1, n) / res.config.causal.w_c
    assert np.abs(x[-1]).min() > 1e5  # positions far from the origin: the hard case for Welford
    worst = 0.0
    for step in (3, 4, 10, 99, 1_000, 12_345, 50_000, 77_777, 99_999, 100_000):
        expect = two_pass_pearson(x[1:step + 1], reward[1:step + 1])
        worst = max(worst, float(np.abs(influence[step] - expect).max()))
    assert worst < 1e-9
    assert np.abs(influence[1:]).max() > 1e-3  # a real signal was compared, not zeros
    check_numbers(res)


# ---------------------------------------------------------------- extreme but valid parameters


EXTREMES = {
    "one-vehicle": lambda: with_(cegt.preset("case1"), vehicles=dict(n_vehicles=1),
                                 dynamics=dict(duration=2.0)),
    "one-vehicle-two-lanes-changing": lambda: with_(
        cegt.preset("case2"), vehicles=dict(n_vehicles=1, lane_changers=(1,), target_lanes=(1,)),
        lane_change=dict(probability=1.0, duration=1.0), dynamics=dict(duration=2.0)),
    "hundred-lanes": lambda: with_(cegt.preset("highway"), road=dict(n_lanes=100),
                                   vehicles=dict(n_vehicles=12), dynamics=dict(duration=1.0)),
    "hundred-lanes-platoon": lambda: with_(
        cegt.preset("case2"), road=dict(n_lanes=100),
        vehicles=dict(initial_lanes=(99, 99, 98, 0), lane_changers=(1, 4), target_lanes=(98, 1)),
        lane_change=dict(probability=1.0), dynamics=dict(duration=1.0)),
    "dt-one-millisecond": lambda: with_(cegt.preset("case2"),
                                        dynamics=dict(dt=0.001, duration=0.05)),
    "v-max-zero": lambda: with_(cegt.preset("case2"), dynamics=dict(v_max=0.0, duration=1.0)),
    "v-max-zero-literal": lambda: with_(cegt.preset("case1-paper"),
                                        dynamics=dict(v_max=0.0, duration=1.0)),
    "everyone-touching": lambda: with_(cegt.preset("case1"),
                                       vehicles=dict(gap_low=0.0, gap_high=0.0, speed_low=0.0,
                                                     speed_high=0.0), dynamics=dict(duration=1.0)),
    "dense-highway": lambda: with_(cegt.preset("highway"),
                                   vehicles=dict(n_vehicles=30, density=200.0),
                                   dynamics=dict(duration=1.0)),
    "coarse-dt": lambda: with_(cegt.preset("case2-paper"), dynamics=dict(dt=1.0, duration=5.0)),
    "window-longer-than-the-run": lambda: with_(cegt.preset("case1"), causal=dict(window=10**9),
                                                dynamics=dict(duration=1.0)),
}


@pytest.mark.parametrize("name", sorted(EXTREMES))
def test_extreme_valid_parameters_run_for_every_policy(name):
    config = EXTREMES[name]()
    res = cegt.simulate(config, policies=POLICY_NAMES, runs=2, seed=4)
    assert set(res.runs.policy.astype(str)) == set(POLICY_NAMES)
    assert len(res.trajectories) == len(POLICY_NAMES) * 2 * (config.n_steps + 1) * \
        config.vehicles.n_vehicles
    check_numbers(res)
    v = res.trajectories.v
    assert (v >= config.dynamics.v_min).all() and (v <= config.dynamics.v_max).all()
    if config.dynamics.v_max == 0:
        assert (res.trajectories.x == res.trajectories.groupby(
            ["policy", "run", "vehicle"], observed=True).x.transform("first")).all()


def test_window_longer_than_the_run_is_the_whole_history():
    """causal.window beyond the number of steps gives exactly the whole-history numbers."""
    whole = with_(cegt.preset("case1"), dynamics=dict(duration=2.0))
    long = with_(whole, causal=dict(window=10**12))
    a = cegt.simulate(whole, runs=2).trajectories
    b = cegt.simulate(long, runs=2).trajectories
    pd.testing.assert_series_equal(a.causal_influence, b.causal_influence, check_exact=True)


@pytest.mark.parametrize("scenario", ["case1", "case2", "case2-paper", "highway"])
def test_every_policy_records_only_documented_numbers(scenario):
    res = cegt.simulate(scenario, policies=POLICY_NAMES, runs=3, seed=11, duration=3.0)
    check_numbers(res)


@pytest.mark.parametrize("overrides", [
    ["drivers.share=0", "drivers.background=idm"],  # a CEGT run with no CEGT vehicle
    ["drivers.share=0.5", "drivers.background=idm"],
    # Subnormal speeds: the signed TTC's quotient overflows (found by Hypothesis).
    ["dynamics.v_max=1.1e-308", "vehicles.speed_low=0", "vehicles.speed_high=0"],
])
def test_the_contract_holds_in_mixes_and_at_subnormal_speeds(overrides):
    check_numbers(cegt.simulate("case2", policies="cegt,egt,idm", runs=3, duration=2.0,
                                overrides=overrides))


@pytest.mark.parametrize("value", [1e-300, 0.05, 1e300, 601.0])
def test_a_lane_change_duration_its_quintic_cannot_solve_is_refused(value):
    with pytest.raises(cegt.ConfigError, match="lane_change.duration"):
        cegt.simulate("case2", runs=1, overrides=[f"lane_change.duration={value}"])
