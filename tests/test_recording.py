"""Recording: thinned trajectories, summaries only, and trajectories streamed to Parquet in row groups.

The summaries come from running totals over every step, so they never depend on what is kept.
"""

from __future__ import annotations

from importlib import import_module

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

import cegt
from cegt.storage import Pool

engine = import_module("cegt.simulate")  # the module (cegt.simulate is also the function)

KW = dict(policies="cegt,egt,idm", runs=5, seed=4, duration=3.0)


def _assert_same(a, b, tables=("runs", "vehicles", "steps", "trajectories")):
    for name in tables:
        pd.testing.assert_frame_equal(getattr(a, name), getattr(b, name), check_exact=True)


@pytest.mark.parametrize("every", [2, 7, 100])
def test_record_every_keeps_every_kth_step_and_the_same_summaries(every):
    full = cegt.simulate("case2", **KW)
    thin = cegt.simulate("case2", **KW, overrides=[f"run.record_every={every}"])
    _assert_same(full, thin, ("runs", "vehicles", "steps"))
    kept = sorted(thin.trajectories.step.unique())
    assert kept == list(range(0, full.config.n_steps + 1, every))
    expected = full.trajectories[full.trajectories.step % every == 0].reset_index(drop=True)
    pd.testing.assert_frame_equal(thin.trajectories, expected, check_exact=True)


def test_summary_only_keeps_no_trajectory_but_every_column(tmp_path):
    full = cegt.simulate("case1", **KW)
    none = cegt.simulate("case1", **KW, overrides=["run.record_every=0"], out=tmp_path / "r")
    loaded = cegt.load_results(tmp_path / "r")
    assert len(loaded.trajectories) == 0
    assert list(loaded.trajectories.columns) == list(full.trajectories.columns)
    _assert_same(full, loaded, ("runs", "vehicles", "steps"))
    _assert_same(full, none, ("runs", "vehicles", "steps"))


def test_streamed_folder_holds_row_groups_and_loads_as_in_memory(tmp_path, monkeypatch):
    monkeypatch.setattr(engine, "STREAM_BLOCK_ROWS", 60)  # a few steps of a 5 x 4 batch per group
    memory = cegt.simulate("case1", **KW, batch_size=3)
    cegt.simulate("case1", **KW, batch_size=3, out=tmp_path / "s")
    groups = pq.ParquetFile(tmp_path / "s" / "trajectories.parquet").num_row_groups
    assert groups > 3 * 2 * 3  # policies x batches x more than one block each
    _assert_same(memory, cegt.load_results(tmp_path / "s"))


def test_an_interrupted_stream_leaves_nothing(tmp_path):
    calls = []

    def stop(_):
        calls.append(1)
        if len(calls) == 20:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        cegt.simulate("case1", **KW, out=tmp_path / "never", progress=stop)
    assert not (tmp_path / "never").exists()
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "notes.txt").write_text("mine")
    with pytest.raises(KeyboardInterrupt):
        calls.clear()
        cegt.simulate("case1", **KW, out=tmp_path / "old", progress=stop)
    assert [p.name for p in (tmp_path / "old").iterdir()] == ["notes.txt"]


def test_record_every_on_the_command_line(tmp_path):
    from cegt.cli import main

    assert main(["simulate", "--runs", "2", "--duration", "1", "--record-every", "4", "--quiet",
                 "--out", str(tmp_path / "a")]) == 0
    assert sorted(cegt.load_results(tmp_path / "a").trajectories.step.unique()) == [0, 4, 8]
    assert main(["simulate", "--runs", "2", "--duration", "1", "--summary-only", "--quiet",
                 "--out", str(tmp_path / "b")]) == 0
    assert cegt.load_results(tmp_path / "b").trajectories.empty
    assert main(["simulate", "--record-every", "-1", "--out", str(tmp_path / "c")]) == 2
    assert not (tmp_path / "c").exists()


def test_the_pool_hands_out_an_array_only_after_its_owner_gave_it_back():
    pool = Pool()
    shape = (3, 7, 5)
    first = pool.take(shape)
    assert pool.take(shape) is not first  # taken, not given back: never handed out again
    pool.give(first[1:])  # a view: its memory belongs to `first`, so it is not kept
    assert pool.take(shape) is not first
    pool.give(first, first)  # given twice: kept once
    assert pool.take(shape, np.int64) is not first  # another dtype
    assert pool.take(shape) is first
    assert pool.take(shape) is not first  # it left the pool when it was taken


def _case2(runs: int):
    from cegt.api import resolve_config
    from cegt.policies import make_policy

    config = resolve_config("case2", "cegt", runs, 0, 3.0, [])
    return config, make_policy("cegt", config)


def test_a_held_batch_is_never_overwritten_and_released_storage_gives_the_same_results():
    """The storage of a batch whose result is held is never handed to a later batch; once the
    result is released, the next batch of that shape writes into it, with the same results."""
    config, policy = _case2(6)
    runs = np.arange(6)
    first = engine.simulate_batch(config, policy, 0, runs)
    held = {k: v.copy() for k, v in first.trajectories.items()}
    for offset in (6, 12):  # later batches, released at once: they reuse each other's storage
        later = engine.simulate_batch(config, policy, 0, runs + offset)
        assert not any(np.shares_memory(a, b) for a in later.storage for b in first.storage)
        later.release()
    for name, values in held.items():
        assert np.array_equal(first.trajectories[name], values, equal_nan=True), name
    storage = list(first.storage)
    first.release()
    assert first.trajectories == {} and first.storage == []
    again = engine.simulate_batch(config, policy, 0, runs)  # into the released storage
    assert any(a is b for a in again.storage for b in storage)
    for name, values in held.items():
        assert np.array_equal(again.trajectories[name], values, equal_nan=True), name


def test_held_results_of_the_api_survive_later_simulations():
    """api.simulate releases a batch's storage once its tables are made: the tables are copies
    (one run is the shape whose reshapes are views of the storage)."""
    first = cegt.simulate("case2", "cegt", runs=1, seed=0, duration=3.0)
    copy = first.trajectories.copy(deep=True)
    for seed in (1, 2):
        cegt.simulate("case2", "cegt", runs=1, seed=seed, duration=3.0)
    pd.testing.assert_frame_equal(first.trajectories, copy, check_exact=True)
