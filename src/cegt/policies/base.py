"""The policy interface: every driver sees one Observation and returns one Decision.

A policy only decides; the simulator applies kinematics, collisions and lane changes. All arrays are
shaped (runs, vehicles) unless stated. A policy is a frozen object built once from the configuration;
`decide` is pure given its inputs (randomness comes in through `draws`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Callable, Protocol

import numpy as np

from ..config import Config
from ..random import Draws


class DecisionKind(IntEnum):
    """What produced a vehicle's target speed at a step (the `decision` column)."""

    INITIAL = 0
    IMITATION = 1
    MUTATION = 2
    BEST_RESPONSE = 3
    LEADER = 4
    FOLLOWER = 5
    IDM = 6
    EXTERNAL = 7  # an outside driver chose the speed (SUMO's own car-following models)


DECISION_NAMES = tuple(k.name.lower() for k in DecisionKind)


@dataclass(frozen=True)
class Observation:
    """The world as a policy sees it at decision time: positions x(t+1), speeds v(t) (Algorithm 2)."""

    x: np.ndarray  # m, longitudinal centre after this step's position update (eq. 1)
    v: np.ndarray  # m/s, current speed, which the decision replaces
    y: np.ndarray  # m, lateral centre
    lane: np.ndarray  # int, lane the vehicle is in (origin lane during a change)
    target_lane: np.ndarray  # int, lane it is moving to (== lane when not changing)
    desired_lane: np.ndarray  # int, lane it intends to reach (== lane for non-changers)
    leader: np.ndarray  # int, nearest vehicle ahead in any lane it occupies, -1 for none
    follower: np.ndarray  # int, nearest vehicle behind, -1 for none
    gap: np.ndarray  # m, bumper gap to the leader, inf for none
    gap_behind: np.ndarray  # m, bumper gap to the follower, inf for none
    v_leader: np.ndarray  # m/s, leader's current speed, 0 for none
    previous_reward: np.ndarray  # last step reward of each vehicle (0 before the first step)
    c_bar: np.ndarray  # (runs,) mean causal influence C_bar(t-1)
    cooperation: np.ndarray  # this step's R_cooperation draw of each vehicle (eq. 13)
    style: np.ndarray  # (runs,) relative style error of the run (Stackelberg's prediction)
    influence: np.ndarray | None = None  # C_i(t-1) of each vehicle, when causal.adjustment = own

    @property
    def shape(self) -> tuple[int, int]:
        return self.x.shape

    @property
    def changing(self) -> np.ndarray:
        return self.target_lane != self.lane


@dataclass(frozen=True)
class Decision:
    """Target speeds, and optionally the policy's own lane-change requests and diagnostics."""

    target_speed: np.ndarray
    kind: np.ndarray  # DecisionKind per vehicle
    a_causal: np.ndarray  # A_causal used (0 where the policy has none)
    p_imitation: np.ndarray  # P_imitation used (NaN where the policy has none)
    lane_change: np.ndarray | None = None  # bool: start a change toward desired_lane now
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)  # (runs,) per step


class Policy(Protocol):
    name: str

    def decide(self, obs: Observation, draws: Draws) -> Decision: ...


REGISTRY: dict[str, Callable[[Config], Policy]] = {}


def register(name: str):
    """Class decorator adding a policy factory (taking the Config) under `name`."""
    def wrap(factory):
        REGISTRY[name] = factory
        return factory
    return wrap


def make_policy(name: str, config: Config) -> Policy:
    from . import available  # noqa: F401  (imports every policy module, filling REGISTRY)

    if name not in REGISTRY:
        from ..config import ConfigError

        raise ConfigError(f"policy {name!r}: unknown; allowed: {', '.join(REGISTRY)}")
    return REGISTRY[name](config)


def trial_offsets(trial_range: float, step: float) -> np.ndarray:
    """Offsets -range..+range in `step` increments (eq. 23), ordered by distance from 0.

    Ordering by |offset| (0, -0.1, +0.1, -0.2, ...) makes argmax's first maximum the trial closest
    to the current speed, which is the tie rule; at equal distance the slower trial wins.
    """
    k = int(round(trial_range / step))
    grid = np.arange(-k, k + 1) * step
    return grid[np.lexsort((grid, np.abs(np.arange(-k, k + 1))))]
