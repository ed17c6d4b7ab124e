"""Invariants of the simulation on random scenarios (hypothesis): bounds, finiteness, no passing.

Set CEGT_EXAMPLES to run more examples than the default 25 per property.
"""

from __future__ import annotations

import math
import os

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cegt
from cegt.policies import make_policy
from cegt.simulate import simulate_batch

from . import reference as ref
from .conftest import finite, with_


@st.composite
def configs(draw):
    """Valid scenarios up to 12 vehicles on 3 lanes, crowded or not, bounded or literal."""
    name = draw(st.sampled_from(["case1", "case2", "case1-paper", "case2-paper", "highway"]))
    base = cegt.preset(name)
    n = draw(st.integers(1, 12))
    n_lanes = draw(st.integers(1, 3))
    density = name == "highway" or draw(st.booleans())
    if density:
        initial, lanes = (), None
    else:
        initial = tuple(draw(st.lists(st.integers(0, n_lanes - 1), min_size=n, max_size=n)))
        lanes = list(initial)
    changers = draw(st.lists(st.integers(1, n), unique=True, max_size=n)) if n_lanes > 1 else []
    targets = []
    for av in changers:
        if density:
            targets.append(draw(st.integers(0, n_lanes - 1)))
        else:
            start = lanes[av - 1]
            targets.append(draw(st.sampled_from([t for t in (start - 1, start + 1)
                                                 if 0 <= t < n_lanes])))
    dt = draw(st.sampled_from([0.05, 0.1, 0.25]))
    v_min = draw(st.sampled_from([0.0, 3.0]))
    v_max = draw(finite(v_min + 1.0, 40.0))
    v_lo, v_hi = sorted((draw(finite(0, 30)), draw(finite(0, 30))))
    g_lo, g_hi = sorted((draw(finite(0, 25)), draw(finite(0, 25))))
    paper = name.endswith("paper")
    return with_(
        base,
        road=dict(n_lanes=n_lanes),
        vehicles=dict(n_vehicles=n, placement="density" if density else "platoon",
                      density=draw(finite(10, 120)), speed_low=v_lo, speed_high=v_hi, gap_low=g_lo,
                      gap_high=g_hi, initial_lanes=initial, lane_changers=tuple(changers),
                      target_lanes=tuple(targets)),
        dynamics=dict(dt=dt, duration=draw(st.integers(10, 50)) * dt, v_min=v_min, v_max=v_max,
                      a_min=-math.inf if paper else -draw(finite(0, 9)),
                      a_max=math.inf if paper else draw(finite(0, 5))),
        rewards=dict(collision_penalty=draw(st.sampled_from([-100.0, -300.0, 0.0])),
                     safety_horizon=dt if paper else draw(finite(0.1, 2.0))),
        causal=dict(window=draw(st.sampled_from([0, 4])), w_c=draw(finite(0, 1))),
        lane_change=dict(probability=draw(st.sampled_from([0.1, 1.0])),
                         duration=draw(finite(0.5, 5.0)), time_gap=draw(finite(0, 1.5))),
        collision=dict(d_safe=draw(finite(3, 8)), slowdown=draw(finite(0.5, 1.0))),
    )


def simulated(config, policy, seed):
    return simulate_batch(config, make_policy(policy, config), seed, np.arange(2))


PROPERTY = settings(max_examples=int(os.environ.get("CEGT_EXAMPLES", 25)), deadline=None,
                    database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
POLICY = st.sampled_from(["cegt", "egt"])
SEED = st.integers(0, 2**31)


@PROPERTY
@given(config=configs(), policy=POLICY, seed=SEED)
def test_speeds_stay_within_bounds(config, policy, seed):
    v = simulated(config, policy, seed).trajectories["v"]
    dyn = config.dynamics
    assert v.min() >= dyn.v_min and v.max() <= dyn.v_max


@PROPERTY
@given(config=configs(), policy=POLICY, seed=SEED)
def test_no_nan_and_gap_nan_only_without_leader(config, policy, seed):
    batch = simulated(config, policy, seed)
    tr = batch.trajectories
    for key in ("x", "y", "v", "a", "reward", "cum_reward", "causal_influence", "a_causal",
                "reward_safety", "reward_efficiency", "reward_cooperation"):
        assert np.isfinite(tr[key]).all(), key
    assert not np.isnan(tr["ttc"]).any() and (tr["ttc"] >= 0).all()  # inf allowed
    # The gap is recorded before this step's lane-change starts: undo them to find the leaders.
    started = np.diff(tr["lane_changes"], axis=0, prepend=tr["lane_changes"][:1]) > 0
    target = np.where(started, tr["lane"], tr["target_lane"])
    steps, runs, n = tr["x"].shape
    length = config.vehicles.length
    for s in range(steps):
        for b in range(runs):
            leader, _, gap, _ = ref.neighbours(tr["x"][s, b].tolist(), tr["lane"][s, b].tolist(),
                                               target[s, b].tolist(), length)
            has = np.array(leader) >= 0
            assert (np.isnan(tr["gap"][s, b]) == ~has).all(), (s, b)
            assert (np.isnan(tr["ttc_signed"][s, b]) == ~has).all(), (s, b)
            np.testing.assert_allclose(tr["gap"][s, b][has], np.array(gap)[has], atol=1e-9)


@PROPERTY
@given(config=configs(), policy=POLICY, seed=SEED)
def test_no_vehicle_passes_through_another_in_a_lane(config, policy, seed):
    """Two vehicles in one lane, neither changing lanes at steps s and s + 1, keep their order."""
    tr = simulated(config, policy, seed).trajectories
    x, lane, changing = tr["x"], tr["lane"], tr["changing_lane"]
    steady = ~changing[:-1] & ~changing[1:] & (lane[:-1] == lane[1:])
    same_lane = lane[:-1, :, :, None] == lane[:-1, :, None, :]
    both = steady[..., :, None] & steady[..., None, :] & same_lane
    behind_before = x[:-1, :, :, None] < x[:-1, :, None, :]
    ahead_after = x[1:, :, :, None] > x[1:, :, None, :]
    passed = both & behind_before & ahead_after
    assert not passed.any(), np.argwhere(passed)[:3].tolist()


@PROPERTY
@given(config=configs(), policy=POLICY, seed=SEED)
def test_bookkeeping_is_consistent(config, policy, seed):
    batch = simulated(config, policy, seed)
    tr, summary = batch.trajectories, batch.run_summary
    terms = ("reward_safety", "reward_efficiency", "reward_cooperation", "a_causal",
             "reward_collision")
    np.testing.assert_allclose(tr["reward"], sum(tr[k] for k in terms), atol=1e-9)
    np.testing.assert_allclose(tr["cum_reward"], np.cumsum(tr["reward"], axis=0), atol=1e-6)
    penalty = config.rewards.collision_penalty
    if penalty != 0:
        assert ((tr["reward_collision"] != 0) == tr["in_collision"]).all()
    assert (summary["collisions"] <= summary["contact_steps"]).all()
    assert (tr["lane"] >= 0).all() and (tr["lane"] < config.road.n_lanes).all()
    w = config.road.lane_width
    assert (tr["y"] >= -1e-9).all() and (tr["y"] <= (config.road.n_lanes - 1) * w + 1e-9).all()
    assert (np.abs(tr["y"] - tr["lane"] * w) <= w + 1e-9).all()
    steady = ~tr["changing_lane"]
    assert (tr["y"][steady] == (tr["lane"] * w)[steady]).all()  # on the lane centre
    assert (tr["kind"][0] == 0).all() and np.isin(tr["kind"][1:], (1, 2)).all()
    p = tr["p_imitation"][1:]
    assert ((p >= 0) & (p <= 1)).all() and np.isnan(tr["p_imitation"][0]).all()
    assert (np.diff(tr["lane_changes"], axis=0) >= 0).all()
    assert summary["lane_changes"].tolist() == tr["lane_changes"][-1].sum(axis=1).tolist()
