"""The policy interface: every driver sees one Observation and returns one Decision.

A policy only decides; the simulator applies kinematics, collisions and lane changes. All arrays are
shaped (runs, vehicles) unless stated. A policy is a frozen object built once from the configuration;
`decide` is pure given its inputs (randomness comes in through `draws`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import IntEnum
from typing import Protocol

import numpy as np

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
    """The world as a policy sees it at decision time: positions x(t+1), speeds v(t) (Algorithm 2).

    Arrays are shaped (runs, vehicles) unless marked (runs,); vehicle k of the arrays is AV k + 1.
    Positions are along the road (m, +x forward); on a ring road x is the unwrapped odometer.
    """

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
    # What a prediction of the leader needs (config.prediction, docs/model.md E1); simulate.observe
    # fills them, an observation built elsewhere may leave them None.
    a_leader: np.ndarray | None = None  # m/s^2, leader's acceleration in the last step, 0 for none
    gap_of_leader: np.ndarray | None = None  # m, leader's bumper gap to its own leader, inf: none
    v_leader_of_leader: np.ndarray | None = None  # m/s, its leader's speed, 0 for none

    @property
    def shape(self) -> tuple[int, int]:
        return self.x.shape

    @property
    def changing(self) -> np.ndarray:
        return self.target_lane != self.lane


@dataclass(frozen=True)
class Decision:
    """Target speeds, and optionally the policy's own lane-change requests and diagnostics.

    `Decision(target_speed=...)` is a whole decision: the other fields default to what a driver
    without them means (an EXTERNAL decision, A_causal 0, no P_imitation); the engine broadcasts
    a scalar to (runs, vehicles) (`complete`).
    """

    target_speed: np.ndarray  # m/s, (runs, vehicles): the speed eq. 2 steers toward
    kind: np.ndarray | int = DecisionKind.EXTERNAL  # DecisionKind per vehicle
    a_causal: np.ndarray | float = 0.0  # A_causal used, enters the reward (0: none)
    p_imitation: np.ndarray | float = np.nan  # P_imitation used (NaN where the policy has none)
    lane_change: np.ndarray | None = None  # bool: start a change toward desired_lane now
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)  # (runs,) per step
    # bool (runs, vehicles): the vehicles whose lane changes `lane_change` decides; the others
    # follow the gap-acceptance rule. None: all of them (or none, when lane_change is None).
    lane_change_own: np.ndarray | None = None


def complete(decision: Decision, shape: tuple[int, int]) -> Decision:
    """The decision with kind, a_causal and p_imitation as arrays shaped (runs, vehicles).

    A built-in's decision is returned as it is; a scalar (an outside driver's default) is
    broadcast. A field that does not broadcast to `shape` raises ValueError.
    """
    fields = {"kind": np.int8, "a_causal": np.float64, "p_imitation": np.float64}
    done = {name: getattr(decision, name) for name in fields}
    if all(isinstance(v, np.ndarray) and v.shape == shape for v in done.values()):
        return decision
    filled = {name: np.broadcast_to(np.asarray(value, dtype=fields[name]), shape)
              for name, value in done.items()}
    if decision.lane_change is not None:
        filled["lane_change"] = np.broadcast_to(np.asarray(decision.lane_change, dtype=bool),
                                                shape)
    return replace(decision, **filled)


class Policy(Protocol):
    """A driver: `decide` maps the observation of a batch to one decision per vehicle."""

    name: str

    def decide(self, obs: Observation, draws: Draws) -> Decision: ...


def register(name: str):
    """No-op kept for the built-in modules' decorators; the table is `registry.BUILTINS`."""
    def wrap(factory):
        return factory
    return wrap


def trial_offsets(trial_range: float, step: float) -> np.ndarray:
    """Offsets -range..+range in `step` increments (eq. 23), ordered by distance from 0.

    Ordering by |offset| (0, -0.1, +0.1, -0.2, ...) makes argmax's first maximum the trial closest
    to the current speed, which is the tie rule; at equal distance the slower trial wins.
    """
    k = int(round(trial_range / step))
    grid = np.arange(-k, k + 1) * step
    return grid[np.lexsort((grid, np.abs(np.arange(-k, k + 1))))]
