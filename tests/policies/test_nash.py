"""Nash policy: the profile found is a pure equilibrium on the trial grid, checked by brute force.

Payoffs are recomputed here from the reward formulas (eq. 11-12 and the collision penalty), one
player and one profile at a time, independently of the vectorised code under test; quantecon's
`pure_nash_brute` is a second, independent enumeration.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

import cegt
from cegt.config import Config
from cegt.policies import DecisionKind, Observation, make_policy, nash
from cegt.policies.base import trial_offsets
from cegt.random import Draws

TOL = nash.GAIN_TOL


def small_config(trial_range=2.0, **nash_fields) -> Config:
    c = Config()
    return c.replace(evolution=dataclasses.replace(c.evolution, trial_range=trial_range),
                     nash=dataclasses.replace(c.nash, **nash_fields))


# ---------------------------------------------------------------- reference, one value at a time


def grid(v: float, config: Config) -> list[float]:
    """Player's feasible trials, in increasing speed."""
    ev, dyn = config.evolution, config.dynamics
    offs = np.sort(trial_offsets(ev.trial_range, ev.trial_step))
    return [v + o for o in offs if dyn.v_min <= v + o <= dyn.v_max]


def payoff(i: int, profile, obs: Observation, config: Config, run: int = 0) -> float:
    """R_safety + R_efficiency + P_collision of player i when everyone plays `profile`."""
    r = config.rewards
    j = int(obs.leader[run, i])
    total = 0.0
    if j >= 0:
        d = obs.gap[run, i] + (profile[j] - profile[i]) * r.safety_horizon
        total += r.safety_base / max(d, 1.0)
        if d + config.vehicles.length < config.collision.d_safe:
            total += r.collision_penalty
    mean = sum(profile) / len(profile)
    total += r.efficiency_base * (profile[i] / mean if mean > 0 else 1.0)
    return total


def deviation_gain(i, profile, obs, config, run=0) -> float:
    base = payoff(i, profile, obs, config, run)
    best = base
    for s in grid(obs.v[run, i], config):
        trial = list(profile)
        trial[i] = s
        best = max(best, payoff(i, trial, obs, config, run))
    return best - base


def is_equilibrium(profile, obs, config, run=0) -> bool:
    return all(deviation_gain(i, profile, obs, config, run) <= TOL for i in range(len(profile)))


def all_equilibria(obs, config, run=0) -> set[tuple[int, ...]]:
    """Every pure equilibrium, as tuples of indices into each player's `grid`, by enumeration."""
    grids = [grid(v, config) for v in obs.v[run]]
    found = set()
    for idx in itertools.product(*(range(len(g)) for g in grids)):
        profile = [g[k] for g, k in zip(grids, idx, strict=True)]
        if is_equilibrium(profile, obs, config, run):
            found.add(idx)
    return found


def index_of(speeds, obs, config, run=0) -> tuple[int, ...]:
    grids = [grid(v, config) for v in obs.v[run]]
    return tuple(int(np.argmin(np.abs(np.asarray(g) - s)))
                 for g, s in zip(grids, speeds, strict=True))


# ---------------------------------------------------------------- hand-built situations


@pytest.mark.parametrize("x, v", [
    ([40.0, 20.0], [15.0, 18.0]),  # a fast follower 15 m behind
    ([30.0, 0.0], [12.0, 12.0]),
    ([60.0, 40.0, 20.0], [14.0, 16.0, 18.0]),  # a platoon closing up
    ([55.0, 40.0, 10.0], [20.0, 10.0, 25.0]),  # a slow vehicle in the middle
    ([30.0, 20.0, 9.0], [5.0, 8.0, 10.0]),  # gaps of 5-6 m: the collision penalty is in play
])
def test_profile_is_an_equilibrium(make_obs, x, v):
    config = small_config()
    obs = make_obs(x, v)
    eq = nash.solve(obs, config)
    assert eq.converged.all()
    assert is_equilibrium(list(eq.speed[0]), obs, config)
    assert eq.max_gain[0] <= TOL
    # The solver's own payoff function agrees with the reference at the profile found.
    speed, c = eq.speed[0], nash.payoff_constants(config)
    own = [nash._payoff(obs.gap[0, i], speed[obs.leader[0, i]] if obs.leader[0, i] >= 0 else 0.0,
                        speed[i], speed.sum() / len(x), 1.0, 1.0, c) for i in range(len(x))]
    ref = [payoff(i, list(eq.speed[0]), obs, config) for i in range(len(x))]
    np.testing.assert_allclose(own, ref, rtol=1e-12, atol=1e-12)


def test_front_vehicle_takes_its_dominant_strategy(make_obs):
    """With no leader only R_efficiency counts, increasing in the own speed: the top trial."""
    config = small_config()
    obs = make_obs([50.0, 20.0], [20.0, 20.0])
    eq = nash.solve(obs, config)
    assert eq.speed[0, 0] == pytest.approx(22.0)
    obs = make_obs([50.0, 20.0], [29.5, 20.0])
    assert nash.solve(obs, config).speed[0, 0] == pytest.approx(config.dynamics.v_max)


def test_infeasible_trials_are_never_chosen(make_obs):
    config = small_config()
    obs = make_obs([40.0, 33.0, 26.0], [0.5, 29.9, 0.2])  # near both speed bounds, 2 m gaps
    eq = nash.solve(obs, config)
    assert (eq.speed >= config.dynamics.v_min).all() and (eq.speed <= config.dynamics.v_max).all()
    if eq.converged[0]:
        assert is_equilibrium(list(eq.speed[0]), obs, config)


# ---------------------------------------------------------------- random small games


def random_games(n_games: int, n_players: int, seed: int, config: Config):
    """x, v and lanes of runs with random lanes, gaps 0.5-25 m and speeds 0-30 m/s (some on the
    speed bounds), for make_obs."""
    rng = np.random.default_rng(seed)
    lane = rng.integers(0, 2, (n_games, n_players))
    x = np.cumsum(config.vehicles.length + rng.uniform(0.5, 25.0, (n_games, n_players)), axis=1)
    v = rng.choice([0.0, 0.1, 29.9, 30.0, *rng.uniform(0, 30, 40)], (n_games, n_players))
    return x, v, lane


def test_equilibria_match_brute_force_and_quantecon(make_obs):
    game_theory = pytest.importorskip("quantecon.game_theory")
    config = small_config(trial_range=0.3)  # 7 trials a player
    obs = make_obs(*random_games(40, 3, seed=1, config=config))
    eq = nash.solve(obs, config)
    with_equilibrium = converged_there = 0
    for run in range(obs.shape[0]):
        ours = all_equilibria(obs, config, run)
        grids = [grid(v, config) for v in obs.v[run]]
        profiles = np.zeros(tuple(len(g) for g in grids) + (len(grids),))
        for idx in itertools.product(*(range(len(g)) for g in grids)):
            profile = [g[k] for g, k in zip(grids, idx, strict=True)]
            profiles[idx] = [payoff(i, profile, obs, config, run) for i in range(len(grids))]
        theirs = set(game_theory.pure_nash_brute(game_theory.NormalFormGame(profiles), tol=TOL))
        assert ours == theirs, f"run {run}: enumeration and quantecon disagree"
        if eq.converged[run]:
            assert index_of(eq.speed[run], obs, config, run) in ours
        else:
            # A non-converged run keeps the last iterate, which is not an equilibrium.
            assert not is_equilibrium(list(eq.speed[run]), obs, config, run)
        with_equilibrium += bool(ours)
        converged_there += bool(ours) and bool(eq.converged[run])
    assert with_equilibrium >= 30
    assert converged_there == with_equilibrium  # on these games the dynamics always find one


@pytest.mark.parametrize("x, v, n_equilibria", [
    # Found by a random search; the enumeration below is what certifies the count.
    ([82.7, 63.6, 45.5, 24.7], [18.27, 18.09, 15.67, 16.70], 0),
    ([81.6, 60.5, 37.6, 22.0], [15.54, 17.13, 16.77, 13.22], 2),
])
def test_non_convergence_is_reported(make_obs, x, v, n_equilibria):
    """Best responses cycle: not converged, the budget used, the gain left at the last iterate.

    In the first game no pure equilibrium exists on the grid; in the second two exist but the
    best-response dynamics cycle past them (iterated best response is not a complete solver).
    """
    config = small_config(trial_range=0.3)
    obs = make_obs(x, v)
    eq = nash.solve(obs, config)
    assert len(all_equilibria(obs, config)) == n_equilibria
    assert not eq.converged[0]
    assert eq.iterations[0] == config.nash.max_iterations
    gains = [deviation_gain(i, list(eq.speed[0]), obs, config) for i in range(len(x))]
    assert eq.max_gain[0] > TOL
    assert eq.max_gain[0] == pytest.approx(max(gains), abs=1e-9)


def test_converged_runs_are_equilibria_in_a_batch(make_obs):
    config = small_config()
    obs = make_obs(*random_games(30, 4, seed=3, config=config))
    eq = nash.solve(obs, config)
    assert eq.converged.mean() > 0.5
    for run in np.nonzero(eq.converged)[0]:
        assert is_equilibrium(list(eq.speed[run]), obs, config, run)
    # Each run is solved on its own: solving a run alone gives the same profile.
    for run in (0, 7):
        alone = nash.solve(dataclasses.replace(obs, **{
            f.name: getattr(obs, f.name)[run:run + 1] for f in dataclasses.fields(obs)
            if getattr(obs, f.name) is not None}), config)
        np.testing.assert_array_equal(alone.speed[0], eq.speed[run])


# ---------------------------------------------------------------- the policy object


def test_decision_fields_and_diagnostics(make_obs):
    config = small_config()
    obs = make_obs(*random_games(5, 4, seed=4, config=config))
    decision = make_policy("nash", config).decide(obs, Draws(0, np.arange(5), 4, 1))
    assert decision.target_speed.shape == (5, 4)
    assert (decision.kind == DecisionKind.BEST_RESPONSE).all()
    assert (decision.a_causal == 0).all() and np.isnan(decision.p_imitation).all()
    assert decision.lane_change is None
    for key in ("nash_converged", "nash_iterations", "nash_max_gain"):
        assert decision.diagnostics[key].shape == (5,)
    assert set(np.unique(decision.diagnostics["nash_converged"])) <= {0.0, 1.0}
    assert (decision.diagnostics["nash_iterations"] >= 1).all()
    assert (decision.diagnostics["nash_iterations"] <= config.nash.max_iterations).all()


def test_simulation_records_convergence():
    results = cegt.simulate("case1", policies="nash", runs=5, seed=0, duration=1.0)
    steps = results.steps[results.steps.step > 0]
    assert steps.nash_converged.isin([0.0, 1.0]).all()
    assert (steps.nash_iterations >= 1).all()
    assert (results.trajectories.decision[results.trajectories.step > 0] == "best_response").all()


@pytest.mark.parametrize("size", [1, 2, 3, 4, 5, 8, 9, 21, 41, 44])
def test_argmax_is_numpys_with_ties_infinities_and_nans(size):
    """The deciders' four-chain argmax (nash._argmax, also Stackelberg's) picks numpy's index:
    the first maximum, or the first NaN, on values drawn from a few levels so that ties,
    -inf, +inf and NaN land in every chain and at every position."""
    rng = np.random.default_rng(size)
    levels = np.array([-np.inf, -1.0, 0.0, 2.5, np.inf, np.nan])
    for _ in range(400):
        u = np.concatenate([levels[rng.integers(0, levels.size, size)], rng.normal(size=3)])
        for p in (0.0, 0.3):  # without NaN, then with some
            values = np.where(rng.random(u.size) < p, np.nan, np.where(np.isnan(u), 0.0, u))
            expected = int(np.argmax(values[:size]))
            assert nash._argmax(values, size) == expected
            assert nash._argmax_py(values, size) == expected
