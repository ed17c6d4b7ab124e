"""Which driver a name means, and how one is built (`build`; `make_policy` adds the mix).

A driver is a factory `Factory(config) -> Policy` (docs/policies.md). A name is one of
  - a built-in: the explicit table BUILTINS (cegt, egt, nash, stackelberg, idm, and the
    extensions scripted and human of docs/stress.md);
  - `package.module:Factory`: the module is imported with importlib, Factory read from it (dots
    after the colon reach an attribute of an attribute);
  - an entry point of group `cegt.policies` that an installed package declares in its
    pyproject.toml (`[project.entry-points."cegt.policies"]`).
A name that is none of these, or whose code cannot be imported, lacks the attribute or is not
callable, is one `DriverError` (a ConfigError) naming the driver and what is allowed. Drivers from
outside are wrapped in `External`, which checks every decision they return (`checked`).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, replace
from types import MappingProxyType
from typing import Callable, Mapping

import numpy as np

from ..config import ENTRY_POINT_GROUP, POLICY_NAMES, Config, ConfigError, driver_problem, mixes, parse_assign
from ..random import Draws
from .base import Decision, DecisionKind, Observation, Policy, complete
from .cegt import CEGT
from .egt import EGT
from .human import Human
from .idm import IDMMobil
from .nash import Nash
from .scripted import Scripted
from .stackelberg import Stackelberg

Factory = Callable[[Config], Policy]

BUILTINS: Mapping[str, Factory] = MappingProxyType({
    "cegt": CEGT, "egt": EGT, "nash": Nash, "stackelberg": Stackelberg, "idm": IDMMobil,
    "scripted": Scripted, "human": Human})
assert tuple(BUILTINS) == POLICY_NAMES


class DriverError(ConfigError):
    """A driver cannot be loaded or built, or returned a bad decision; the message names it."""


def _one_line(err: BaseException) -> str:
    return " ".join(f"{err.__class__.__name__}: {err}".split())


def _from_code(name: str) -> Factory:
    """`package.module:Factory` -> the attribute, imported now."""
    module_name, _, attribute = name.partition(":")
    try:
        target = importlib.import_module(module_name)
    except Exception as err:  # an ImportError, or whatever the module raises on import
        raise DriverError(f"driver {name!r}: cannot import {module_name} ({_one_line(err)})") \
            from None
    for part in attribute.split("."):
        if not hasattr(target, part):
            raise DriverError(f"driver {name!r}: {module_name} has no attribute {attribute!r}")
        target = getattr(target, part)
    return target


def _from_entry_point(name: str) -> Factory:
    from importlib.metadata import entry_points

    found = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
    if not found:
        raise DriverError(f"driver {name!r}: {driver_problem(name) or 'not installed'}")
    try:
        return found[0].load()
    except Exception as err:
        raise DriverError(f"driver {name!r}: entry point {found[0].value!r} of group "
                          f"{ENTRY_POINT_GROUP} cannot be loaded ({_one_line(err)})") from None


def resolve(name: str, what: str = "driver") -> Factory:
    """The factory `name` means (module docstring), or DriverError naming it (as `what`, e.g.
    "policy" for a `--policy` name, when the name itself is unknown)."""
    if not isinstance(name, str):
        raise DriverError(f"{what} {name!r}: must be a name (a string)")
    if name in BUILTINS:
        return BUILTINS[name]
    problem = driver_problem(name)
    if problem is not None:
        raise DriverError(f"{what} {name!r}: {problem}")
    factory = _from_code(name) if ":" in name else _from_entry_point(name)
    if not callable(factory):
        raise DriverError(f"driver {name!r}: is a {type(factory).__name__}, not callable; must be "
                          "a factory Factory(config) -> policy (a class or a function)")
    return factory


def build(name: str, config: Config) -> Policy:
    """One driver for every vehicle: the built-in as it is, an outside one wrapped in External."""
    factory = resolve(name)
    if name in BUILTINS:
        return factory(config)
    try:
        policy = factory(config)
    except Exception as err:
        raise DriverError(f"driver {name!r}: Factory(config) raised {_one_line(err)}") from None
    if not callable(getattr(policy, "decide", None)):
        raise DriverError(f"driver {name!r}: Factory(config) returned a "
                          f"{type(policy).__name__}, which has no decide(observation, draws)")
    return External(name, policy)


def check(config: Config) -> None:
    """Load every driver the configuration names (run.policies, drivers.assign, background), so a
    broken one is reported before anything runs or is written."""
    for name in config.run.policies:
        resolve(name)
    for _, _, name in parse_assign(config.drivers.assign, config.vehicles.n_vehicles):
        resolve(name)
    if mixes(config) and config.drivers.background:
        resolve(config.drivers.background)


# ---------------------------------------------------------------- drivers from outside


@dataclass(frozen=True)
class External:
    """A driver from outside the package: its decide, with every decision checked (`checked`)
    and its defaults filled in, and an exception turned into one DriverError naming it."""

    name: str
    inner: Policy

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        try:
            decision = self.inner.decide(obs, draws)
        except Exception as err:
            raise DriverError(f"driver {self.name!r}: decide raised {_one_line(err)}") from None
        return checked(decision, obs.shape, self.name)


def checked(decision: Decision, shape: tuple[int, int], driver: str) -> Decision:
    """The decision with every field an array shaped (runs, vehicles) (diagnostics (runs,)), or
    DriverError: not a Decision, a target speed of another shape or not finite, a kind that is no
    DecisionKind, or a field that does not broadcast."""
    def fail(what: str):
        raise DriverError(f"driver {driver!r}: decide returned {what}")

    if not isinstance(decision, Decision):
        fail(f"a {type(decision).__name__}, not a cegt.policies.Decision")
    target = np.asarray(decision.target_speed)
    if target.shape != shape:
        fail(f"target_speed of shape {target.shape}; must be (runs, vehicles) = {shape}")
    if target.dtype.kind not in "iuf":  # signed, unsigned integers or floats
        fail(f"target_speed of dtype {target.dtype}; must be numbers (m/s)")
    if not np.isfinite(target).all():
        fail("a target_speed that is not finite (NaN or inf) for some vehicle")
    try:
        full = complete(replace(decision, target_speed=target.astype(np.float64, copy=False)),
                        shape)
        lane_change = None if full.lane_change is None else np.broadcast_to(
            np.asarray(full.lane_change, dtype=bool), shape)
        diagnostics = {str(k): np.broadcast_to(np.asarray(v, dtype=np.float64), shape[:1])
                       for k, v in full.diagnostics.items()}
    except (ValueError, TypeError, OverflowError) as err:
        fail(f"a field that is not (runs, vehicles) = {shape} ({_one_line(err)})")
    if not np.isin(full.kind, list(DecisionKind)).all():
        fail(f"a kind that is not a DecisionKind (0..{len(DecisionKind) - 1})")
    if not np.isfinite(full.a_causal).all():
        fail("an a_causal that is not finite")
    return replace(full, lane_change=lane_change, diagnostics=diagnostics)
