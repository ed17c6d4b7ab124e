"""Counter-based randomness: a run depends only on (configuration, seed, run index)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import cegt
from cegt.config import POLICY_NAMES
from cegt.policies import REGISTRY, make_policy
from cegt.results import TABLES
from cegt.state import initial_state

from .conftest import with_

SCENARIO = "case2"
DURATION = 2.0


def run(scenario: str = SCENARIO, **kwargs) -> cegt.Results:
    args = dict(policies="cegt,egt", runs=4, seed=3, duration=DURATION)
    args.update(kwargs)
    return cegt.simulate(scenario, **args)


def assert_tables_equal(a: cegt.Results, b: cegt.Results) -> None:
    for name in TABLES:
        pd.testing.assert_frame_equal(getattr(a, name).reset_index(drop=True),
                                      getattr(b, name).reset_index(drop=True), check_exact=True)


def runs_subset(results: cegt.Results, runs) -> dict[str, pd.DataFrame]:
    out = {}
    for name in TABLES:
        table = getattr(results, name)
        out[name] = table[table.run.isin(runs)].reset_index(drop=True)
    return out


def test_same_inputs_give_identical_tables():
    assert_tables_equal(run(), run())


def test_same_result_in_a_fresh_interpreter():
    """No hidden state (hash seeds, import order): another process computes the same run. It
    imports the package from this checkout's src/, the code under test, not whatever cegt the
    interpreter has installed."""
    src = Path(__file__).resolve().parents[1] / "src"
    checkout = src / "cegt" / "__init__.py"
    if Path(cegt.__file__).resolve() != checkout:
        pytest.skip(f"this process runs cegt from {cegt.__file__}, not the checkout's {checkout}: "
                    f"set PYTHONPATH={src} (or install the checkout editable) to compare them")
    code = ("import cegt; r = cegt.simulate('case2', policies='cegt', runs=2, seed=3, "
            "duration=2.0); print(cegt.__file__, repr(float(r.trajectories.cum_reward.sum())), "
            "repr(float(r.trajectories.x.sum())))")
    where, *out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True,
        env={"PYTHONHASHSEED": "12345", "PATH": "", "PYTHONPATH": str(src)}).stdout.split()
    assert Path(where).resolve() == checkout
    here = run(policies="cegt", runs=2)
    assert [float(v) for v in out] == [float(here.trajectories.cum_reward.sum()),
                                       float(here.trajectories.x.sum())]


@pytest.mark.parametrize("scenario", ["case1", "case2-paper"])
def test_run_prefix_invariance(scenario):
    """runs=3 is exactly the first three runs of runs=10 (same seed), in every table."""
    small = run(scenario=scenario, runs=3)
    large = run(scenario=scenario, runs=10)
    expect = runs_subset(large, [0, 1, 2])
    for name in TABLES:
        pd.testing.assert_frame_equal(getattr(small, name).reset_index(drop=True), expect[name],
                                      check_exact=True)
    assert len(large.runs) == 20 and len(small.runs) == 6


def test_batch_invariance():
    """batch_size 1, 3 and all runs at once give identical tables."""
    whole = run(runs=7)
    for size in (1, 3):
        assert_tables_equal(run(runs=7, batch_size=size), whole)


def test_run_ids_select_the_same_runs():
    """Simulating runs 5 and 2 alone gives those runs of the full set, bit for bit."""
    some = run(runs=7, run_ids=[5, 2])
    full = runs_subset(run(runs=7), [5, 2])
    for name in TABLES:
        mine = getattr(some, name).sort_values(["policy", "run"], kind="stable")
        theirs = full[name].sort_values(["policy", "run"], kind="stable")
        pd.testing.assert_frame_equal(mine.reset_index(drop=True), theirs.reset_index(drop=True),
                                      check_exact=True)


def test_different_seeds_differ():
    a, b = run(seed=3), run(seed=4)
    ta, tb = a.trajectories, b.trajectories
    assert not np.array_equal(ta.x.to_numpy(), tb.x.to_numpy())
    start_a, start_b = ta[ta.step == 0], tb[tb.step == 0]
    assert (start_a.v.to_numpy() != start_b.v.to_numpy()).all()  # every initial speed differs
    assert not np.array_equal(ta.reward.to_numpy(), tb.reward.to_numpy())
    # ... and different runs of one seed differ from each other too.
    first = start_a.query("policy == 'cegt'")
    assert first.query("run == 0").v.tolist() != first.query("run == 1").v.tolist()


def test_initial_states_identical_across_policies():
    """Every registered policy starts each run from the same state (paired comparison)."""
    make_policy("cegt", cegt.preset("case1"))  # fills the registry
    names = [p for p in POLICY_NAMES if p in REGISTRY]
    assert {"cegt", "egt"} <= set(names)
    config = with_(cegt.preset("case2"), dynamics=dict(duration=0.5))
    results = cegt.simulate(config, policies=names, runs=3, seed=9)
    start = results.trajectories.query("step == 0")
    cols = ["run", "vehicle", "lane", "target_lane", "x", "y", "v", "gap", "ttc"]
    frames = [start[start.policy == p][cols].reset_index(drop=True) for p in names]
    for frame in frames[1:]:
        pd.testing.assert_frame_equal(frame, frames[0], check_exact=True)
    state = initial_state(config, 9, np.arange(3))
    np.testing.assert_array_equal(frames[0].x.to_numpy().reshape(3, -1), state.x)


def test_initial_state_depends_on_run_not_on_batch():
    config = cegt.preset("case1")
    together = initial_state(config, 5, np.array([0, 1, 2, 3]))
    alone = initial_state(config, 5, np.array([2]))
    np.testing.assert_array_equal(together.x[2], alone.x[0])
    np.testing.assert_array_equal(together.v[2], alone.v[0])
    assert not np.array_equal(together.x[0], together.x[1])
