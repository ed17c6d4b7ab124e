"""The compiled per-run deciders of Nash and Stackelberg (`nash.decide_run`,
`stackelberg.decide_run`), as the compiled step will call them.

The batch `decide` loops over runs through the same decider, so here the decider is called one run
at a time with one scratch space reused across runs (as a compiled step would) and must give the
batch decision bit for bit; with a mask of the vehicles it drives it must give, at those vehicles,
the decision of the whole run (what `policies.mixed.Mixed` picks today), touch nothing else, and
match the literal reference there. The one-value reward terms the payoffs are scored with must be
their array forms bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from cegt import rewards
from cegt.config import Config
from cegt.policies import DecisionKind, make_policy, nash
from cegt.policies import stackelberg as st
from cegt.random import Draws

from . import reference_baselines as ref
from .test_reference import assert_close

DRIVERS = {"nash": nash, "stackelberg": st}


def random_runs(make_obs, n_runs: int, n: int, seed: int):
    """An Observation of n_runs runs of n vehicles on two lanes: gaps 0.5-25 m, speeds 0-30 m/s
    (some on the bounds), style errors of sd 0.5."""
    rng = np.random.default_rng(seed)
    length = Config().vehicles.length
    lane = rng.integers(0, 2, (n_runs, n))
    x = np.cumsum(length + rng.uniform(0.5, 25.0, (n_runs, n)), axis=1)
    v = rng.choice([0.0, 0.1, 29.9, 30.0, *rng.uniform(0, 30, 40)], (n_runs, n))
    return make_obs(x, v, lane, style=rng.normal(0.0, 0.5, n_runs))


def work_of(module, config: Config, n: int):
    k = module.constants(config)
    if module is nash:
        return k, nash.scratch(n, k.offsets.size)
    return k, st.scratch(n, k.offsets.size, k.shifts.size)


def decide_each_run(module, config, obs, drives, fill=-7.5):
    """decide_run run by run into outputs pre-filled with `fill` (one scratch for all runs)."""
    arrays = nash.batch_arrays(obs)
    b, n = obs.shape
    k, work = work_of(module, config, n)
    speed, kind = np.full((b, n), fill), np.full((b, n), 99, dtype=np.int8)
    diag = np.full((b, len(module.DIAGNOSTICS)), fill)
    for run in range(b):
        row = [a[run] for a in arrays]
        module.decide_run(*row, np.ascontiguousarray(drives[run]), k, work, speed[run],
                          kind[run], diag[run])
    return speed, kind, diag


@pytest.mark.parametrize("name", DRIVERS)
def test_per_run_decider_is_the_batch_decision(make_obs, name):
    config = Config()
    obs = random_runs(make_obs, 25, 5, seed=11)
    d = make_policy(name, config).decide(obs, Draws(0, np.arange(25), 5, 1))
    speed, kind, diag = decide_each_run(DRIVERS[name], config, obs, np.ones(obs.shape, bool))
    np.testing.assert_array_equal(speed, d.target_speed)
    np.testing.assert_array_equal(kind, d.kind)
    for row, key in enumerate(DRIVERS[name].DIAGNOSTICS):
        np.testing.assert_array_equal(diag[:, row], d.diagnostics[key])
    if name == "stackelberg":
        want = np.where(obs.follower >= 0, DecisionKind.LEADER, DecisionKind.FOLLOWER)
        np.testing.assert_array_equal(kind, want)


@pytest.mark.parametrize("name", DRIVERS)
def test_masked_vehicles_get_the_whole_run_decision_and_others_are_untouched(make_obs, name):
    config = Config()
    obs = random_runs(make_obs, 40, 5, seed=12)
    rng = np.random.default_rng(5)
    drives = rng.random(obs.shape) < 0.4
    drives[0] = False  # a run with no vehicle of this driver
    drives[1] = True
    whole = make_policy(name, config).decide(obs, Draws(0, np.arange(40), 5, 1))
    speed, kind, diag = decide_each_run(DRIVERS[name], config, obs, drives)
    np.testing.assert_array_equal(speed[drives], whole.target_speed[drives])
    np.testing.assert_array_equal(kind[drives], whole.kind[drives])
    assert (speed[~drives] == -7.5).all() and (kind[~drives] == 99).all()
    some = drives.any(axis=1)
    for row, key in enumerate(DRIVERS[name].DIAGNOSTICS):
        if name == "nash":  # the equilibrium of the run, computed only if it drives a vehicle
            np.testing.assert_array_equal(diag[some, row], whole.diagnostics[key][some])
            assert (diag[~some, row] == -7.5).all()
        else:  # the run's assumed weight, always
            np.testing.assert_array_equal(diag[:, row], whole.diagnostics[key])
    # And the literal reference of the whole run, at the driven vehicles.
    want = ref.ReferencePolicy(config, name).decide(obs)
    assert_close(speed[drives], want.target_speed[drives], f"{name} masked target_speed")


def test_stackelberg_solves_only_the_pairs_its_vehicles_need(make_obs):
    """Driving pair leaders only, the other pairs are not solved; one driven rear-most vehicle
    needs every pair of its run (its payoff has the run's mean planned speed)."""
    config = Config()
    obs = make_obs([80.0, 60.0, 40.0, 20.0], [15.0, 17.0, 19.0, 14.0], style=0.2)
    k, work = work_of(st, config, 4)
    arrays = [a[0] for a in nash.batch_arrays(obs)]
    whole = st.solve_pairs(obs, config)
    speed, kind, diag = np.full(4, np.nan), np.zeros(4, np.int8), np.zeros(1)
    st.decide_run(*arrays, np.array([False, True, False, False]), k, work, speed, kind, diag)
    reaction = work[12]
    assert (reaction[0] == -1).all() and (reaction[2] == -1).all()  # pairs (0, 1), (2, 3) skipped
    np.testing.assert_array_equal(reaction[1], whole.reaction[0, 1])
    assert speed[1] == whole.target[0, 1] and np.isnan(speed[[0, 2, 3]]).all()
    st.decide_run(*arrays, np.array([False, False, False, True]), k, work, speed, kind, diag)
    np.testing.assert_array_equal(work[12][:3], whole.reaction[0, :3])
    assert speed[3] == whole.target[0, 3] and kind[3] == DecisionKind.FOLLOWER


def test_deciders_are_compiled_without_numbas_runtime():
    """No reference counting and no allocation inside: the flag that forbids both."""
    pytest.importorskip("numba")
    for module in DRIVERS.values():
        assert module.decide_run.targetoptions.get("_nrt") is False


def test_one_value_reward_terms_are_the_array_forms():
    rng = np.random.default_rng(3)
    d = np.concatenate([rng.uniform(-5.0, 60.0, 200), [0.0, 1.0, np.inf, 0.5]])
    v = rng.uniform(0.0, 30.0, d.size)
    v_avg = np.concatenate([rng.uniform(-1.0, 30.0, d.size - 2), [0.0, -0.0]])
    safety = [rewards.safety_at(a, 2.5) for a in d]
    np.testing.assert_array_equal(safety, rewards.safety(d, 2.5))
    efficiency = [rewards.efficiency_at(a, b, 1.5) for a, b in zip(v, v_avg, strict=True)]
    np.testing.assert_array_equal(efficiency, rewards.efficiency(v, v_avg, 1.5))
    contact = [rewards.contact_at(a, 5.0, 4.5) for a in d]
    np.testing.assert_array_equal(contact, rewards.contact_predicted(d, 5.0, 4.5))
