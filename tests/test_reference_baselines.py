"""The benchmark drivers (Nash, Stackelberg, IDM + MOBIL) against their literal references.

tests/reference_baselines.py solves each driver's decision one run, one vehicle and one trial at a
time from docs/baselines.md. Here the policies' decisions must equal the reference's to 1e-9 on
random observations (lanes, lane changers, vehicles at the speed bounds, rings), and whole runs of
the engine must equal runs of the same engine driven by the reference policy, every recorded
quantity to 1e-9, on the presets and on random small scenarios. (The world itself, the same for
every driver, is checked against tests/reference.py by tests/test_reference.py.) Hypothesis draws
its examples deterministically (`derandomize`), so a failure reproduces.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cegt
from cegt.config import Config
from cegt.policies import Observation, make_policy, stackelberg
from cegt.random import Draws
from cegt.road import gather, neighbours, period_of
from cegt.simulate import BatchResult, simulate_batch

from . import reference_baselines as ref
from .policies.test_stackelberg import changing_lanes
from .test_reference import assert_close, scenarios, with_

POLICIES = ("nash", "stackelberg", "idm")
EXAMPLES = int(os.environ.get("CEGT_EXAMPLES", 40))
SETTINGS = dict(deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def check_decisions(config: Config, name: str, obs: Observation) -> None:
    """The policy's decision on `obs` equals the reference's: speeds, kinds, lane changes and
    diagnostics."""
    draws = Draws(0, np.arange(obs.shape[0]), obs.shape[1], 1)
    got = make_policy(name, config).decide(obs, draws)
    want = ref.ReferencePolicy(config, name).decide(obs)
    assert_close(got.target_speed, want.target_speed, f"{name} target_speed")
    np.testing.assert_array_equal(got.kind, want.kind)
    assert_close(got.a_causal, want.a_causal, f"{name} a_causal")
    assert np.isnan(got.p_imitation).all()
    if want.lane_change is None:
        assert got.lane_change is None
    else:
        np.testing.assert_array_equal(got.lane_change, want.lane_change)
    assert set(got.diagnostics) == set(want.diagnostics)
    for key, value in want.diagnostics.items():
        assert_close(got.diagnostics[key], value, f"{name} {key}")


def check_runs(config: Config, name: str, seed: int, runs: list[int]) -> BatchResult:
    """A batch of the engine's policy equals the same batch driven by the reference policy."""
    runs = np.array(runs)
    got = simulate_batch(config, make_policy(name, config), seed, runs)
    want = simulate_batch(config, ref.ReferencePolicy(config, name), seed, runs)
    for key, value in want.trajectories.items():
        assert_close(got.trajectories[key], value, f"{name} {key}")
    assert set(got.steps) == set(want.steps)
    for key, value in want.steps.items():
        assert_close(got.steps[key], value, f"{name} steps.{key}")
    for table in ("run_summary", "vehicle_summary"):
        for key, value in getattr(want, table).items():
            assert_close(getattr(got, table)[key], value, f"{name} {table}.{key}")
    return got


# ---------------------------------------------------------------- random observations


def _f(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


# R_efficiency's base: 0, or far from it. A base within rounding of 0 (Hypothesis likes 1e-12)
# makes the trials' scores differ by a few ulps of the other terms, where the reference and the
# engine, which add the same terms in different orders, may each pick another first maximum.
_efficiency_base = st.one_of(st.just(0.0), _f(0.01, 20))


@st.composite
def situations(draw):
    """(config, observation) of 1-3 runs of 1-6 vehicles on 1-3 lanes, open road or ring.

    Some vehicles change lanes (they occupy two), some intend to, positions may coincide, and
    speeds include the bounds v_min and v_max and standing traffic.
    """
    c = Config()
    n_lanes = draw(st.integers(1, 3))
    periodic = draw(st.booleans())
    config = with_(
        c, road=dict(n_lanes=n_lanes, periodic=periodic, length=draw(_f(150.0, 300.0))),
        dynamics=dict(v_min=draw(st.sampled_from([0.0, 0.0, 2.0])), v_max=draw(_f(10.0, 35.0))),
        evolution=dict(trial_range=draw(st.sampled_from([0.0, 0.5, 2.0])),
                       trial_step=draw(st.sampled_from([0.1, 0.25]))),
        rewards=dict(safety_base=draw(_f(-200, 0)), efficiency_base=draw(_efficiency_base),
                     collision_penalty=draw(_f(-300, 0)), safety_horizon=draw(_f(0.05, 2.0))),
        collision=dict(d_safe=draw(_f(3, 9))),
        idm=dict(desired_speed=draw(_f(5, 35)), time_headway=draw(_f(0.5, 2.5)),
                 min_gap=draw(_f(0, 4)), max_acceleration=draw(_f(0.5, 3)),
                 comfortable_braking=draw(_f(0.5, 3))),
        mobil=dict(politeness=draw(_f(0, 1)), threshold=draw(_f(0, 0.5)),
                   bias=draw(_f(0, 1)), safe_braking=draw(_f(1, 8))),
        nash=dict(max_iterations=draw(st.integers(1, 20))))
    dyn = config.dynamics
    b, n = draw(st.integers(1, 3)), draw(st.integers(1, 6))
    cells = st.lists(st.integers(0, n_lanes - 1), min_size=n, max_size=n)
    lane = np.array([draw(cells) for _ in range(b)])
    step = np.array([[draw(st.sampled_from([-1, 0, 0, 1])) for _ in range(n)] for _ in range(b)])
    target = np.clip(lane + np.where(draw(st.booleans()), step, 0), 0, n_lanes - 1)
    desired = np.array([draw(cells) for _ in range(b)])
    desired = np.where(target != lane, target, desired)
    speeds = st.one_of(st.sampled_from([dyn.v_min, dyn.v_max, 0.0]), _f(dyn.v_min, dyn.v_max))
    v = np.clip(np.array([[draw(speeds) for _ in range(n)] for _ in range(b)]), dyn.v_min,
                dyn.v_max)
    spots = st.one_of(st.sampled_from([0.0, 5.0, 10.0]), _f(0.0, 150.0))
    x = np.array([[draw(spots) for _ in range(n)] for _ in range(b)])
    style = np.array([draw(_f(-1.5, 1.5)) for _ in range(b)])
    return config, observation(config, x, v, lane, target, desired, style)


def observation(config: Config, x, v, lane, target, desired, style) -> Observation:
    """What the simulator shows a policy: neighbours found as it finds them."""
    b, n = x.shape
    nb = neighbours(x, lane, target, config.vehicles.length, period_of(config.road))
    return Observation(
        x=x, v=v, y=lane * config.road.lane_width, lane=lane, target_lane=target,
        desired_lane=desired, leader=nb.leader, follower=nb.follower, gap=nb.gap,
        gap_behind=nb.gap_behind, v_leader=np.where(nb.leader >= 0, gather(v, nb.leader), 0.0),
        previous_reward=np.zeros((b, n)), c_bar=np.zeros(b), cooperation=np.zeros((b, n)),
        style=style)


@settings(max_examples=3 * EXAMPLES, **SETTINGS)
@given(situation=situations(), name=st.sampled_from(POLICIES))
def test_decisions_match_reference_on_random_observations(situation, name):
    config, obs = situation
    check_decisions(config, name, obs)


def test_mobil_decides_on_random_observations():
    """The random observations exercise MOBIL: some lane changes are taken, some refused."""
    changes = []

    @settings(max_examples=EXAMPLES, **SETTINGS)
    @given(situation=situations())
    def collect(situation):
        config, obs = situation
        run = ref.run_of(obs, 0)
        a = [ref.idm_acceleration(run.v[i], run.gap[i], run.v_leader[i], config)
             for i in range(len(run.v))]
        wants = [want != now and moving == now for want, now, moving in
                 zip(run.desired_lane, run.lane, run.target_lane, strict=True)]
        changes.extend(c for c, w in zip(ref.mobil_run(run, config, a), wants, strict=True) if w)

    collect()
    assert any(changes) and not all(changes)


# ---------------------------------------------------------------- whole runs


def small(name: str, road=None, **vehicles) -> Config:
    """Preset `name`, 3 s long, with the vehicle (and road) fields given."""
    return with_(cegt.preset(name), dynamics=dict(duration=3.0), vehicles=vehicles,
                 road=road or {})


PRESETS = {
    "case1": small("case1"),
    "case2": small("case2"),
    "case1-paper": small("case1-paper"),
    "case2-paper": small("case2-paper"),
    # Three lanes of 12 vehicles, two changing lanes (one two lanes away); the same on a ring.
    "highway": small("highway", n_vehicles=12, lane_changers=(2, 11), target_lanes=(2, 0)),
    "ring": small("ring", n_vehicles=12, lane_changers=(2, 11), target_lanes=(2, 0),
                  road=dict(length=200.0)),
}


@pytest.mark.parametrize("name", POLICIES)
@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_runs_match_reference_on_presets(preset, name):
    batch = check_runs(PRESETS[preset], name, 3, [0, 1, 5])
    if name == "idm" and PRESETS[preset].vehicles.lane_changers:
        assert batch.run_summary["lane_changes"].sum() > 0


@settings(max_examples=EXAMPLES, **SETTINGS)
@given(config=scenarios(), name=st.sampled_from(POLICIES), seed=st.integers(0, 2**31),
       first_run=st.integers(0, 50))
def test_runs_match_reference_on_random_scenarios(config, name, seed, first_run):
    config = with_(config, dynamics=dict(duration=min(config.dynamics.duration,
                                                      30 * config.dynamics.dt)))
    check_runs(config, name, seed, [first_run, first_run + 3])


def test_nash_reference_reports_non_convergence():
    """The reference's diagnostics are not vacuous: a game whose best responses cycle (from
    tests/policies/test_nash.py) ends unconverged with a gain left, as the engine says."""
    config = with_(Config(), evolution=dict(trial_range=0.3))
    x, v = np.array([[82.7, 63.6, 45.5, 24.7]]), np.array([[18.27, 18.09, 15.67, 16.70]])
    lane = np.zeros((1, 4), np.int64)
    nb = neighbours(x, lane, lane, config.vehicles.length)
    obs = Observation(x=x, v=v, y=x * 0, lane=lane, target_lane=lane, desired_lane=lane,
                      leader=nb.leader, follower=nb.follower, gap=nb.gap,
                      gap_behind=nb.gap_behind, v_leader=gather(v, nb.leader, 0.0),
                      previous_reward=x * 0, c_bar=np.zeros(1), cooperation=x * 0,
                      style=np.zeros(1))
    solved = ref.nash_run(ref.run_of(obs, 0), config)
    assert not solved.converged and solved.iterations == config.nash.max_iterations
    assert solved.max_gain > ref.GAIN_TOL
    check_decisions(config, "nash", obs)



def check_predicted_reactions(config: Config, obs: Observation) -> None:
    """The follower reactions the leaders predict (not visible in the targets when the leader's
    choice is insensitive to them) equal the reference's, pair by pair."""
    game = stackelberg.solve_pairs(obs, config)
    for b in range(obs.shape[0]):
        want = ref.stackelberg_run(ref.run_of(obs, b), config)
        got = [float(p) if lead else None for p, lead in
               zip(game.predicted_follower[b], game.has_pair[b], strict=True)]
        assert [p is None for p in got] == [p is None for p in want.predicted]
        assert_close([np.nan if p is None else p for p in got],
                     [np.nan if p is None else p for p in want.predicted], "predicted follower")


@settings(max_examples=EXAMPLES, **SETTINGS)
@given(situation=situations())
def test_stackelberg_predicted_reactions_match_reference(situation):
    check_predicted_reactions(*situation)


def test_stackelberg_predicted_reactions_of_lane_changers_match_reference():
    """Two lanes, a third of the vehicles changing: followers that follow a vehicle of their
    other lane (the pair's cell-by-cell path) and runs at rest among them."""
    config, obs = Config(), changing_lanes()
    n = obs.shape[1]
    follows_me = gather(obs.leader, obs.follower, fill=-1) == np.arange(n)
    assert ((obs.follower >= 0) & ~follows_me).sum() >= 3
    check_predicted_reactions(config, obs)
    check_decisions(config, "stackelberg", obs)
