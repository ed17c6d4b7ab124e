"""The reading switches of docs/model.md ("Readings") and the literal presets.

Each switch, set away from its default, must give the engine the results of the literal reference
(tests/reference.py) on both engine paths, on runs where it matters (contacts, lane changes); the
compiled step must decline it; and the defaults must stay the compiled step's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import cegt
from cegt import fused
from cegt.config import readings_set
from cegt.experiments.paper import preset_cases
from cegt.policies import make_policy
from cegt.rewards import look_ahead

from .test_reference import check, with_

# Close, slow-ish platoons: contacts at most steps, and more than two vehicles within reach.
CROWDED = dict(vehicles=dict(gap_low=1.0, gap_high=6.0), collision=dict(d_safe=9.0))
SWITCHES = {
    "penalty-not-in-trials": dict(rewards=dict(penalty_in_trials=False)),
    "one-step-look-ahead": dict(rewards=dict(safety_horizon_steps=1)),
    "three-step-look-ahead-coarse-dt": dict(rewards=dict(safety_horizon_steps=3),
                                            dynamics=dict(dt=0.2)),
    "bumper-gap": dict(collision=dict(distance="gap", d_safe=2.0)),
    "consecutive-pairs": dict(collision=dict(pairs="consecutive", d_safe=13.0)),  # 2 apart too
    "contact-steps": dict(metrics=dict(collision_count="contact_steps")),
    "R2-own-influence": dict(causal=dict(adjustment="own", w_c=1.0, beta=50.0)),
    "R3-cumulative-reward": dict(causal=dict(reward_history="cumulative")),
    "R5-positions-per-step": dict(causal=dict(positions="per_step")),
    "R1-R2-R3": dict(causal=dict(beta=50.0, adjustment="own", reward_history="cumulative")),
}


def crowded(scenario: str, **sections) -> cegt.Config:
    """`scenario` with CROWDED and `sections` merged in, 3 s long."""
    merged = {name: dict(values) for name, values in CROWDED.items()}
    for name, values in sections.items():
        merged.setdefault(name, {}).update(values)
    merged.setdefault("dynamics", {}).setdefault("duration", 3.0)
    return with_(cegt.preset(scenario), **merged)


@pytest.mark.parametrize("policy", ["cegt", "egt"])
@pytest.mark.parametrize("scenario", ["case1", "case2"])
@pytest.mark.parametrize("switch", sorted(SWITCHES))
def test_engine_follows_the_reference_with_each_switch(engine_paths, switch, scenario, policy):
    config = crowded(scenario, **SWITCHES[switch])
    assert not fused.supports(config, make_policy(policy, config), None)
    batch = check(engine_paths, config, policy, seed=3, runs=[0, 1, 2])
    assert batch.run_summary["contact_steps"].sum() > 0  # the runs exercise collisions


@pytest.mark.parametrize("scenario", ["case1-literal", "case2-literal"])
def test_literal_presets_follow_the_reference(engine_paths, scenario):
    config = with_(cegt.preset(scenario), dynamics=dict(duration=3.0), **CROWDED)
    for policy in ("cegt", "egt"):
        check(engine_paths, config, policy, seed=1, runs=[0, 1])


def test_defaults_keep_the_compiled_step_and_every_switch_leaves_it():
    base = cegt.preset("case1")
    policy = make_policy("cegt", base)
    assert readings_set(base) == []
    for sections in SWITCHES.values():
        config = with_(base, **sections)
        assert readings_set(config), sections
        assert not fused.supports(config, policy, None)


def test_the_look_ahead_in_steps_follows_dt():
    literal = cegt.preset("case1-literal")
    assert look_ahead(literal) == literal.dynamics.dt == 0.1
    finer = cegt.resolve_config("case1-literal", overrides=["dynamics.dt=0.05"])
    assert look_ahead(finer) == 0.05
    paper = cegt.resolve_config("case1-paper", overrides=["dynamics.dt=0.05"])
    assert look_ahead(paper) == 0.05
    assert look_ahead(cegt.resolve_config("case1", overrides=["dynamics.dt=0.05"])) == 1.0


def test_the_literal_presets_take_every_equation_as_written():
    for name, lanes in (("case1-literal", 1), ("case2-literal", 2)):
        c = cegt.preset(name)
        assert c.road.n_lanes == lanes and c.scenario.name == name
        assert c.rewards.safety_base > 0 and not c.rewards.penalty_in_trials
        assert c.rewards.safety_horizon_steps == 1
        assert c.dynamics.a_min == -math.inf and c.dynamics.a_max == math.inf
        assert c.collision.pairs == "consecutive" and c.collision.distance == "centre"
        assert c.metrics.collision_count == "contact_steps"
        assert c.causal == cegt.preset("case1").causal
    assert preset_cases("literal") == ("case1-literal", "case2-literal")


def test_reward_without_the_causal_term():
    res = cegt.simulate(crowded("case1"), policies="cegt,egt", runs=4, seed=2)
    runs = res.runs.set_index(["policy", "run"])
    egt = runs.loc["egt"]
    assert (egt.total_reward_no_causal == egt.total_reward).all()
    tr = res.trajectories[res.trajectories.policy == "cegt"]
    a_sum = tr.groupby("run").a_causal.sum()
    cegt_runs = runs.loc["cegt"]
    np.testing.assert_allclose(cegt_runs.total_reward - cegt_runs.total_reward_no_causal, a_sum,
                               rtol=1e-9, atol=1e-9)
    assert (a_sum != 0).all()
    per_vehicle = res.vehicles.groupby(["policy", "run"], observed=True) \
        .total_reward_no_causal.sum()
    np.testing.assert_allclose(per_vehicle.loc["cegt"], cegt_runs.total_reward_no_causal)


def test_contact_step_counting_fills_the_collision_columns():
    events = cegt.simulate(crowded("case1"), policies="egt", runs=4, seed=2)
    contact = cegt.simulate(crowded("case1", metrics=dict(collision_count="contact_steps")),
                            policies="egt", runs=4, seed=2)
    assert (contact.runs.collisions == contact.runs.contact_steps).all()
    assert (contact.runs.contact_steps == events.runs.contact_steps).all()  # the same runs
    assert (events.runs.collisions < events.runs.contact_steps).any()
    per_vehicle = contact.vehicles.groupby("run").collisions.sum()
    assert (per_vehicle.to_numpy() == 2 * contact.runs.contact_steps.to_numpy()).all()


def test_consecutive_pairs_drop_the_pairs_further_apart():
    anyp = cegt.simulate(crowded("case1", collision=dict(d_safe=13.0)), policies="egt", runs=6,
                         seed=4, duration=1.0)
    cons = cegt.simulate(crowded("case1", collision=dict(pairs="consecutive", d_safe=13.0)),
                         policies="egt", runs=6, seed=4, duration=1.0)
    first_any = anyp.steps[anyp.steps.step == 1].colliding_pairs.to_numpy()
    first_cons = cons.steps[cons.steps.step == 1].colliding_pairs.to_numpy()
    assert (first_cons <= first_any).all() and (first_cons < first_any).any()
    assert (first_cons <= 3).all()  # four vehicles in one lane: at most three consecutive pairs


def test_beta_may_be_large():
    config = cegt.resolve_config("case1", overrides=["causal.beta=500"])
    assert config.causal.beta == 500.0
