"""IDM + MOBIL: the car-following equations, their equilibria, stopping, and each MOBIL branch."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

import cegt
from cegt.config import Config
from cegt.policies import DecisionKind, idm, make_policy
from cegt.random import Draws

P = Config().idm
LENGTH = Config().vehicles.length


def decide(obs, config=None):
    config = config or Config()
    return make_policy("idm", config).decide(obs, Draws(0, np.arange(obs.shape[0]), obs.shape[1],
                                                        1))


# ---------------------------------------------------------------- IDM


def test_free_road_acceleration_toward_desired_speed():
    v = np.array([0.0, 10.0, 20.0, 29.0, 30.0, 32.0])
    a = idm.acceleration(v, np.full(v.shape, np.inf), np.zeros(v.shape), P)
    np.testing.assert_allclose(a, P.max_acceleration * (1 - (v / P.desired_speed) ** P.delta))
    assert a[0] == pytest.approx(P.max_acceleration)
    assert (a[:4] > 0).all() and a[4] == pytest.approx(0.0) and a[5] < 0
    # Integrated, the speed rises monotonically toward v0 and never overshoots it.
    speed, history = 10.0, []
    for _ in range(3000):
        speed += idm.acceleration(np.array(speed), np.array(np.inf), np.array(0.0), P) * 0.1
        history.append(speed)
    assert np.all(np.diff(history) >= 0) and history[-1] <= P.desired_speed
    assert history[-1] == pytest.approx(P.desired_speed, abs=0.5)


def test_desired_gap():
    v, dv = np.array([0.0, 10.0, 10.0, 10.0]), np.array([0.0, 0.0, 5.0, -100.0])
    s_star = idm.desired_gap(v, dv, P)
    root = 2 * np.sqrt(P.max_acceleration * P.comfortable_braking)
    np.testing.assert_allclose(s_star[:3], [P.min_gap, P.min_gap + 10 * P.time_headway,
                                            P.min_gap + 10 * P.time_headway + 10 * 5 / root])
    assert s_star[3] == P.min_gap  # a leader pulling away fast: never below s0


@pytest.mark.parametrize("v", [1.0, 5.0, 15.0, 25.0, 29.0])
def test_steady_state_at_the_equilibrium_gap(v):
    """At s_e(v) = s*(v, 0) / sqrt(1 - (v/v0)^delta) behind a leader at the same speed, a = 0.

    Far below v0 the equilibrium gap is s0 + v T: there a = -a_max (v/v0)^delta, which is ~0.
    """
    vv = np.array(v)
    s_e = idm.equilibrium_gap(vv, P)
    assert idm.acceleration(vv, s_e, vv, P) == pytest.approx(0.0, abs=1e-12)
    assert idm.acceleration(vv, s_e * 1.05, vv, P) > 0 > idm.acceleration(vv, s_e * 0.95, vv, P)
    a_simple = idm.acceleration(vv, np.array(P.min_gap + v * P.time_headway), vv, P)
    assert a_simple == pytest.approx(-P.max_acceleration * (v / P.desired_speed) ** P.delta)
    if v <= 5.0:
        assert abs(a_simple) < 1e-3


@pytest.mark.parametrize("gap", [0.0, -1.0, -6.0, 1e-12])
def test_contact_gives_finite_strong_braking(gap):
    a = idm.acceleration(np.array([10.0, 0.0]), np.array([gap, gap]), np.array([5.0, 0.0]), P)
    assert np.isfinite(a).all() and (a < -100).all()


@pytest.mark.parametrize("v0, gap0, a_min", [(30.0, 200.0, -6.0), (20.0, 60.0, -6.0),
                                               (15.0, 40.0, -np.inf), (0.0, 30.0, -6.0)])
def test_stops_behind_a_standing_obstacle(v0, gap0, a_min):
    """IDM plus the simulator's kinematics (positions first, then the speed, clipped) stops short.

    The obstacle stands still; the follower ends at rest about s0 behind it and never touches it.
    """
    dt, x, v, x_obstacle = 0.1, 0.0, v0, gap0 + LENGTH
    gaps = []
    for _ in range(1200):
        x = x + v * dt
        gap = x_obstacle - x - LENGTH
        gaps.append(gap)
        a = float(idm.acceleration(np.array(v), np.array(gap), np.array(0.0), P))
        a = np.clip(a, a_min, 3.0)
        v = max(0.0, v + a * dt)
    assert min(gaps) > 0.5
    assert v == pytest.approx(0.0, abs=0.05)
    assert gaps[-1] == pytest.approx(P.min_gap, abs=1.0)


def test_platoon_stops_behind_a_suddenly_standing_vehicle_in_the_simulator():
    """The real engine: with v0 ~ 0 and braking unbounded, AV 1 stops dead in one step.

    The followers, with IDM's own (uncapped) braking, must stop behind it and each other without
    a collision, from every random start of case 1. (With the default cap a_min = -6 m/s^2 an
    emergency stop of the front vehicle at -6 m/s^2 can be unavoidable from the random starts,
    where a follower may close at up to 10 m/s on a 10 m gap: then collisions are physics, not
    the driver model.)
    """
    config = cegt.resolve_config("case1", policies="idm", runs=50, seed=1, duration=20.0)
    config = config.replace(idm=dataclasses.replace(config.idm, desired_speed=0.01),
                            dynamics=dataclasses.replace(config.dynamics, a_min=-np.inf))
    results = cegt.simulate(config)
    assert results.runs.collisions.sum() == 0 and results.runs.contact_steps.sum() == 0
    traj = results.trajectories
    assert traj[traj.step == config.n_steps].v.max() < 0.2  # v0 < a dt: it creeps at ~a dt
    assert np.nanmin(traj.gap) > 0.5


def test_default_bounds_case1_has_no_collisions():
    results = cegt.simulate("case1", policies="idm", runs=100, seed=0)
    assert results.runs.collisions.sum() == 0


# ---------------------------------------------------------------- MOBIL


@pytest.fixture(scope="session")
def two_lane(make_obs):
    """two_lane(x0, v0, x1=(), v1=(), desired=1): the changer (vehicle 0) in lane 0 at x0[0]
    wanting lane `desired`; more lane-0 vehicles x0[1:], lane-1 ones x1."""
    def build(x0, v0, x1=(), v1=(), desired=1):
        x = list(x0) + list(x1)
        v = list(v0) + list(v1)
        lane = [0] * len(x0) + [1] * len(x1)
        want = [desired] + lane[1:]
        return make_obs([x], [v], [lane], desired=[want])
    return build


def test_empty_target_lane_behind_a_slow_leader_changes(two_lane):
    obs = two_lane([100.0, 120.0], [20.0, 10.0])
    terms = idm.mobil(obs, Config(), idm.acceleration(obs.v, obs.gap, obs.v_leader, P))
    assert terms.candidate[0, 0] and not terms.candidate[0, 1]
    assert terms.new_leader[0, 0] == -1 and terms.new_follower[0, 0] == -1
    assert terms.incentive[0, 0] > Config().mobil.threshold
    assert decide(obs).lane_change[0].tolist() == [True, False]


def test_old_follower_terms(two_lane):
    """The old follower o gets the changer's old leader ahead of it once the changer has gone."""
    obs = two_lane([100.0, 130.0, 70.0], [20.0, 15.0, 22.0])
    a = idm.acceleration(obs.v, obs.gap, obs.v_leader, P)
    terms = idm.mobil(obs, Config(), a)
    assert terms.a_o[0, 0] == pytest.approx(a[0, 2])
    expected = idm.acceleration(np.array(22.0), np.array(130.0 - 70.0 - LENGTH), np.array(15.0), P)
    assert terms.a_o_new[0, 0] == pytest.approx(expected)
    assert terms.a_c_new[0, 0] == pytest.approx(
        idm.acceleration(np.array(20.0), np.array(np.inf), np.array(0.0), P))


def test_unsafe_for_the_new_follower_does_not_change(two_lane):
    """A fast car just behind in the target lane would have to brake harder than b_safe."""
    obs = two_lane([100.0, 120.0], [20.0, 10.0], x1=[75.0], v1=[25.0])
    terms = idm.mobil(obs, Config(), idm.acceleration(obs.v, obs.gap, obs.v_leader, P))
    assert terms.new_follower[0, 0] == 2
    assert terms.a_n_new[0, 0] < -Config().mobil.safe_braking
    assert terms.incentive[0, 0] > Config().mobil.threshold  # it would want to
    assert not decide(obs).lane_change[0, 0]
    # The same car far behind is no obstacle.
    far = two_lane([100.0, 120.0], [20.0, 10.0], x1=[20.0], v1=[25.0])
    assert decide(far).lane_change[0, 0]


def test_no_incentive_does_not_change(two_lane):
    """Own lane free, a slow car just ahead in the target lane: the change would cost more than
    the bias toward the desired lane is worth."""
    obs = two_lane([100.0], [20.0], x1=[112.0], v1=[8.0])
    terms = idm.mobil(obs, Config(), idm.acceleration(obs.v, obs.gap, obs.v_leader, P))
    assert terms.new_leader[0, 0] == 1 and terms.new_follower[0, 0] == -1
    assert terms.a_n_new[0, 0] == 0  # safe: nobody behind
    assert terms.incentive[0, 0] <= Config().mobil.threshold
    assert not decide(obs).lane_change[0, 0]


def test_bias_alone_carries_an_indifferent_change(two_lane):
    """Identical situations in both lanes: the incentive is exactly a_bias."""
    obs = two_lane([100.0, 140.0], [20.0, 20.0], x1=[140.0], v1=[20.0])
    terms = idm.mobil(obs, Config(), idm.acceleration(obs.v, obs.gap, obs.v_leader, P))
    assert terms.incentive[0, 0] == pytest.approx(Config().mobil.bias)
    assert decide(obs).lane_change[0, 0]
    c = Config()
    no_bias = c.replace(mobil=dataclasses.replace(c.mobil, bias=0.0))
    assert not decide(obs, no_bias).lane_change[0, 0]


def test_politeness_weighs_the_new_followers_loss(two_lane):
    """A small own gain, a large loss imposed on the new follower: polite drivers do not change."""
    c = Config()
    obs = two_lane([100.0, 150.0], [20.0, 18.0], x1=[60.0, 400.0], v1=[22.0, 30.0])
    selfish = c.replace(mobil=dataclasses.replace(c.mobil, politeness=0.0))
    terms = idm.mobil(obs, selfish, idm.acceleration(obs.v, obs.gap, obs.v_leader, P))
    assert terms.a_n_new[0, 0] >= -c.mobil.safe_braking  # the safety criterion holds
    assert terms.a_n_new[0, 0] < terms.a_n[0, 0]  # but the new follower loses
    assert decide(obs, selfish).lane_change[0, 0]
    polite = c.replace(mobil=dataclasses.replace(c.mobil, politeness=1.0))
    assert not decide(obs, polite).lane_change[0, 0]


def test_incentive_formula():
    p = Config().mobil
    inc = idm.mobil_incentive(np.array(0.2), np.array(0.5), np.array(0.1), np.array(-0.4),
                              np.array(-1.0), np.array(0.3), p)
    assert inc == pytest.approx(0.3 + p.politeness * (-0.5 + 1.3) + p.bias)
    assert idm.mobil_decision(np.array([0.2, 0.05, 0.2]), np.array([0.0, 0.0, -4.5]), p).tolist() \
        == [True, False, False]


def test_only_intending_and_settled_vehicles_change(make_obs):
    """Non-changers never ask; a vehicle already changing is not asked again."""
    obs = make_obs([[100.0, 120.0, 60.0]], [[20.0, 10.0, 25.0]], [[0, 0, 0]],
                   desired=[[0, 0, 0]])
    assert not decide(obs).lane_change.any()
    changing = make_obs([[100.0, 120.0]], [[20.0, 10.0]], [[0, 0]], desired=[[1, 0]],
                        target=[[1, 0]])
    assert not decide(changing).lane_change.any()


def test_decision_fields(two_lane):
    obs = two_lane([100.0, 120.0], [20.0, 10.0])
    d = decide(obs)
    assert (d.kind == DecisionKind.IDM).all()
    assert (d.a_causal == 0).all() and np.isnan(d.p_imitation).all()
    a = idm.acceleration(obs.v, obs.gap, obs.v_leader, P)
    np.testing.assert_allclose(d.target_speed, obs.v + a * Config().dynamics.dt)


# ---------------------------------------------------------------- end to end


@pytest.mark.slow
def test_all_policies_end_to_end():
    results = cegt.simulate("case1", policies="cegt,egt,nash,stackelberg,idm", runs=100, seed=0)
    assert len(results.runs) == 500
    assert set(results.runs.policy.unique()) == {"cegt", "egt", "nash", "stackelberg", "idm"}
    traj = results.trajectories
    assert not traj[["x", "v", "reward"]].isna().any().any()
    assert (traj.groupby("policy", observed=True).size() == 100 * 101 * 4).all()


def test_case2_lane_changer_changes_when_safe():
    results = cegt.simulate("case2", policies="idm", runs=100, seed=0)
    vehicles = results.vehicles
    av3 = vehicles[vehicles.vehicle == 3]
    assert (av3.lane_changes >= 1).mean() >= 0.9
    assert (vehicles[vehicles.vehicle != 3].lane_changes == 0).all()
    assert results.runs.collisions.sum() == 0


def test_integral_exponent_is_repeated_squaring():
    """delta = 4 by IEEE products (the same bits on every machine), within an ulp or two of pow."""
    x = np.random.default_rng(4).random(100_000) * 1.2
    four = idm.power(x, 4.0)
    assert np.array_equal(four, (x * x) * (x * x))
    assert np.max(np.abs(four - x ** 4.0) / np.spacing(x ** 4.0)) <= 2.0
    assert np.array_equal(idm.power(x, 1.0), x) and np.array_equal(idm.power(x, 0.0), np.ones_like(x))
    # Not integral: the C library's pow, within an ulp of numpy's (which may be SVML's).
    assert np.max(np.abs(idm.power(x, 2.5) - x ** 2.5) / np.spacing(x ** 2.5)) <= 1.0


# ---------------------------------------------------------------- the compiled multi-step loop


@pytest.mark.parametrize(("scenario", "overrides"), [
    ("case2", []),  # MOBIL's change at the first step
    ("case1", ["collision.d_safe=9", "vehicles.gap_low=1", "vehicles.gap_high=6"]),  # contacts
    ("highway", ["vehicles.n_vehicles=300", "vehicles.lane_changers=[3, 150, 299]",
                 "vehicles.target_lanes=[2, 0, 1]"]),  # sums > 128 values, sorts
    ("ring", ["vehicles.n_vehicles=45", "road.length=750", "vehicles.lane_changers=[1, 40]",
              "vehicles.target_lanes=[2, 0]"]),  # the seam, changes two lanes away
])
def test_compiled_loop_and_numpy_step_are_identical(monkeypatch, scenario, overrides):
    """IDM/MOBIL runs in cegt.fused's compiled loop, with simulate.step's results bit for bit."""
    from cegt import fused

    config = cegt.resolve_config(scenario, "idm", overrides=overrides)
    assert fused.supports(config, make_policy("idm", config), None)
    kwargs = dict(policies="idm", runs=4, seed=9, duration=4.0, overrides=overrides)
    monkeypatch.setenv("CEGT_KERNELS", "numpy")
    numpy_step = cegt.simulate(scenario, **kwargs)
    monkeypatch.setenv("CEGT_KERNELS", "numba")
    compiled = cegt.simulate(scenario, **kwargs)
    for name in ("trajectories", "runs", "vehicles", "steps"):
        pd.testing.assert_frame_equal(getattr(numpy_step, name), getattr(compiled, name),
                                      check_exact=True)
    if scenario != "case1":
        assert compiled.runs.lane_changes.sum() > 0
