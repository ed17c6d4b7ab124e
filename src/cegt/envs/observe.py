"""Observations, actions and rewards of the environments, batched over rows (envs).

Each follows highway-env's definition of the same name (envs/common/observation.py, action.py and
highway_env.py's _rewards there), computed with numpy over (envs, vehicles) at once. Coordinates
are cegt's: x along the road, y = lane * lane_width with lane 0 the rightmost, so y grows to the
left (highway-env's grows to the right); "left" and "right" mean the driver's left and right.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from .options import PERCEPTION_DISTANCE, EnvError, Options
from .world import Frames, World

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
META_ACTIONS = {"all": ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER"),
                "longitudinal": ("SLOWER", "IDLE", "FASTER"),
                "lateral": ("LANE_LEFT", "IDLE", "LANE_RIGHT")}
_META_CODE = {"LANE_LEFT": LANE_LEFT, "IDLE": IDLE, "LANE_RIGHT": LANE_RIGHT,
              "FASTER": FASTER, "SLOWER": SLOWER}


def lmap(v, x: tuple[float, float], y: tuple[float, float]):
    """Linear map of v from [x0, x1] to [y0, y1] (highway-env's utils.lmap)."""
    return y[0] + (v - x[0]) * (y[1] - y[0]) / (x[1] - x[0])


# ---------------------------------------------------------------- observations


def observation_space(options: Options) -> spaces.Box:
    obs = options.observation
    if obs["type"] == "Kinematics":
        return spaces.Box(-np.inf, np.inf, (obs["vehicles_count"], len(obs["features"])),
                          np.float32)
    return spaces.Box(0.0, 1.0, (3, 3, ttc_bins(options)), np.float32)


def ttc_bins(options: Options) -> int:
    return max(1, int(options.observation["horizon"] * options.policy_frequency))


def _clip(a: np.ndarray) -> np.ndarray:
    """np.clip(a, -1, 1): the max, then the min, as numpy's clip."""
    return np.minimum(np.maximum(a, -1.0), 1.0)


def _dx(world: World, x: np.ndarray) -> np.ndarray:
    """(rows, agents, vehicles): longitudinal distance (m) from each agent to every vehicle,
    signed; along the ring on one."""
    d = x[:, None, :] - x[:, world.egos, None]
    if world.config.road.periodic:
        period = world.config.road.length
        d = np.mod(d + 0.5 * period, period) - 0.5 * period
    return d


def _others(full: np.ndarray, order: np.ndarray) -> np.ndarray:
    """full (rows, vehicles) at the vehicles `order` (rows, agents, m) lists."""
    return np.take_along_axis(np.broadcast_to(full[:, None, :], order.shape[:2] + full.shape[1:]),
                              order, 2)


def kinematics(world: World) -> np.ndarray:
    """(rows, agents, vehicles_count, features): each agent's row, then the nearest others.

    As highway-env's KinematicObservation: others within PERCEPTION_DISTANCE (m, Euclidean) and,
    unless see_behind, not more than two vehicle lengths behind, nearest (|dx|) first; relative
    to the observer unless absolute (its own row is always absolute); each feature mapped from
    its range to [-1, 1] (normalize) and clipped (clip); missing rows are zeros.
    """
    obs, s, egos = world.options.observation, world.state, world.egos
    b, n = s.shape
    k = len(egos)
    y, vy = world.lateral()
    dx = _dx(world, s.x)
    dy = y[:, None, :] - y[:, egos, None]
    seen = np.hypot(dx, dy) < PERCEPTION_DISTANCE
    if not obs["see_behind"]:
        seen &= dx > -2.0 * world.config.vehicles.length
    seen[:, np.arange(k), egos] = False
    key = np.where(seen, np.abs(dx), np.inf)
    count = obs["vehicles_count"] - 1
    order = np.argsort(key, axis=2, kind="stable")[:, :, :count]
    present = np.take_along_axis(key, order, 2) < np.inf
    x_road = s.x if not world.config.road.periodic else np.mod(s.x, world.config.road.length)
    values = {"x": x_road, "y": y, "vx": s.v, "vy": vy}
    rows = np.zeros((b, k, obs["vehicles_count"], len(obs["features"])))
    for j, name in enumerate(obs["features"]):  # (a loop over features, not vehicles)
        if name == "presence":
            own, others = np.ones((b, k)), present.astype(float)
        elif name in values:
            full = values[name]
            own = full[:, egos]
            others = _others(full, order)
            if not obs["absolute"]:
                others = (others - own[..., None]) if name != "x" \
                    else np.take_along_axis(dx, order, 2)
        else:  # heading and its cosine and sine, from the velocity (v, vy)
            heading = np.arctan2(vy, s.v)
            fn = {"heading": lambda h: h, "cos_h": np.cos, "sin_h": np.sin}[name]
            own, others = fn(heading[:, egos]), fn(_others(heading, order))
        if obs["normalize"] and name in obs["features_range"]:
            lo_hi = obs["features_range"][name]
            own, others = lmap(own, lo_hi, (-1.0, 1.0)), lmap(others, lo_hi, (-1.0, 1.0))
            if obs["clip"]:  # np.clip's arithmetic, without its per-call overhead
                own, others = _clip(own), _clip(others)
        rows[:, :, 0, j] = own
        rows[:, :, 1:1 + order.shape[2], j] = np.where(present, others, 0.0)
    return rows.astype(np.float32)


def candidate_speeds(world: World, speed_index: np.ndarray) -> np.ndarray:
    """(rows, agents, 3) speeds of the TTC grid's speed axis: target speeds at index -1, 0, +1."""
    speeds = _target_speeds(world.options)
    idx = np.clip(speed_index[..., None] + np.array([-1, 0, 1]), 0, len(speeds) - 1)
    return speeds[idx]


def _target_speeds(options: Options) -> np.ndarray:
    return np.asarray(options.action.get("target_speeds", [20.0, 25.0, 30.0]), float)


def time_to_collision(world: World, speed_index: np.ndarray) -> np.ndarray:
    """(rows, agents, 3 speeds, 3 lanes, T): highway-env's TimeToCollisionObservation.

    For each ego speed (the target speeds one below, at and one above the agent's) and each lane
    (left of the agent, its own, right of it), cell t is 1 if at constant speeds the agent would
    reach a vehicle of that lane at t / policy_frequency s (0.5 for a half-length margin ahead or
    behind); lanes off the road are all 1. T = horizon * policy_frequency.
    """
    opts, s, egos = world.options, world.state, world.egos
    b, n = s.shape
    k = len(egos)
    bins, q = ttc_bins(opts), 1.0 / opts.policy_frequency
    n_lanes, length = world.config.road.n_lanes, world.config.vehicles.length
    y, _ = world.lateral()
    lane = np.clip(np.rint(y / world.config.road.lane_width).astype(np.int64), 0, n_lanes - 1)
    v_ego = candidate_speeds(world, speed_index)  # (b, k, 3)
    dx = _dx(world, s.x)  # (b, k, n)
    margin = np.array([0.0, -length, length])  # highway-env: 0 and +-(L/2 + L/2)
    cost = np.array([1.0, 0.5, 0.5])
    closing = v_ego[..., None] - s.v[:, None, None, :]  # (b, k, 3, n)
    safe = np.where(np.abs(closing) < 1e-6, 1e-6, closing)  # utils.not_zero
    ttc = (dx[:, :, None, :, None] + margin) / safe[..., None]  # (b, k, 3, n, 3)
    ok = (ttc >= 0) & (closing[..., None] != 0)
    ok[:, np.arange(k), :, egos] = False
    grid = np.zeros((b, k, 3, n_lanes + 2, bins))  # lanes padded by one each side
    rb, ra, rs, rv, rm = np.nonzero(ok)
    for time in (np.floor(ttc[ok] / q), np.ceil(ttc[ok] / q)):
        keep = (time >= 0) & (time < bins)
        np.maximum.at(grid, (rb[keep], ra[keep], rs[keep], lane[rb[keep], rv[keep]] + 1,
                             time[keep].astype(np.int64)), cost[rm[keep]])
    grid[:, :, :, 0] = 1.0
    grid[:, :, :, -1] = 1.0
    own = lane[:, egos] + 1  # padded index of the agent's lane; its left is lane + 1
    pick = own[..., None] + np.array([1, 0, -1])  # (b, k, 3)
    return np.take_along_axis(grid, pick[:, :, None, :, None], 3).astype(np.float32)


def observe(world: World, speed_index: np.ndarray) -> np.ndarray:
    """(rows, agents, ...) observations of every agent."""
    if world.options.observation["type"] == "Kinematics":
        return kinematics(world)
    return time_to_collision(world, speed_index)


# ---------------------------------------------------------------- actions


def meta_actions(options: Options) -> tuple[str, ...]:
    act = options.action
    key = "all" if act["longitudinal"] and act["lateral"] else \
        "longitudinal" if act["longitudinal"] else "lateral"
    return META_ACTIONS[key]


def action_space(options: Options) -> spaces.Space:
    act = options.action
    if act["type"] == "DiscreteMetaAction":
        return spaces.Discrete(len(meta_actions(options)))
    size = int(act["longitudinal"]) + int(act["lateral"])
    return spaces.Box(-1.0, 1.0, (size,), np.float32)


def check_actions(options: Options, actions, rows: int, batched: bool) -> np.ndarray:
    """The actions as an array, (rows,) ints or (rows, k) floats, or EnvError saying what the
    action space allows."""
    space = action_space(options)
    a = np.asarray(actions)
    what = "actions" if batched else "action"
    if isinstance(space, spaces.Discrete):
        shape = (rows,) if batched else ()
        if a.shape != shape or not (np.issubdtype(a.dtype, np.integer)
                                    or (a.dtype.kind == "f" and np.all(a == np.round(a)))):
            raise EnvError(f"{what} = {actions!r}: must be {'an array of ' if batched else 'an '}"
                           f"integer{'s' if batched else ''} of shape {shape} in 0..{space.n - 1} "
                           f"({', '.join(meta_actions(options))})")
        if np.any((a < 0) | (a >= space.n)):
            raise EnvError(f"{what} = {actions!r}: out of range; allowed 0..{space.n - 1} "
                           f"({', '.join(meta_actions(options))})")
        return np.broadcast_to(a.astype(np.int64), (rows,))
    shape = (rows, space.shape[0]) if batched else space.shape
    if a.shape != shape or a.dtype.kind not in "fiu":
        raise EnvError(f"{what} = {actions!r}: must be numbers of shape {shape} (ContinuousAction"
                       f" of {space.shape[0]} component{'s' * (space.shape[0] > 1)} in [-1, 1])")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0 + 1e-6):
        raise EnvError(f"{what} = {actions!r}: out of range; each component must be in [-1, 1]")
    return np.broadcast_to(a, (rows, space.shape[0]))


def decode(options: Options, actions: np.ndarray, speed_index: np.ndarray):
    """(target, relative, lane change -1/0/+1, new speed index, lane-change asked) of checked
    actions, (rows, agents) (continuous: (rows, agents, components)): a meta-action moves the
    target-speed index (FASTER, SLOWER) or asks for a lane change; a continuous action is an
    acceleration (from [-1, 1] to acceleration_range) and, past +-lane_change_threshold, a lane
    change (positive: right, as highway-env's steering)."""
    act = options.action
    if act["type"] == "DiscreteMetaAction":
        names = meta_actions(options)
        codes = np.array([_META_CODE[nm] for nm in names])[actions]
        speeds = act["target_speeds"]
        index = np.clip(speed_index + (codes == FASTER) - (codes == SLOWER), 0, len(speeds) - 1)
        change = (codes == LANE_LEFT).astype(np.int64) - (codes == LANE_RIGHT)
        return speeds[index], False, change, index, change != 0
    k = 0
    acceleration = np.zeros(actions.shape[:-1])
    if act["longitudinal"]:
        acceleration = lmap(actions[..., 0], (-1.0, 1.0), act["acceleration_range"])
        k = 1
    change = np.zeros(actions.shape[:-1], np.int64)
    if act["lateral"]:
        steer = actions[..., k]
        th = act["lane_change_threshold"]
        change = (steer < -th).astype(np.int64) - (steer > th)
    return acceleration, True, change, speed_index, change != 0


def initial_speed_index(options: Options, v: np.ndarray) -> np.ndarray:
    """The target-speed index nearest to speed v (highway-env's MDPVehicle.speed_to_index)."""
    speeds = _target_speeds(options)
    return np.argmin(np.abs(v[..., None] - speeds), axis=-1)


# ---------------------------------------------------------------- rewards


def reward(world: World, frames: Frames, lane_change: np.ndarray, offroad: np.ndarray):
    """(reward, terms) per (row, agent): highway-env's weighted terms, or the paper's (reward_type).

    highway: collision_reward * crashed + right_lane_reward * (rightness of the target lane) +
    high_speed_reward * speed mapped from reward_speed_range to [0, 1] (clipped) +
    lane_change_reward * (a lane change was asked), then mapped from [collision_reward,
    high_speed_reward + right_lane_reward] to [0, 1] if normalize_reward, times on-road.
    paper: the ego's step rewards of the engine (eq. 10-15, the terms paper_terms names) summed
    over the env step's engine steps.
    """
    r, s, egos = world.options.reward, world.state, world.egos
    n_lanes = world.config.road.n_lanes
    terms = {"collision_reward": frames.crashed.astype(float),
             "right_lane_reward": (n_lanes - 1 - s.target_lane[:, egos]) / max(n_lanes - 1, 1),
             "high_speed_reward": np.clip(lmap(s.v[:, egos], r["speed_range"], (0.0, 1.0)), 0,
                                          1),
             "lane_change_reward": lane_change.astype(float),
             "on_road_reward": (~offroad).astype(float)}
    if r["type"] == "paper":
        return frames.paper, terms
    total = sum(r[name] * terms[name] for name in ("collision_reward", "right_lane_reward",
                                                    "high_speed_reward", "lane_change_reward"))
    if r["normalize"]:
        total = lmap(total, (r["collision_reward"], r["high_speed_reward"]
                             + r["right_lane_reward"]), (0.0, 1.0))
    return total * terms["on_road_reward"], terms


def offroad(world: World, change: np.ndarray) -> np.ndarray:
    """A lane change asked beyond the outermost lane (only a continuous action can ask one)."""
    lane = world.state.target_lane[:, world.egos]
    wanted = lane + change
    return (change != 0) & ((wanted < 0) | (wanted >= world.config.road.n_lanes))
