"""Driving policies behind one interface: `decide(observation, draws) -> Decision`.

`make_policy(name, config)` builds the policy of a run; `registry` says which names exist (the
built-ins, `package.module:Factory`, entry points of group `cegt.policies`); docs/policies.md
explains how to write one.
"""

from .base import DECISION_NAMES, Decision, DecisionKind, Observation, Policy
from .mixed import make_policy
from .registry import BUILTINS, DriverError, resolve

REGISTRY = BUILTINS  # the built-in drivers by name (the name older code imports)

__all__ = ["BUILTINS", "DECISION_NAMES", "REGISTRY", "Decision", "DecisionKind", "DriverError",
           "Observation", "Policy", "make_policy", "resolve"]
