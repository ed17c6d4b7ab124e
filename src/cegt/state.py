"""The simulation state: one frozen dataclass of arrays shaped (runs, vehicles), and the initial state.

The initial state of run r depends only on (configuration, seed, r), never on the policy, so every
policy faces the same starts (paired comparisons).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .causal import Moments
from .config import Config
from .random import Draws, Purpose


@dataclass(frozen=True)
class State:
    step: int
    x: np.ndarray  # m, longitudinal centre
    v: np.ndarray  # m/s
    a: np.ndarray  # m/s^2, acceleration applied in the last step
    lane: np.ndarray  # int, current (origin) lane
    target_lane: np.ndarray  # int, lane being moved to; == lane when not changing
    desired_lane: np.ndarray  # int, lane the vehicle intends to reach
    lc_elapsed: np.ndarray  # s since the lane change started; NaN when not changing
    lane_changes: np.ndarray  # int, lane changes started so far
    reward: np.ndarray  # last step reward r_s,i
    cum_reward: np.ndarray
    leader: np.ndarray  # int, leader at the last observation (-1 none)
    moments: Moments  # running co-moments of (position, reward)
    c_bar: np.ndarray  # (runs,) mean causal influence of the last step
    c_low: np.ndarray  # (runs,) least colliding pairs at any step so far
    c_high: np.ndarray  # (runs,) most colliding pairs at any step so far
    contact_keys: np.ndarray  # sorted keys of the pairs in contact at the last step
    total_reward_sum: np.ndarray  # (runs,) sum over past steps of R_total (for E_causal)

    @property
    def shape(self) -> tuple[int, int]:
        return self.x.shape

    @property
    def changing(self) -> np.ndarray:
        return self.target_lane != self.lane


def _placement(config: Config, seed: int, runs: np.ndarray):
    """Initial lanes, positions and speeds of every vehicle, AV 1 front-most."""
    veh, road = config.vehicles, config.road
    b, n = len(runs), veh.n_vehicles
    draws = Draws(seed, runs, n, 0)  # at step 0: the compiled grids where they serve
    speed = veh.speed_low + (veh.speed_high - veh.speed_low) * draws.uniform(Purpose.INIT_SPEED)
    gap = veh.gap_low + (veh.gap_high - veh.gap_low) * draws.uniform(Purpose.INIT_GAP)
    if veh.placement == "density" and road.periodic:
        lanes = np.broadcast_to(np.arange(n) % road.n_lanes, (b, n))
        gap = _close_ring(gap, lanes, road.n_lanes, road.length, veh.length)
    elif veh.placement == "density":
        # Gaps as the paper draws them, rescaled so that the mean spacing is 1000 / density.
        mean_gap = 1000.0 / veh.density - veh.length
        mid = 0.5 * (veh.gap_low + veh.gap_high)
        scale = mean_gap / mid if mid > 0 else np.nan
        if mid > 0 and np.isfinite(scale):
            gap = gap * scale
        elif mid > 0:  # a range so narrow (subnormal) that the scale overflows
            gap = gap / mid * mean_gap
        else:
            gap = np.full_like(gap, mean_gap)
        lanes = np.broadcast_to(np.arange(n) % road.n_lanes, (b, n))
    elif veh.initial_lanes:
        lanes = np.broadcast_to(np.asarray(veh.initial_lanes), (b, n))
    else:
        lanes = np.zeros((b, n), dtype=np.int64)
    # Within each lane the vehicle with the lower index is ahead; the rearmost of a lane is at
    # x = 0 and each vehicle's gap is to the vehicle ahead of it: x_i = sum_{k behind i} (L + gap_k).
    step = veh.length + gap
    order = np.lexsort((-np.arange(n)[None, :].repeat(b, 0), lanes), axis=-1)  # lane, back to front
    s_lane = np.take_along_axis(lanes, order, 1)
    s_step = np.take_along_axis(step, order, 1)
    csum = np.cumsum(s_step, axis=1) - s_step  # spacing of the vehicles behind, within the batch
    start = np.concatenate([np.ones((b, 1), bool), s_lane[:, 1:] != s_lane[:, :-1]], axis=1)
    base = np.maximum.accumulate(np.where(start, csum, -np.inf), axis=1)
    x = np.empty((b, n))
    np.put_along_axis(x, order, csum - base, axis=1)
    lanes = np.array(lanes, dtype=np.int64)
    if veh.placement == "density":
        # AV 1 is the front-most: renumber each run by position.
        rank = np.argsort(-x, axis=1, kind="stable")
        x = np.take_along_axis(x, rank, 1)
        lanes = np.take_along_axis(lanes, rank, 1)
        speed = np.take_along_axis(speed, rank, 1)
    speed = np.clip(speed, config.dynamics.v_min, config.dynamics.v_max)
    return lanes, x, speed


def _close_ring(gap: np.ndarray, lanes: np.ndarray, n_lanes: int, ring: float,
                vehicle_length: float) -> np.ndarray:
    """The drawn gaps of each lane of each run scaled so that the lane closes on the ring.

    A lane of c vehicles has c gaps on a ring (the front-most vehicle's is the one across the
    seam to the rear-most), and c (length + gap) must add up to the circumference, so the mean gap
    is exactly ring / c - length = 1000 / density - length (config.ring_length).
    """
    member = lanes[..., None] == np.arange(n_lanes)  # (runs, vehicles, lanes)
    count = member.sum(axis=1)
    total = np.where(member, gap[..., None], 0.0).sum(axis=1)
    room = ring - count * vehicle_length  # m of gaps each lane must hold
    scale = np.where(total > 0, room / np.where(total > 0, total, 1.0), 0.0)
    even = room / np.maximum(count, 1)  # every drawn gap 0 (gap_high = 0): equal gaps
    pick = np.take_along_axis
    return np.where(pick(total, lanes, 1) > 0, gap * pick(scale, lanes, 1), pick(even, lanes, 1))


def initial_state(config: Config, seed: int, runs: np.ndarray) -> State:
    """The state at step 0 of the given global run indices."""
    runs = np.asarray(runs, dtype=np.int64)
    lanes, x, v = _placement(config, seed, runs)
    b, n = x.shape
    desired = lanes.copy()
    scene = config.scene
    if scene.placed:
        x = x.copy()
        x[:, scene.placed - 1] = x[:, scene.beside - 1] + scene.offset
    if scene.closed_lane >= 0:
        lanes, x, v, desired = _close_lane(config, lanes, x, v, desired)
    for av, target in zip(config.vehicles.lane_changers, config.vehicles.target_lanes, strict=True):
        desired[:, av - 1] = target
    zeros = np.zeros((b, n))
    return State(
        step=0, x=x, v=v, a=zeros, lane=lanes, target_lane=lanes.copy(), desired_lane=desired,
        lc_elapsed=np.full((b, n), np.nan), lane_changes=np.zeros((b, n), dtype=np.int64),
        reward=zeros, cum_reward=zeros, leader=np.full((b, n), -1, dtype=np.int64),
        # A window longer than the run is the whole history: never allocate more ring slots
        # than there are steps (+1, so that the ring never wraps and nothing changes).
        moments=Moments.zeros((b, n), min(config.causal.window, config.n_steps + 1)),
        c_bar=np.zeros(b),
        c_low=np.zeros(b), c_high=np.zeros(b), contact_keys=np.zeros(0, dtype=np.int64),
        total_reward_sum=np.zeros(b))


def _close_lane(config: Config, lanes, x, v, desired):
    """A lane that ends (`[scene]`): its vehicles intend the adjacent lane (toward lane 1 from
    lane 0, else toward lane 0), and the obstacle AV stands in it `lane_end` m ahead of the
    front-most vehicle at t = 0."""
    scene = config.scene
    into = scene.closed_lane + 1 if scene.closed_lane == 0 else scene.closed_lane - 1
    desired = np.where(lanes == scene.closed_lane, into, desired)
    if scene.obstacle:
        k = scene.obstacle - 1
        lanes, x, v = lanes.copy(), x.copy(), v.copy()
        end = x.max(axis=1) + scene.lane_end
        lanes[:, k], x[:, k], v[:, k], desired[:, k] = scene.closed_lane, end, 0.0, \
            scene.closed_lane
    return lanes, x, v, desired


def run_style(config: Config, seed: int, runs: np.ndarray) -> np.ndarray:
    """(runs,) relative error of the follower style Stackelberg's leaders predict, one draw per
    run at step 0: sd `stackelberg.style_error` (docs/baselines.md)."""
    style = Draws(seed, runs, 1, 0).normal(Purpose.STYLE_ERROR)[:, 0]  # vehicle 0's draw
    return config.stackelberg.style_error * style
