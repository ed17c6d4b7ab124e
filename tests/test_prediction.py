"""The predictive trial scoring of CEGT and EGT (config.prediction, docs/model.md E1).

The defaults are today's scoring bit for bit (tests/test_golden.py guards every preset too); a
leader that brakes makes constant-acceleration prediction brake earlier than constant velocity;
the IDM prediction matches a hand computation; the compiled and numpy scorings agree; bad values
are refused by name; the CLI takes the fields.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest

import cegt
from cegt import fused, kernels, rewards
from cegt.cli import main
from cegt.config import Config, ConfigError, apply_overrides, from_dict, readings_set
from cegt.dynamics import contact_distance
from cegt.policies import cegt as cegt_policy
from cegt.policies import predict
from cegt.policies.base import Observation, trial_offsets
from cegt.policies.registry import build
from cegt.rewards import look_ahead
from cegt.simulate import simulate_batch

from .conftest import with_

CA, IDM = "constant_acceleration", "idm"


def _random_obs(rng, b: int, n: int) -> Observation:
    v = rng.uniform(0, 30, (b, n))
    v[rng.random((b, n)) < 0.2] = rng.choice([0.0, 30.0, 0.05, 29.95])
    gap = rng.uniform(-6, 40, (b, n))
    gap[rng.random((b, n)) < 0.2] = np.inf
    v_leader = np.where(np.isfinite(gap), rng.uniform(0, 30, (b, n)), 0.0)
    gap_of_leader = rng.uniform(-3, 60, (b, n))
    gap_of_leader[rng.random((b, n)) < 0.3] = np.inf
    z = np.zeros((b, n))
    zi = z.astype(int)
    return Observation(x=z, v=v, y=z, lane=zi, target_lane=zi, desired_lane=zi, leader=zi,
                       follower=zi, gap=gap, gap_behind=z, v_leader=v_leader, previous_reward=z,
                       c_bar=np.zeros(b), cooperation=rng.normal(0, 5, (b, n)), style=np.zeros(b),
                       a_leader=rng.uniform(-8, 4, (b, n)), gap_of_leader=gap_of_leader,
                       v_leader_of_leader=rng.uniform(0, 30, (b, n)))


def _todays_scores(obs: Observation, config: Config, trials, a_causal):
    """score_trials as it was before the prediction: the reward terms of the trial at d = g +
    (v_l - t) h, composed as numpy arrays."""
    n, r, veh = obs.shape[1], config.rewards, config.vehicles
    v_avg = (obs.v.sum(axis=1)[:, None, None] - obs.v[..., None] + trials) / n
    d = rewards.predicted_gap(obs.gap[..., None], obs.v_leader[..., None], trials,
                              look_ahead(config))
    reach = contact_distance(config.collision.d_safe, veh.length, config.collision.distance)
    collision = np.where(rewards.contact_predicted(d, reach, veh.length), r.collision_penalty, 0.0)
    if not r.penalty_in_trials:
        collision = np.zeros_like(collision)
    score = (rewards.safety(d, r.safety_base) + rewards.efficiency(trials, v_avg, r.efficiency_base)
             + collision + (obs.cooperation + a_causal)[..., None])
    feasible = (trials >= config.dynamics.v_min) & (trials <= config.dynamics.v_max)
    return np.where(feasible, score, -np.inf)


def test_constant_velocity_one_step_is_todays_scoring_bit_for_bit(engine_paths):
    rng = np.random.default_rng(18)
    ev = Config().evolution
    offsets = trial_offsets(ev.trial_range, ev.trial_step)
    stated = from_dict({"prediction": {"model": "constant_velocity", "steps": 1}})
    literal = cegt.preset("case1-literal")  # the look-ahead in steps: h = dt
    for config in (Config(), stated, literal):
        assert predict.is_default(config)
        assert not [key for key in readings_set(config) if key.startswith("prediction.")]
        for _ in range(10):
            obs = _random_obs(rng, int(rng.integers(1, 5)), int(rng.integers(1, 9)))
            a = rng.normal(0, 0.1, obs.shape)
            trials = obs.v[..., None] + offsets
            with engine_paths.on("numpy"):
                got = cegt_policy.score_trials(obs, config, trials, a)
            assert np.array_equal(got, _todays_scores(obs, config, trials, a))
            # and the mutation on both paths (the compiled one is kernels.mutate_best, unchanged)
            on_numpy, compiled = engine_paths.both(cegt_policy.mutate, obs, config, a)
            best = np.argmax(_todays_scores(obs, config, trials, a), axis=-1)
            assert np.array_equal(on_numpy, np.take_along_axis(trials, best[..., None], -1)[..., 0])
            assert np.array_equal(compiled, on_numpy)


@pytest.mark.skipif(kernels.numba is None, reason="numba is not installed")
@pytest.mark.parametrize(("model", "steps"), [(m, h) for m in (CA, IDM) for h in (1, 3, 10)]
                         + [("constant_velocity", 3), ("constant_velocity", 10)])
def test_compiled_prediction_equals_the_numpy_scoring(engine_paths, model, steps):
    rng = np.random.default_rng(steps)
    config = from_dict({"prediction": {"model": model, "steps": steps}})
    for _ in range(8):
        obs = _random_obs(rng, int(rng.integers(1, 5)), int(rng.integers(1, 9)))
        a = rng.normal(0, 0.1, obs.shape)
        on_numpy, compiled = engine_paths.both(cegt_policy.mutate, obs, config, a)
        assert np.array_equal(on_numpy, compiled)


def _pair(make_obs, gap: float, v: float, **leader_fields) -> Observation:
    """A leader (vehicle 0, free road) and its follower (vehicle 1) `gap` m behind, both at v."""
    obs = make_obs([gap + 5.0, 0.0], [v, v])
    assert obs.leader.tolist() == [[-1, 0]]
    return dataclasses.replace(obs, **{k: np.array([[0.0, x]]) for k, x in leader_fields.items()})


def _reference_best(v: float, gap: float, means, horizon: float) -> float:
    """The best trial of the follower of `_pair`, scored literally: d = min_k g + (V_k - t) k tau,
    R = -100 / max(d, 1) + 10 t / v_avg (two vehicles), trials v - 2 .. v + 2 by 0.1."""
    h = len(means)
    best, best_score = None, -math.inf
    for offset in trial_offsets(2.0, 0.1):
        t = v + offset
        d = min(gap + (means[k - 1] - t) * horizon * k / h for k in range(1, h + 1))
        score = -100.0 / max(d, 1.0) + 10.0 * t / ((v + t) / 2)
        if score > best_score:
            best, best_score = t, score
    return best


def test_a_braking_leader_makes_constant_acceleration_brake_earlier(engine_paths, make_obs):
    # 21 m behind a leader at 20 m/s that brakes at 3 m/s^2: holding its speed it leaves the gap
    # as it is, so constant velocity speeds up; kept for the 1 s look-ahead, the braking takes
    # 1.65 m of it, so constant acceleration slows down.
    v, gap, a_l = 20.0, 21.0, -3.0
    obs = _pair(make_obs, gap, v, a_leader=a_l)
    zero = np.zeros(obs.shape)
    constant = Config()
    ahead = from_dict({"prediction": {"model": CA, "steps": 10}})
    assert look_ahead(ahead) == 1.0
    tau = 0.1
    means = [v + a_l * tau * (k + 1) / 2 for k in range(1, 11)]  # arithmetic mean of u_1..u_k
    assert predict.leader_means(obs, ahead)[0, 1] == pytest.approx(means, abs=1e-12)
    want_cv, want_ca = _reference_best(v, gap, [v], 1.0), _reference_best(v, gap, means, 1.0)
    assert want_cv > v > want_ca
    for path in engine_paths.names:
        with engine_paths.on(path):
            cv = cegt_policy.mutate(obs, constant, zero)[0, 1]
            ca = cegt_policy.mutate(obs, ahead, zero)[0, 1]
        assert cv == pytest.approx(want_cv, abs=1e-9), path
        assert ca == pytest.approx(want_ca, abs=1e-9), path
    # a leader holding its speed (a = 0) is predicted as constant velocity predicts it
    still = _pair(make_obs, gap, v, a_leader=0.0)
    assert cegt_policy.mutate(still, ahead, zero)[0, 1] == pytest.approx(want_cv, abs=1e-9)


def _idm_by_hand(v: float, s: float, w: float) -> float:
    """IDM with config.idm's defaults (v0 30, T 1.5 s, s0 2 m, a 1, b 1.5, delta 4), written out."""
    s_star = 2.0 + max(0.0, v * 1.5 + v * (v - w) / (2 * math.sqrt(1.0 * 1.5)))
    return 1.0 * (1 - (v / 30.0) ** 4 - (s_star / s) ** 2)


def test_idm_prediction_against_a_hand_computation(engine_paths, make_obs):
    # The leader (20 m/s) is 40 m behind a vehicle at 18 m/s: IDM brakes it gently.
    v, gap, s, w = 20.0, 30.0, 40.0, 18.0
    obs = _pair(make_obs, gap, v, gap_of_leader=s, v_leader_of_leader=w)
    config = from_dict({"prediction": {"model": IDM, "steps": 2}})
    tau = 0.5
    a0 = _idm_by_hand(v, s, w)
    u1 = v + a0 * tau
    s1 = s + (w - u1) * tau
    u2 = u1 + _idm_by_hand(u1, s1, w) * tau
    assert -1.0 < a0 < 0.0  # inside the bounds: no clipping
    means = predict.leader_means(obs, config)[0, 1]
    assert means == pytest.approx([u1, (u1 + u2) / 2], abs=1e-12)
    t = 21.0
    d = predict.scored_gap(np.array([gap]), means, np.array([t]), 1.0, 2)[0]
    assert d == pytest.approx(min(gap + (u1 - t) * 0.5, gap + ((u1 + u2) / 2 - t) * 1.0),
                              abs=1e-12)
    want = _reference_best(v, gap, [u1, (u1 + u2) / 2], 1.0)
    for path in engine_paths.names:
        with engine_paths.on(path):
            got = cegt_policy.mutate(obs, config, np.zeros(obs.shape))[0, 1]
        assert got == pytest.approx(want, abs=1e-9), path
    # a hard-braking IDM leader is held to dynamics.a_min (-6 m/s^2)
    close = _pair(make_obs, gap, v, gap_of_leader=8.0, v_leader_of_leader=5.0)
    one = from_dict({"prediction": {"model": IDM, "steps": 1}})
    assert predict.leader_means(close, one)[0, 1, 0] == v - 6.0


def test_egt_takes_the_same_option(make_obs):
    obs = _pair(make_obs, 21.0, 20.0, a_leader=-3.0)
    ahead = from_dict({"prediction": {"model": CA, "steps": 10}})
    from cegt.random import Draws

    draws = Draws(0, np.array([0]), 2, 1)
    no_imitation = with_(ahead, evolution=dict(p_imitation=0.0))
    plain = with_(Config(), evolution=dict(p_imitation=0.0))
    got = build("egt", no_imitation).decide(obs, draws).target_speed[0, 1]
    assert got == cegt_policy.mutate(obs, no_imitation, np.zeros(obs.shape))[0, 1]
    assert got < build("egt", plain).decide(obs, draws).target_speed[0, 1]


def test_missing_leader_fields_are_named(make_obs):
    obs = make_obs([26.0, 0.0], [20.0, 20.0])  # built outside simulate.observe: no a_leader
    with pytest.raises(ValueError, match="a_leader"):
        cegt_policy.mutate(obs, from_dict({"prediction": {"model": CA}}), np.zeros(obs.shape))
    with pytest.raises(ValueError, match="gap_of_leader, v_leader_of_leader"):
        cegt_policy.mutate(obs, from_dict({"prediction": {"model": IDM}}), np.zeros(obs.shape))


def test_simulate_observe_fills_the_leader_fields():
    from cegt.simulate import simulate_batch

    config = cegt.resolve_config("case1", overrides=["prediction.model=idm", "dynamics.duration=1",
                                                     "run.runs=2"])
    seen = []

    class Spy:
        name = "spy"

        def __init__(self):
            self.inner = build("cegt", config)

        def decide(self, obs, draws):
            seen.append(obs)
            return self.inner.decide(obs, draws)

    simulate_batch(config, Spy(), seed=0, runs=np.arange(2))
    before, obs = seen[-2], seen[-1]
    # a single-lane platoon, AV k + 1 behind AV k: vehicle i's leader is i - 1
    assert np.array_equal(obs.leader, np.broadcast_to(np.arange(-1, 3), (2, 4)))
    applied = (obs.v - before.v) / config.dynamics.dt  # state.a: the last step's acceleration
    assert np.array_equal(obs.a_leader, np.concatenate([np.zeros((2, 1)), applied[:, :-1]], 1))
    assert applied[:, :-1].any()
    assert np.isinf(obs.gap_of_leader[:, :2]).all()  # AV 1 has no leader, so AV 2's leader none
    assert np.array_equal(obs.gap_of_leader[:, 2:], obs.gap[:, 1:-1])
    assert np.array_equal(obs.v_leader_of_leader[:, :2], np.zeros((2, 2)))
    assert np.array_equal(obs.v_leader_of_leader[:, 2:], obs.v[:, :-2])


def test_the_compiled_step_runs_the_prediction_as_the_numpy_step_does(monkeypatch):
    base = apply_overrides(cegt.preset("case1"), ["dynamics.duration=3", "run.runs=4"])
    speeds = {}
    for overrides in ([f"prediction.model={CA}", "prediction.steps=10"],
                      ["prediction.model=idm", "prediction.steps=3", "collision.d_safe=9"],
                      ["prediction.steps=4"]):
        config = apply_overrides(base, overrides)
        assert readings_set(config) == []
        for name in ("cegt", "egt"):
            policy = build(name, config)
            assert fused.supports(config, policy, None) or not kernels.enabled()
            compiled = simulate_batch(config, policy, 0, np.arange(4))
            with monkeypatch.context() as m:
                m.setattr(fused, "supports", lambda *a: False)
                numpy_step = simulate_batch(config, policy, 0, np.arange(4))
            for field in ("x", "v", "kind", "reward"):
                np.testing.assert_array_equal(compiled.trajectories[field],
                                              numpy_step.trajectories[field], err_msg=field)
            speeds[overrides[0], name] = compiled.trajectories["v"]
    # The prediction changes what is chosen (the test would pass on a switch ignored by both).
    plain = simulate_batch(base, build("cegt", base), 0, np.arange(4)).trajectories["v"]
    assert not np.array_equal(plain, speeds[f"prediction.model={CA}", "cegt"])


@pytest.mark.parametrize(("data", "fragment"), [
    ({"model": "kalman"}, "prediction.model = 'kalman': must be one of constant_velocity, "
                          "constant_acceleration, idm"),
    ({"steps": 0}, "prediction.steps = 0: must be >= 1"),
    ({"steps": 1.5}, "prediction.steps"),
    ({"steps": 1001}, "prediction.steps = 1001: must be <= 1000"),
    ({"horizon": 3}, "prediction.horizon: unknown field; allowed: model, steps"),
])
def test_bad_values_are_refused_by_name(data, fragment):
    with pytest.raises(ConfigError, match="^" + fragment.replace("(", r"\(").replace(")", r"\)")
                       .replace(".", r"\.").replace("[", r"\[")):
        from_dict({"prediction": data})


def test_cli_takes_the_prediction(tmp_path, capsys):
    common = ["simulate", "--scenario", "case1", "--policy", "cegt", "--runs", "3", "--seed", "2",
              "--duration", "3", "--quiet"]
    assert main(common + ["--out", str(tmp_path / "cv")]) == 0
    assert main(common + ["--set", "prediction.model=constant_acceleration", "--set",
                          "prediction.steps=10", "--out", str(tmp_path / "ca")]) == 0
    ca, cv = cegt.load_results(tmp_path / "ca"), cegt.load_results(tmp_path / "cv")
    assert ca.config.prediction.model == CA and ca.config.prediction.steps == 10
    assert "[prediction]" in (tmp_path / "ca" / "config.toml").read_text()
    assert not ca.trajectories.v.equals(cv.trajectories.v)  # the drivers saw it
    again = cegt.simulate(ca.config)  # the API gives the same run
    pd.testing.assert_frame_equal(again.runs, ca.runs)
    capsys.readouterr()
    assert main(common + ["--set", "prediction.model=kalman", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "prediction.model" in err and "constant_acceleration" in err
    assert not (tmp_path / "x").exists()
