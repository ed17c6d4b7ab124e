"""Stackelberg policy: each pair leader's choice is optimal against the predicted follower reaction.

The reference recomputes, one pair at a time and from the reward formulas, the follower's
best reaction (assumed style) to every leader trial and the leader's payoff against it, and checks
the policy's choice by brute force.
"""

from __future__ import annotations

import numpy as np
import pytest

import cegt
from cegt.config import Config
from cegt.policies import DecisionKind, make_policy
from cegt.policies import stackelberg as st
from cegt.policies.base import trial_offsets
from cegt.random import Draws
from cegt.road import gather

from ..conftest import _make_obs

TOL = 1e-9


def grid(v, config):
    ev, dyn = config.evolution, config.dynamics
    return [v + o for o in trial_offsets(ev.trial_range, ev.trial_step)
            if dyn.v_min <= v + o <= dyn.v_max]


def payoff(gap, v_ahead, s, speeds, config, w_s=1.0, w_e=1.0):
    """w_s R_safety + w_e R_efficiency + P_collision of a vehicle at speed s, all at `speeds`."""
    r = config.rewards
    total = 0.0
    if np.isfinite(gap):
        d = gap + (v_ahead - s) * r.safety_horizon
        total += w_s * r.safety_base / max(d, 1.0)
        if d + config.vehicles.length < config.collision.d_safe:
            total += r.collision_penalty
    mean = sum(speeds) / len(speeds)
    return total + w_e * r.efficiency_base * (s / mean if mean > 0 else 1.0)


def brute_pair(obs, config, run, i):
    """(best leader payoff, the set of optimal leader trials, reaction to each) for pair (i, f)."""
    f = int(obs.follower[run, i])
    v = list(obs.v[run])
    w_s = max(0.0, 1.0 + obs.style[run])
    j = int(obs.leader[run, i])
    v_ahead = obs.v[run, j] if j >= 0 else 0.0
    table = {}
    for a in grid(v[i], config):
        best_c, best_u = None, -np.inf
        for c in grid(v[f], config):  # grid order: nearest to v_f first, so ties keep it
            speeds = list(v)
            speeds[i], speeds[f] = a, c
            u = payoff(obs.gap[run, f], a, c, speeds, config, w_s, 1.0)
            if u > best_u:
                best_c, best_u = c, u
        speeds = list(v)
        speeds[i], speeds[f] = a, best_c
        table[a] = (payoff(obs.gap[run, i], v_ahead, a, speeds, config), best_c)
    top = max(u for u, _ in table.values())
    return top, table


CASES = [
    ([60.0, 40.0, 20.0], [14.0, 16.0, 18.0]),
    ([55.0, 40.0, 10.0], [20.0, 10.0, 25.0]),
    ([30.0, 20.0, 9.0, 0.0], [5.0, 8.0, 10.0, 6.0]),  # gaps of 4-6 m: collisions in play
    ([80.0, 62.0, 45.0, 22.0], [12.0, 19.0, 11.0, 29.5]),
]


@pytest.mark.parametrize("style", [0.0, -0.6, 0.8])
@pytest.mark.parametrize("x, v", CASES)
def test_leader_choice_is_optimal_against_predicted_reaction(make_obs, x, v, style):
    config = Config()
    obs = make_obs(x, v, style=style)
    game = st.solve_pairs(obs, config)
    for i in range(len(x)):
        if obs.follower[0, i] < 0:
            assert not game.has_pair[0, i]
            continue
        top, table = brute_pair(obs, config, 0, i)
        chosen = game.leader_speed[0, i]
        key = min(table, key=lambda a: abs(a - chosen))
        assert abs(key - chosen) < 1e-9
        u, reaction = table[key]
        assert u >= top - TOL, f"vehicle {i}: a better leader trial exists"
        assert game.predicted_follower[0, i] == pytest.approx(reaction, abs=1e-9)


@pytest.mark.parametrize("x, v", CASES)
def test_rear_vehicle_best_responds_to_its_leaders_choice(make_obs, x, v):
    config = Config()
    obs = make_obs(x, v, style=0.3)
    game = st.solve_pairs(obs, config)
    rear = int(np.nonzero(obs.follower[0] < 0)[0][0])
    j = int(obs.leader[0, rear])
    planned = np.where(game.has_pair[0], game.leader_speed[0], obs.v[0])
    np.testing.assert_array_equal(game.target[0][game.has_pair[0]], planned[game.has_pair[0]])
    best = -np.inf
    for s in grid(obs.v[0, rear], config):
        speeds = list(planned)
        speeds[rear] = s
        best = max(best, payoff(obs.gap[0, rear], planned[j], s, speeds, config))
    speeds = list(planned)
    speeds[rear] = game.target[0, rear]
    assert payoff(obs.gap[0, rear], planned[j], game.target[0, rear], speeds, config) >= best - TOL


def test_assumed_style():
    w_s, w_e = st.assumed_style(np.array([-2.0, -0.3, 0.0, 0.5]))
    np.testing.assert_allclose(w_s, [0.0, 0.7, 1.0, 1.5])
    np.testing.assert_allclose(w_e, 1.0)


def test_predicted_reaction_reflects_the_assumed_style(make_obs):
    """A follower assumed more careful is predicted to react more slowly (wider gaps)."""
    x, v = [60.0, 45.0], [15.0, 17.0]
    careful = st.solve_pairs(make_obs(x, v, style=1.0), Config())
    bold = st.solve_pairs(make_obs(x, v, style=-0.9), Config())
    assert careful.predicted_follower[0, 0] < bold.predicted_follower[0, 0]
    # With the true style, the prediction is the follower's own best response to the choice.
    exact = st.solve_pairs(make_obs(x, v, style=0.0), Config())
    obs = make_obs(x, v)
    planned = exact.leader_speed
    trials = obs.v[0, 1] + trial_offsets(2.0, 0.1)
    speeds = [[planned[0, 0], s] for s in trials]
    u = [payoff(obs.gap[0, 1], planned[0, 0], s, sp, Config())
         for s, sp in zip(trials, speeds, strict=True)]
    assert exact.predicted_follower[0, 0] == pytest.approx(trials[int(np.argmax(u))])


def test_runs_are_independent_and_style_is_per_run(make_obs):
    x = np.array([[60.0, 45.0, 30.0]] * 3)
    v = np.array([[15.0, 17.0, 19.0]] * 3)
    obs = make_obs(x, v, style=np.array([0.0, 1.0, -0.9]))
    game = st.solve_pairs(obs, Config())
    for run, style in enumerate([0.0, 1.0, -0.9]):
        alone = st.solve_pairs(make_obs(x[:1], v[:1], style=style), Config())
        np.testing.assert_array_equal(alone.leader_speed[0], game.leader_speed[run])
        np.testing.assert_array_equal(alone.predicted_follower[0], game.predicted_follower[run])


def test_decision_kinds_and_fields(make_obs):
    config = Config()
    x = np.array([[60.0, 45.0, 30.0, 10.0], [50.0, 40.0, 30.0, 20.0]])
    v = np.full((2, 4), 15.0)
    lane = np.array([[0, 0, 0, 0], [0, 1, 0, 1]])
    obs = make_obs(x, v, lane=lane, style=0.2)
    d = make_policy("stackelberg", config).decide(obs, Draws(0, np.arange(2), 4, 1))
    expected = np.where(obs.follower >= 0, DecisionKind.LEADER, DecisionKind.FOLLOWER)
    np.testing.assert_array_equal(d.kind, expected)
    assert (d.kind[0] == [DecisionKind.LEADER] * 3 + [DecisionKind.FOLLOWER]).all()
    assert (d.a_causal == 0).all() and np.isnan(d.p_imitation).all()
    v_ok = (d.target_speed >= config.dynamics.v_min) & (d.target_speed <= config.dynamics.v_max)
    assert v_ok.all()
    np.testing.assert_allclose(d.diagnostics["stackelberg_assumed_safety_weight"], 1.2)


def test_simulation_runs_with_style_errors():
    results = cegt.simulate("case1", policies="stackelberg", runs=4, seed=0, duration=1.0)
    kinds = results.trajectories.decision[results.trajectories.step > 0]
    assert set(kinds.unique()) == {"leader", "follower"}
    w = results.steps[results.steps.step > 0].stackelberg_assumed_safety_weight
    assert w.nunique() > 1  # the style error is drawn per run
    assert results.config.stackelberg.style_error == 0.3


def changing_lanes():
    """12 runs of 6 vehicles on two lanes, a third of them changing (so some followers follow a
    vehicle of their other lane), one run at rest (mean speeds of 0 in some cells)."""
    rng = np.random.default_rng(6)
    b, n = 12, 6
    lane = rng.integers(0, 2, (b, n))
    target = np.where(rng.uniform(size=(b, n)) < 0.3, 1 - lane, lane)
    x = np.cumsum(5 + rng.uniform(0.5, 20, (b, n)), axis=1)
    v = np.where(rng.uniform(size=(b, n)) < 0.2, 0.0, rng.uniform(0, 30, (b, n)))
    v[0] = 0.0
    return _make_obs(x, v, lane=lane, target=target, style=rng.normal(0, 0.3, b))


def test_lattice_evaluation_matches_the_cell_by_cell_formula():
    """The lattice evaluation of the follower's payoffs gives the reactions and leader payoffs
    of the direct one, lane changers (who may follow a vehicle of their other lane) and stopped
    runs included."""
    obs = changing_lanes()
    n = obs.shape[1]
    config = Config()
    game = st.solve_pairs(obs, config)
    direct = st.solve_pairs(obs, config, direct=True)
    pairs = obs.follower >= 0
    follows_me = gather(obs.leader, obs.follower, fill=-1) == np.arange(n)
    assert (pairs & ~follows_me).any() and (pairs & follows_me).any()
    np.testing.assert_array_equal(game.reaction[pairs], direct.reaction[pairs])
    np.testing.assert_allclose(game.u_leader[pairs], direct.u_leader[pairs], rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(game.target, direct.target)
