"""The library entry point: `simulate(...)` returns Results for one or more policies on common runs."""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path
from typing import Iterable

import numpy as np

from . import scenarios
from .config import Config, ConfigError, apply_overrides, validate
from .policies import make_policy, registry
from .results import FolderWriter, Results, concat, tables, version
from .simulate import kept_steps, simulate_batch


def resolve_config(scenario: str | Config = "case1", policies: str | Iterable[str] | None = None,
                   runs: int | None = None, seed: int | None = None,
                   duration: float | None = None, overrides: Iterable[str] = ()) -> Config:
    """The fully resolved configuration: scenario, then overrides, then explicit arguments."""
    config = scenarios.resolve(scenario) if isinstance(scenario, str) else validate(scenario)
    config = apply_overrides(config, list(overrides))
    run = config.run
    if policies is not None:
        names = tuple(p.strip() for p in policies.split(",")) if isinstance(policies, str) \
            else tuple(policies)
        for name in names:
            registry.resolve(name, what="policy")
        if len(set(names)) != len(names):
            raise ConfigError(f"policy list {','.join(names)}: a policy is named twice")
        run = dataclasses.replace(run, policies=names)
    if runs is not None:
        run = dataclasses.replace(run, runs=runs)
    if seed is not None:
        run = dataclasses.replace(run, seed=seed)
    config = dataclasses.replace(config, run=run)
    if duration is not None:
        config = dataclasses.replace(config, dynamics=dataclasses.replace(config.dynamics,
                                                                          duration=duration))
    config = validate(config)
    registry.check(config)  # every driver named loads, before anything runs or is written
    return config


def run_indices(config: Config) -> np.ndarray:
    return np.arange(config.run.runs, dtype=np.int64)


def simulate(scenario: str | Config = "case1", policies: str | Iterable[str] | None = None,
             runs: int | None = None, seed: int | None = None, duration: float | None = None,
             overrides: Iterable[str] = (), batch_size: int | None = None,
             run_ids: Iterable[int] | None = None, progress=None,
             out: str | Path | None = None) -> Results:
    """Simulate every requested policy on the same runs and return their tables.

    A run's result depends only on (configuration, seed, run index): `batch_size` and `run_ids`
    change how the work is cut, never what it computes. `progress`, if given, is called once per
    simulated step of a batch with the number of vehicle-steps done. With `out`, the results
    folder is written while simulating: trajectories are streamed to out/trajectories.parquet in
    row groups, never held whole, and the returned Results has every table but an empty
    `trajectories` (read them with `load_results(out)`). A driver that fails (docs/policies.md)
    is a `policies.DriverError` (a ConfigError) naming it; the folder is then not written.
    """
    config = resolve_config(scenario, policies, runs, seed, duration, overrides)
    ids = run_indices(config) if run_ids is None else np.asarray(list(run_ids), dtype=np.int64)
    size = len(ids) if not batch_size else int(batch_size)
    if out is not None:  # a streamed batch hands whole runs over at once (see FolderWriter)
        from .simulate import STREAM_BLOCK_ROWS  # read now: tests make the groups small

        rows = len(kept_steps(config)) * config.vehicles.n_vehicles
        size = min(size, max(1, STREAM_BLOCK_ROWS // max(rows, 1)))
    policies = {name: make_policy(name, config) for name in config.run.policies}  # may raise
    writer = FolderWriter(out, config) if out is not None else contextlib.nullcontext()
    with writer:
        parts = []
        for name, policy in policies.items():
            for start in range(0, len(ids), max(size, 1)):
                chunk = ids[start:start + size]
                on_step = None if progress is None else (lambda c=chunk: progress(
                    len(c) * config.vehicles.n_vehicles))
                sink = writer.sink(name, chunk) if out is not None else None
                batch = simulate_batch(config, policy, config.run.seed, chunk, on_step, sink=sink)
                parts.append(tables(config, name, batch, config.run.seed, config.run.policies))
                batch.release()  # the tables hold copies: its storage serves the next batch
        if out is not None:
            return writer.close(parts, version())
    return Results(config=config, version=version(), **concat(parts))
