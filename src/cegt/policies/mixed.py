"""Drivers per vehicle: a run whose vehicles have different drivers (the `[drivers]` section).

The vehicles of a run are split once, at t = 0 (`assignment`): those `drivers.assign` names keep
their driver; of the others, round(share * others) (half up) are driven by the policy under test
(the `run.policies` entry being run) and the rest by `drivers.background`. Which ones is drawn from
(seed, run) alone (Purpose.DRIVER, one uniform per vehicle: the smallest are the policy's), never
from the policy, so every policy of a comparison sees the same initial states and the same
assignment, whatever the batching.

`Mixed` holds one policy per distinct driver and, bound to a batch (`for_batch`), the (runs,
vehicles) assignment. Each step it calls each driver's decide once on the whole batch and takes each
vehicle's decision from its own driver. A driver's draws are keyed by (seed, run, step, vehicle,
purpose), so a vehicle sees the same random numbers as in a pure run of its driver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..config import Config, mixes, parse_assign
from ..random import Draws, Purpose, uniform
from .base import Decision, Observation, Policy, complete
from .registry import build

UNDER_TEST = 0  # the code of the policy under test in an assignment


def drivers_of(config: Config, policy: str) -> tuple[str, ...]:
    """The distinct drivers of a run of `policy`: the policy under test first (code 0), then the
    assigned drivers in the order of `drivers.assign`, then the background if the share leaves
    vehicles to it. A code of `assignment` indexes this tuple."""
    names = [policy]
    for _, _, name in parse_assign(config.drivers.assign, config.vehicles.n_vehicles):
        names.append(name)
    if config.drivers.share < 1 and config.drivers.background:
        names.append(config.drivers.background)
    return tuple(dict.fromkeys(names))


def assignment(config: Config, policy: str, seed: int, runs: np.ndarray) -> np.ndarray:
    """Driver code (into `drivers_of`) of every vehicle, (runs, vehicles) int64.

    Assigned vehicles keep their driver; of the m others, the k = floor(share * m + 1/2) with the
    smallest U(seed, run, step 0, vehicle, DRIVER) are the policy's, the rest the background's.
    """
    runs = np.asarray(runs, dtype=np.int64)
    n, names = config.vehicles.n_vehicles, drivers_of(config, policy)
    fixed = np.full(n, -1, dtype=np.int64)
    for first, last, name in parse_assign(config.drivers.assign, n):
        fixed[first - 1:last] = names.index(name)
    free = fixed < 0
    m = int(free.sum())
    k = min(m, math.floor(config.drivers.share * m + 0.5))
    codes = np.broadcast_to(np.where(free, UNDER_TEST, fixed), (len(runs), n)).copy()
    if k == m:
        return codes
    u = uniform(seed, runs[:, None], 0, np.arange(n)[None, :], Purpose.DRIVER)
    u = np.where(free, u, np.inf)  # assigned vehicles rank last, after every free one
    rank = np.empty_like(codes)
    np.put_along_axis(rank, np.argsort(u, axis=1, kind="stable"), np.arange(n)[None, :], axis=1)
    background = names.index(config.drivers.background)
    return np.where(free, np.where(rank < k, UNDER_TEST, background), fixed)


def driver_codes(config: Config, policy: str, seed: int, runs: np.ndarray,
                 categories: tuple[str, ...]) -> np.ndarray:
    """Every vehicle's driver as an index into `categories` (the `driver` column), (runs,
    vehicles); without a mix every vehicle is the policy's."""
    if not mixes(config):
        return np.full((len(runs), config.vehicles.n_vehicles), categories.index(policy))
    lookup = np.array([categories.index(name) for name in drivers_of(config, policy)])
    return lookup[assignment(config, policy, seed, runs)]


def driver_categories(config: Config, policies: tuple[str, ...]) -> tuple[str, ...]:
    """The categories of the `driver` column: every driver of every policy compared, in order."""
    names = list(policies)
    if mixes(config):
        for policy in policies:
            names.extend(drivers_of(config, policy))
    return tuple(dict.fromkeys(names))


def pick(masks: tuple[np.ndarray, ...], values: list[np.ndarray]) -> np.ndarray:
    """values[j] where masks[j] (masks partition the (runs, vehicles) grid)."""
    out = np.array(values[0], copy=True)
    for mask, value in zip(masks[1:], values[1:], strict=True):
        np.copyto(out, value, where=mask)
    return out


@dataclass(frozen=True)
class Mixed:
    """The policy of a run whose vehicles have different drivers (module docstring).

    `name` is the policy under test (what the `policy` column says); `policies[j]` drives the
    vehicles of code j. `for_batch` binds the assignment of a batch's runs; `decide` needs it.
    """

    name: str
    config: Config
    drivers: tuple[str, ...]
    policies: tuple[Policy, ...]
    masks: tuple[np.ndarray, ...] | None = None  # bool (runs, vehicles) per driver, once bound

    @classmethod
    def of(cls, policy: str, config: Config) -> Mixed:
        names = drivers_of(config, policy)
        return cls(policy, config, names, tuple(build(name, config) for name in names))

    def for_batch(self, seed: int, runs: np.ndarray) -> Mixed:
        codes = assignment(self.config, self.name, seed, runs)
        return replace(self, masks=tuple(codes == j for j in range(len(self.drivers))))

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        if self.masks is None:
            raise RuntimeError("Mixed.decide: bind the batch first (for_batch(seed, runs))")
        decisions = [complete(p.decide(obs, draws), obs.shape) for p in self.policies]
        own = [d.lane_change is not None for d in decisions]
        lane_change = lane_change_own = None
        if any(own):
            lane_change = pick(self.masks, [d.lane_change if d.lane_change is not None
                                            else np.zeros(obs.shape, bool) for d in decisions])
            if not all(own):
                lane_change_own = pick(self.masks, [np.full(obs.shape, o) for o in own])
        diagnostics: dict[str, np.ndarray] = {}
        for driver, d in zip(self.drivers, decisions, strict=True):
            for key, value in d.diagnostics.items():
                diagnostics[f"{driver}:{key}" if key in diagnostics else key] = value
        return Decision(
            target_speed=pick(self.masks, [np.asarray(d.target_speed, float) for d in decisions]),
            kind=pick(self.masks, [d.kind for d in decisions]),
            a_causal=pick(self.masks, [d.a_causal for d in decisions]),
            p_imitation=pick(self.masks, [d.p_imitation for d in decisions]),
            lane_change=lane_change, lane_change_own=lane_change_own, diagnostics=diagnostics)


def make_policy(name: str, config: Config) -> Policy:
    """The policy that drives a run of `name` under `config`: the driver `name` alone
    (`registry.build`), or, when the `[drivers]` section mixes drivers, a `Mixed` of `name`
    and them (which `simulate.simulate_batch` binds to each batch)."""
    return Mixed.of(name, config) if mixes(config) else build(name, config)
