"""The compiled step of CEGT and EGT (cegt.fused) gives the numpy step's results bit for bit."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import cegt
from cegt import fused, kernels
from cegt.api import resolve_config
from cegt.policies import make_policy

pytestmark = pytest.mark.skipif(kernels.numba is None, reason="numba is not installed")

CASES = [
    ("case2", []),  # lane changes
    ("ring", ["vehicles.n_vehicles=45", "road.length=750"]),  # the seam, the pass-through lap
    ("case1", ["collision.d_safe=9", "vehicles.gap_low=1", "vehicles.gap_high=6"]),  # contacts
    ("highway", ["vehicles.n_vehicles=300", "vehicles.density=80"]),  # sums > 128 values, sorts
    ("case1", ["causal.window=500"]),  # a window longer than the run
    ("case2", ["dynamics.dt=0.5", "lane_change.probability=1"]),  # coarse steps, every start
]


def _both(engine_paths, scenario, overrides):
    return engine_paths.both(cegt.simulate, scenario, policies="cegt,egt", runs=4, seed=9,
                             duration=3.0, overrides=overrides)


@pytest.mark.parametrize(("scenario", "overrides"), CASES)
def test_compiled_and_numpy_steps_are_identical(engine_paths, scenario, overrides):
    config = resolve_config(scenario, "cegt", overrides=overrides)
    assert fused.supports(config, make_policy("cegt", config), None)
    a, b = _both(engine_paths, scenario, overrides)
    for name in ("trajectories", "runs", "vehicles", "steps"):
        pd.testing.assert_frame_equal(getattr(a, name), getattr(b, name), check_exact=True)


def test_the_cases_exercise_what_they_name(engine_paths):
    _, collide = _both(engine_paths, *CASES[2])
    assert collide.runs.collisions.sum() > 0
    _, change = _both(engine_paths, *CASES[0])
    assert change.runs.lane_changes.sum() > 0


def test_what_the_compiled_step_does_not_cover_takes_the_numpy_step(engine_paths):
    config = resolve_config("case1", "cegt", overrides=["causal.window=20"])  # wraps in the run
    assert not fused.supports(config, make_policy("cegt", config), None)
    assert not fused.supports(config, make_policy("idm", config), None)
    base = resolve_config("case1", "cegt")
    assert not fused.supports(base, make_policy("cegt", base), lambda state: state)
    a, b = _both(engine_paths, "case1", ["causal.window=20"])
    pd.testing.assert_frame_equal(a.trajectories, b.trajectories, check_exact=True)


def test_compiled_sums_add_in_numpys_order():
    rng = np.random.default_rng(3)
    stack, values = kernels.pairwise_scratch()
    for n in [*range(1, 300), 1000, 4097, 12345]:
        row = rng.normal(0, 1e3, n + 5)
        assert kernels._pairwise_sum(row, 0, n, stack, values) == row[:n].sum()
        assert kernels._pairwise_sum(row, 5, n, stack, values) == row[5:].sum()
