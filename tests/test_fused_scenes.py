"""The compiled step with scripted vehicles (the dynamic scenes) gives the numpy step's bits."""

from __future__ import annotations

import pandas as pd
import pytest

import cegt
from cegt import fused, kernels
from cegt.api import resolve_config
from cegt.policies import make_policy

pytestmark = pytest.mark.skipif(kernels.numba is None, reason="numba is not installed")

CASES = [
    ("braking", ["scripted.deceleration=8", "vehicles.n_vehicles=12"]),
    ("stopgo", ["vehicles.n_vehicles=12"]),
    ("cutin", []),
    ("lanedrop", ["vehicles.n_vehicles=14"]),
]


@pytest.mark.parametrize(("scenario", "overrides"), CASES)
@pytest.mark.parametrize("policy", ["cegt", "egt", "idm"])
def test_scenes_take_the_compiled_step_bit_for_bit(engine_paths, scenario, overrides, policy):
    config = resolve_config(scenario, policy, overrides=overrides)
    mix = make_policy(policy, config).for_batch(0, [0, 1])
    assert fused.supports(config, mix, None)
    a, b = engine_paths.both(cegt.simulate, scenario, policies=policy, runs=3, seed=4,
                             duration=12.0, overrides=overrides)
    for name in ("trajectories", "runs", "vehicles", "steps"):
        pd.testing.assert_frame_equal(getattr(a, name), getattr(b, name), check_exact=True)


@pytest.mark.parametrize(("scenario", "policy", "overrides"), [
    ("highway", "cegt", ["drivers.share=0.5", "drivers.background=human",
                         "vehicles.n_vehicles=30"]),
    ("braking", "nash", ["vehicles.n_vehicles=8"]),
    ("ring", "stackelberg", ["drivers.share=0.5", "drivers.background=human",
                             "vehicles.n_vehicles=30", "road.length=500"]),
])
def test_human_mixes_and_game_drivers_in_scenes_take_the_compiled_step(engine_paths, scenario,
                                                                       policy, overrides):
    config = resolve_config(scenario, policy, overrides=overrides)
    assert fused.supports(config, make_policy(policy, config).for_batch(0, [0]), None)
    a, b = engine_paths.both(cegt.simulate, scenario, policies=policy, runs=2, seed=4,
                             duration=4.0, overrides=overrides)
    for name in ("trajectories", "runs", "vehicles", "steps"):
        pd.testing.assert_frame_equal(getattr(a, name), getattr(b, name), check_exact=True)
