"""cegt's drivers inside highway-env: vehicles whose speed decisions come from cegt's code.

    gym.make("highway-fast-v0",
             config={"other_vehicles_type": "cegt.integrations.highway_env.CEGTVehicle"})

`CEGTVehicle`, `EGTVehicle`, `NashVehicle` and `StackelbergVehicle` are highway-env IDMVehicles
whose longitudinal decision is cegt's driver of that name: once per simulation frame, the first of
them to act builds one cegt `Observation` of every vehicle on the road (what highway-env
observes: positions, speeds, lanes, the leader and follower in any lane a vehicle occupies) and
calls the driver's `decide` on the whole road at once; each vehicle of that driver then takes its
own target speed, as the acceleration clip((v_target - v) / dt, a_min, a_max) (eq. 2, with cegt's
dt and bounds). Lane changes (MOBIL), steering, motion and collisions stay highway-env's.

The reward history the drivers read (`previous_reward`, eq. 10-15: safety of the predicted gap,
efficiency against the road's mean speed, the cooperation draw, A_causal, and the collision
penalty of a crashed vehicle) and the causal module (C_bar, eq. 3-9) are kept per road in a
`Shadow`, restarted when the road's vehicles change. Draws are cegt's counter-based ones, keyed by
a seed drawn once from the road's np_random and the frame number.

Each vehicle counts its decisions (`cegt_decisions`) and keeps the last one's kind (`cegt_kind`),
and the shadow counts its batched calls, so a test can tell that the driver, not IDM, decided.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from .. import causal, rewards
from ..config import Config
from ..policies import registry
from ..policies.base import DecisionKind, Observation
from ..random import Draws, Purpose
from ..road import gather, neighbours
from ..state import run_style


@dataclass
class Shadow:
    """cegt's per-road memory of the drivers: reward history and causal moments."""

    config: Config
    seed: int
    vehicles: tuple = ()
    frame: int = 0
    calls: int = 0  # batched decide calls (one per frame and driver)
    reward: np.ndarray = field(default_factory=lambda: np.zeros((1, 0)))
    moments: causal.Moments | None = None
    c_bar: np.ndarray = field(default_factory=lambda: np.zeros(1))
    pending: dict = field(default_factory=dict)  # driver -> {vehicle id: target speed}
    consumed: dict = field(default_factory=dict)  # driver -> ids that took this frame's target
    policies: dict = field(default_factory=dict)


def _shadow(road, config: Config) -> Shadow:
    shadow = getattr(road, "_cegt_shadow", None)
    if shadow is None:
        shadow = Shadow(config=config, seed=int(road.np_random.integers(0, 2**62)))
        road._cegt_shadow = shadow
    return shadow


def _observe(road, shadow: Shadow) -> tuple[Observation, Draws, np.ndarray]:
    """The road's vehicles as cegt sees them, (1, N) arrays, and this frame's draws."""
    config = shadow.config
    vehicles = tuple(road.vehicles)
    if vehicles != shadow.vehicles:  # a vehicle came or went: restart the history
        shadow.vehicles = vehicles
        shadow.reward = np.zeros((1, len(vehicles)))
        shadow.moments = causal.Moments.zeros((1, len(vehicles)))
        shadow.c_bar = np.zeros(1)
    n = len(vehicles)
    x = np.array([[v.position[0] for v in vehicles]])
    y = np.array([[v.position[1] for v in vehicles]])
    speed = np.array([[v.speed for v in vehicles]])
    # The acceleration each vehicle applied at its last frame (highway-env's action dict).
    accel = np.array([[float(getattr(v, "action", {}).get("acceleration", 0.0)) for v in vehicles]])
    lane = np.array([[v.lane_index[2] for v in vehicles]], dtype=np.int64)
    target = np.array([[getattr(v, "target_lane_index", v.lane_index)[2] for v in vehicles]],
                      dtype=np.int64)
    length = float(np.mean([v.LENGTH for v in vehicles]))
    nb = neighbours(x, lane, target, length, None)
    second = gather(nb.leader, nb.leader, -1)  # the leader's leader, -1 for none
    draws = Draws(shadow.seed, np.zeros(1, np.int64), n, shadow.frame + 1)
    r = config.rewards
    coop = rewards.cooperation(n, r.gamma, r.lam, np.zeros((1, 1)), np.zeros((1, 1)),
                               draws.uniform(Purpose.COOPERATION))
    style = run_style(config, shadow.seed, np.zeros(1, np.int64))
    obs = Observation(x=x, v=speed, y=y, lane=lane, target_lane=target, desired_lane=target,
                      leader=nb.leader, follower=nb.follower, gap=nb.gap,
                      gap_behind=nb.gap_behind,
                      v_leader=np.where(nb.leader >= 0, gather(speed, nb.leader), 0.0),
                      previous_reward=shadow.reward, c_bar=shadow.c_bar, cooperation=coop,
                      style=style,
                      a_leader=np.where(nb.leader >= 0, gather(accel, nb.leader), 0.0),
                      gap_of_leader=gather(nb.gap, nb.leader, np.inf),
                      v_leader_of_leader=np.where(second >= 0, gather(speed, second), 0.0))
    return obs, draws, np.array([[bool(v.crashed) for v in vehicles]])


def _decide(road, driver: str, config: Config) -> dict[int, tuple[float, int]]:
    """One batched decision of `driver` for the whole road: vehicle id -> (target, kind)."""
    shadow = _shadow(road, config)
    if driver not in shadow.policies:
        shadow.policies[driver] = registry.build(driver, config)
    obs, draws, crashed = _observe(road, shadow)
    decision = shadow.policies[driver].decide(obs, draws)
    shadow.calls += 1
    # The step reward of this decision (eq. 10-15), the history the drivers read next frame.
    r = config.rewards
    target = np.asarray(decision.target_speed, float)
    v_leader = np.where(obs.leader >= 0, gather(target, obs.leader), 0.0)
    gap = rewards.predicted_gap(obs.gap, v_leader, target, r.safety_horizon)
    reward = (rewards.safety(gap, r.safety_base)
              + rewards.efficiency(target, target.mean(axis=1, keepdims=True), r.efficiency_base)
              + obs.cooperation + np.asarray(decision.a_causal, float)
              + r.collision_penalty * crashed)
    shadow.moments = causal.update(shadow.moments, obs.x, reward, shadow.frame)
    shadow.c_bar = causal.influence(shadow.moments, config.causal.w_c).mean(axis=1)
    shadow.reward = reward
    shadow.frame += 1
    kind = np.broadcast_to(np.asarray(decision.kind), target.shape)
    return {id(v): (float(target[0, k]), int(kind[0, k]))
            for k, v in enumerate(shadow.vehicles)}


class CEGTVehicle(IDMVehicle):
    """An IDMVehicle whose speed decision is cegt's driver DRIVER (module docstring)."""

    DRIVER = "cegt"
    CONFIG = Config()

    def act(self, action=None):
        super().act(action)  # MOBIL lane changes and steering (and IDM's acceleration) ...
        if self.crashed:
            return
        target, kind = self._cegt_target()
        dyn = self.CONFIG.dynamics
        acceleration = np.clip((target - self.speed) / dyn.dt, dyn.a_min, dyn.a_max)
        self.action["acceleration"] = float(np.clip(acceleration, -self.ACC_MAX, self.ACC_MAX))
        self.cegt_decisions = getattr(self, "cegt_decisions", 0) + 1  # ... replaced by cegt's
        self.cegt_kind = DecisionKind(kind).name.lower()

    def _cegt_target(self) -> tuple[float, int]:
        """This frame's target speed: from the road's batch, decided anew when this vehicle has
        already taken the last batch's (a new frame) or is not in it (a new vehicle)."""
        shadow = _shadow(self.road, self.CONFIG)
        pending = shadow.pending.get(self.DRIVER)
        consumed = shadow.consumed.setdefault(self.DRIVER, set())
        if pending is None or id(self) in consumed or id(self) not in pending:
            pending = shadow.pending[self.DRIVER] = _decide(self.road, self.DRIVER, self.CONFIG)
            consumed.clear()
        consumed.add(id(self))
        return pending[id(self)]


class EGTVehicle(CEGTVehicle):
    DRIVER = "egt"


class NashVehicle(CEGTVehicle):
    DRIVER = "nash"


class StackelbergVehicle(CEGTVehicle):
    DRIVER = "stackelberg"
