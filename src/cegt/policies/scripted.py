"""The `scripted` driver: a speed profile from the configuration (`[scripted]`, docs/stress.md).

Not a driver of the paper: the dynamic scenes of `cegt stress` use it for the vehicle that cuts
in, brakes hard, oscillates or stands at a lane's end, so that any scene mixes it with the drivers
under test (`drivers.assign = ["1=scripted"]`). Its decision is a pure function of (configuration,
observation, step): the time t = step * dt of the speed being set, and the observed speeds and
positions; nothing is carried between steps. Eq. 2 then applies the target within
`dynamics.a_min..a_max` like any driver's, so a brake at b m/s^2 needs a_min <= -b (the braking
presets set it; docs/stress.md).

Profiles (t the time of the speed being set, v the current speed, dt the step):
  constant   v_target = speed
  brake      speed before `start`; max(low_speed, v - deceleration dt) until the stop would be
             over (start + (speed - low_speed) / deceleration) and `hold` s after; then
             min(speed, v + resume dt)
  oscillate  speed before `start`, then max(0, speed + amplitude sin(2 pi (t - start) / period))
  cut_in     before `start`: steers to the place it must hold at `start` (bumper gap
             time_gap * v_ref ahead of AV `reference`, at v_ref + relative_speed): with e =
             x_goal - x, v_ref + relative_speed + sign(e) min(|e| / approach, sqrt(2 c |e|)),
             c = min(a_max, -a_min) / 2, so that the approach never asks for more than half the
             bounds of eq. 2 and does not overshoot; from `start` on it holds its speed and
             changes toward its desired lane (vehicles.lane_changers / target_lanes)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..random import Draws
from .base import Decision, DecisionKind, Observation

PROFILES = ("constant", "brake", "oscillate", "cut_in")  # config.Scripted.profile, coded in fused


def profile_time(step, dt: float, runs: int) -> np.ndarray:
    """(runs, 1) time in s of the speed being set at `step` (one step, or one per run)."""
    return (np.asarray(step, dtype=np.float64) * dt).reshape(-1, 1) * np.ones((runs, 1))


def resume_at(s) -> float:
    """brake: the time in s the resumption starts (the stop over, then `hold` s)."""
    return s.start + max(s.speed - s.low_speed, 0.0) / s.deceleration + s.hold


def oscillation(s, t: np.ndarray) -> np.ndarray:
    """oscillate: the target speed at times t (the compiled driver takes it from here too: the
    same sin bits as numpy's, fused.script)."""
    wave = s.speed + s.amplitude * np.sin(2.0 * np.pi * (t - s.start) / s.period)
    return np.where(t < s.start, s.speed, np.maximum(0.0, wave))


def reach(config: Config) -> float:
    """cut_in: the m/s^2 of margin the approach may ask for (half the bounds of eq. 2)."""
    return 0.5 * min(config.dynamics.a_max, -config.dynamics.a_min)


def target_speed(config: Config, obs: Observation, t: np.ndarray) -> np.ndarray:
    """The profile's target speed of every vehicle (module docstring), (runs, vehicles) m/s."""
    s, dt = config.scripted, config.dynamics.dt
    v = obs.v
    before = t < s.start
    if s.profile == "constant":
        return np.full(obs.shape, s.speed)
    if s.profile == "brake":
        braking = np.maximum(s.low_speed, v - s.deceleration * dt)
        resuming = np.minimum(s.speed, v + s.resume * dt)
        return np.where(before, s.speed, np.where(t < resume_at(s), braking, resuming))
    if s.profile == "oscillate":
        return oscillation(s, t)
    # cut_in
    ref = s.reference - 1
    x_ref, v_ref = obs.x[:, ref:ref + 1], obs.v[:, ref:ref + 1]
    speed = v_ref + s.relative_speed
    x_goal = (x_ref + config.vehicles.length + s.time_gap * v_ref
              - s.relative_speed * np.maximum(s.start - t, 0.0))
    error = x_goal - obs.x
    closing = np.minimum(np.abs(error) / s.approach, np.sqrt(2.0 * reach(config) * np.abs(error)))
    steer = speed + np.sign(error) * closing
    return np.where(before, np.maximum(steer, 0.0), v)


@dataclass(frozen=True)
class Scripted:
    config: Config
    name: str = "scripted"

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        t = profile_time(draws.step, self.config.dynamics.dt, obs.shape[0])
        target = np.broadcast_to(target_speed(self.config, obs, t), obs.shape).astype(np.float64)
        if self.config.scripted.profile == "cut_in":
            change = np.broadcast_to(t >= self.config.scripted.start, obs.shape)
        else:
            change = np.zeros(obs.shape, dtype=bool)  # a scripted vehicle keeps its lane
        return Decision(target_speed=target,
                        kind=np.full(obs.shape, DecisionKind.EXTERNAL, dtype=np.int8),
                        a_causal=np.zeros(obs.shape), p_imitation=np.full(obs.shape, np.nan),
                        lane_change=np.array(change))
