"""A driver of your own: a cautious constant-time-headway follower (docs/policies.md).

Run it for every vehicle, or for some beside the built-ins, with the repository root on the path:

    PYTHONPATH=. cegt simulate --policy examples.slow_follower:SlowFollower --out out
    PYTHONPATH=. cegt simulate --set 'drivers.assign=["3-4=examples.slow_follower:SlowFollower"]' \
        --out out

The control law is the constant-time-headway rule of adaptive cruise control (Rajamani,
"Vehicle Dynamics and Control", 2012, ch. 6): with the leader's gap s, the desired gap
s_d = s0 + T v and the approach rate v_l - v,

    a = k_gap (s - s_d) + k_speed (v_l - v),  capped at k_free (v_free - v) toward the free speed,

and the target speed is v + a dt (the engine applies the acceleration bounds). Everything is one
numpy expression over (runs, vehicles): one call per step for the whole batch, no loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cegt.config import Config
from cegt.policies import Decision, Observation
from cegt.random import Draws


@dataclass(frozen=True)
class SlowFollower:
    """Keeps T = 2 s of headway and cruises at 80 % of the top speed."""

    config: Config
    name: str = "slow_follower"
    time_headway: float = 2.0  # s, T
    standstill_gap: float = 4.0  # m, s0
    k_gap: float = 0.2  # 1/s^2, gain on the gap error
    k_speed: float = 0.6  # 1/s, gain on the speed difference to the leader
    k_free: float = 0.5  # 1/s, gain toward the free speed
    free_share: float = 0.8  # free speed as a share of dynamics.v_max

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        v_free = self.free_share * self.config.dynamics.v_max
        free = self.k_free * (v_free - obs.v)
        led = np.isfinite(obs.gap)
        desired = self.standstill_gap + self.time_headway * obs.v
        follow = self.k_gap * (np.where(led, obs.gap, 0.0) - desired) + self.k_speed * (
            obs.v_leader - obs.v)
        a = np.where(led, np.minimum(free, follow), free)
        return Decision(target_speed=obs.v + a * self.config.dynamics.dt)
