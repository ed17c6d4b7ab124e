"""The human driver (docs/stress.md) and AV penetration among human drivers (`[drivers]`)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

import cegt
from cegt.api import resolve_config
from cegt.policies.human import PARAMETERS, vehicle_parameters
from cegt.policies.mixed import assignment, drivers_of


def test_without_spread_and_dawdling_the_human_is_idm_bit_for_bit():
    """spread 0, dawdle 0: every vehicle has the [idm] parameters and no noise, so the human's
    targets and lane changes are IDM/MOBIL's (the compiled step's bits, tests/test_fused.py)."""
    ov = ["human.spread=0", "human.dawdle=0"]
    human = cegt.simulate("case2", policies="human", runs=3, seed=5, duration=3.0, overrides=ov)
    idm = cegt.simulate("case2", policies="idm", runs=3, seed=5, duration=3.0, overrides=ov)
    for col in ("x", "v", "lane", "target_lane"):
        np.testing.assert_array_equal(human.trajectories[col].to_numpy(),
                                      idm.trajectories[col].to_numpy())


def test_parameters_are_drawn_per_seed_run_and_vehicle():
    config = cegt.preset("highway")
    all_runs = vehicle_parameters(config, 7, np.arange(4), 60)
    one_run = vehicle_parameters(config, 7, np.array([2]), 60)
    other_seed = vehicle_parameters(config, 8, np.arange(4), 60)
    for name, _ in PARAMETERS:
        np.testing.assert_array_equal(all_runs[name][2:3], one_run[name])  # batching-free
        assert not np.array_equal(all_runs[name], other_seed[name])
        assert np.unique(all_runs[name]).size == all_runs[name].size  # every vehicle its own
        spread = np.log(all_runs[name] / getattr(config.idm, name)).std()
        assert 0.07 < spread < 0.13  # the 0.1 asked, over 240 draws
    # The five parameters are independent streams, not one draw reused.
    assert not np.allclose(np.log(all_runs["desired_speed"] / 30.0),
                           np.log(all_runs["time_headway"] / 1.5))


def test_dawdling_slows_the_traffic_and_is_reproducible_per_run():
    base = ["human.spread=0"]
    calm = cegt.simulate("highway", policies="human", runs=2, seed=1, duration=5.0,
                         overrides=base + ["human.dawdle=0"])
    dawdling = cegt.simulate("highway", policies="human", runs=2, seed=1, duration=5.0,
                             overrides=base + ["human.dawdle=1"])
    assert (dawdling.runs.mean_speed.to_numpy() < calm.runs.mean_speed.to_numpy()).all()
    alone = cegt.simulate("highway", policies="human", runs=2, seed=1, duration=5.0,
                          overrides=base + ["human.dawdle=1"], run_ids=[1])
    pd.testing.assert_series_equal(
        dawdling.trajectories.query("run == 1").v.reset_index(drop=True),
        alone.trajectories.v.reset_index(drop=True), check_exact=True)


@pytest.mark.parametrize("scenario", ["highway", "ring"])
@pytest.mark.parametrize("share", [0.0, 0.3, 0.5, 1.0])
def test_penetration_shares_are_exact_per_run_and_drawn_from_seed_and_run(scenario, share):
    ov = [f"drivers.share={share}", "drivers.background=human"]
    config = resolve_config(scenario, policies="cegt", overrides=ov)
    n = config.vehicles.n_vehicles
    runs = np.arange(6)
    codes = assignment(config, "cegt", 3, runs)
    names = drivers_of(config, "cegt")
    av = codes == names.index("cegt")
    assert (av.sum(axis=1) == math.floor(share * n + 0.5)).all()  # exact in every run
    if 0 < share < 1:
        assert "human" in names and ((~av) == (codes == names.index("human"))).all()
        assert len({tuple(row) for row in av}) == len(runs)  # each run its own draw
        np.testing.assert_array_equal(assignment(config, "cegt", 3, runs[3:5]), codes[3:5])
        assert not np.array_equal(assignment(config, "cegt", 4, runs), codes)  # seed matters
        # The policy under test does not move the draw: EGT gets the same vehicles.
        np.testing.assert_array_equal(assignment(config, "egt", 3, runs) == 0, av)


def test_penetration_run_records_who_drives():
    res = cegt.simulate("highway", policies="cegt", runs=3, seed=2, duration=1.0,
                        overrides=["drivers.share=0.25", "drivers.background=human"])
    counts = res.vehicles.groupby(["run", "driver"], observed=True).size().unstack()
    assert (counts["cegt"] == 15).all() and (counts["human"] == 45).all()
    human = res.trajectories.query("driver == 'human' and step > 0")
    assert (human.decision.astype(str) == "idm").all()
