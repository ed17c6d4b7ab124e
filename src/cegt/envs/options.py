"""The configuration of an environment: highway-env's keys where the concept is the same.

An environment is configured by one dict (`gym.make(id, config={...})`), read once into a frozen
`Options` and the engine `Config` it implies (`resolve`). Keys that highway-env also has mean what
they mean there (`duration` in s, `simulation_frequency` and `policy_frequency` in Hz, the reward
weights, `observation` and `action` as {"type": ..., ...} dicts); the keys of cegt's own are the
traffic (`traffic`, `drivers`), the road's scenario preset and any engine field (`overrides`).
Every problem is one `EnvError` (a ConfigError) naming the key and what is allowed. docs/rl.md has
the table.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from .. import scenarios
from ..config import Config, ConfigError, apply_overrides, validate
from ..policies import registry

MAX_SPEED = 40.0  # m/s: highway-env's Vehicle.MAX_SPEED, which scales its default feature ranges
PERCEPTION_DISTANCE = 5.0 * MAX_SPEED  # m: highway-env's AbstractEnv.PERCEPTION_DISTANCE
FEATURES = ("presence", "x", "y", "vx", "vy", "heading", "cos_h", "sin_h")
OBSERVATIONS = ("Kinematics", "TimeToCollision")
ACTIONS = ("DiscreteMetaAction", "ContinuousAction")
REWARD_TYPES = ("highway", "paper")
PAPER_TERMS = ("safety", "efficiency", "cooperation", "causal", "collision")
RUN_BITS = 24  # engine run index = episode * 2**RUN_BITS + env index (`run_index`)


class EnvError(ConfigError):
    """An environment's configuration, action or call is not allowed; the message names it."""


# The defaults of every environment, then each id's own (cegt.envs.ENV_IDS).
DEFAULTS: dict[str, Any] = {
    "scenario": "highway",
    "traffic": "cegt",
    "drivers": {},
    "overrides": [],
    "ego_vehicle": None,
    "ego_driver": None,
    "lanes_count": None,
    "vehicles_count": None,
    "traffic_density": None,
    "simulation_frequency": None,
    "policy_frequency": 1.0,
    "duration": 40.0,
    "observation": {"type": "Kinematics"},
    "action": {"type": "DiscreteMetaAction"},
    "reward_type": "highway",
    "collision_reward": -1.0,
    "right_lane_reward": 0.1,
    "high_speed_reward": 0.4,
    "lane_change_reward": 0.0,
    "reward_speed_range": [20.0, 30.0],
    "normalize_reward": True,
    "offroad_terminal": False,
    "paper_terms": list(PAPER_TERMS),
    "screen_width": 600,
    "screen_height": 150,
    "scaling": 5.5,
}

OBSERVATION_DEFAULTS: dict[str, dict[str, Any]] = {
    "Kinematics": {"vehicles_count": 5, "features": ["presence", "x", "y", "vx", "vy"],
                   "features_range": None, "absolute": False, "normalize": True, "clip": True,
                   "see_behind": False, "order": "sorted"},
    "TimeToCollision": {"horizon": 10.0},
}
ACTION_DEFAULTS: dict[str, dict[str, Any]] = {
    "DiscreteMetaAction": {"target_speeds": [20.0, 25.0, 30.0], "longitudinal": True,
                           "lateral": True},
    "ContinuousAction": {"acceleration_range": [-5.0, 5.0], "longitudinal": True,
                         "lateral": True, "lane_change_threshold": 0.5},
}


@dataclass(frozen=True)
class Options:
    """The resolved options of an environment (module docstring); `config` is the engine's."""

    config: Config
    traffic: str
    ego: int  # vehicle index (0-based) the agent drives (the first of `agents`)
    agents: tuple[int, ...]  # vehicle indices (0-based) the agents drive (multi-agent: several)
    ego_driver: str | None  # a driver that drives the ego instead of the actions (baselines)
    frames: int  # engine steps per env step: simulation_frequency / policy_frequency
    policy_frequency: float
    duration: float
    max_steps: int  # env steps before truncation: ceil(duration * policy_frequency)
    observation: Mapping[str, Any]
    action: Mapping[str, Any]
    reward: Mapping[str, Any]
    render: Mapping[str, Any]


def _fail(key: str, value: Any, allowed: str) -> None:
    raise EnvError(f"config[{key!r}] = {value!r}: {allowed}")


def _merge(where: str, given: Any, defaults: Mapping[str, Any]) -> dict[str, Any]:
    if not isinstance(given, Mapping):
        _fail(where, given, "must be a dict")
    unknown = sorted(set(given) - set(defaults) - {"type"}, key=str)
    if unknown:
        raise EnvError(f"config[{where!r}][{unknown[0]!r}]: unknown key; allowed: type, "
                       f"{', '.join(defaults)}")
    return {**defaults, **{k: v for k, v in given.items() if k != "type"}}


def _number(key: str, value: Any, *, gt: float | None = None, ge: float | None = None) -> float:
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not ok or not math.isfinite(float(value)):
        _fail(key, value, "must be a finite number")
    if gt is not None and not value > gt:
        _fail(key, value, f"must be > {gt}")
    if ge is not None and not value >= ge:
        _fail(key, value, f"must be >= {ge}")
    return float(value)


def _flag(key: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        _fail(key, value, "must be true or false")
    return bool(value)


def _range(key: str, value: Any) -> tuple[float, float]:
    if not (isinstance(value, (list, tuple, np.ndarray)) and len(value) == 2):
        _fail(key, value, "must be a pair [low, high]")
    lo, hi = (_number(key, v) for v in value)
    if not lo < hi:
        _fail(key, value, "must have low < high")
    return lo, hi


def _engine_config(opts: dict[str, Any]) -> Config:
    """The scenario preset with the road, traffic and clock keys applied (they name engine
    fields: lanes_count -> road.n_lanes, vehicles_count -> vehicles.n_vehicles - 1, ...)."""
    scenario = opts["scenario"]
    if isinstance(scenario, Config):
        config = validate(scenario)
    elif isinstance(scenario, str):
        try:
            config = scenarios.resolve(scenario)
        except ConfigError as err:
            raise EnvError(f"config['scenario']: {err}") from None
    else:
        _fail("scenario", scenario, "must be a preset name, a .toml path or a cegt.config.Config")
    road, veh, dyn = config.road, config.vehicles, config.dynamics
    if opts["lanes_count"] is not None:
        lanes = opts["lanes_count"]
        if not isinstance(lanes, (int, np.integer)) or isinstance(lanes, bool) or lanes < 1:
            _fail("lanes_count", lanes, "must be an integer >= 1")
        road = dataclasses.replace(road, n_lanes=int(lanes))
        if veh.initial_lanes:
            veh = dataclasses.replace(veh, initial_lanes=(), placement="density")
    if opts["vehicles_count"] is not None:
        count = opts["vehicles_count"]
        if not isinstance(count, (int, np.integer)) or isinstance(count, bool) or count < 0:
            _fail("vehicles_count", count, "must be an integer >= 0 (vehicles besides the ego)")
        veh = dataclasses.replace(veh, n_vehicles=int(count) + 1, initial_lanes=(),
                                  lane_changers=(), target_lanes=())
    if opts["traffic_density"] is not None:
        veh = dataclasses.replace(veh, density=_number("traffic_density",
                                                       opts["traffic_density"], gt=0),
                                  placement="density")
    duration = _number("duration", opts["duration"], gt=0)
    if opts["simulation_frequency"] is not None:
        dyn = dataclasses.replace(dyn, dt=1.0 / _number("simulation_frequency",
                                                        opts["simulation_frequency"], gt=0))
    dyn = dataclasses.replace(dyn, duration=duration)
    if road.periodic and veh.placement == "density":  # a ring's length follows its vehicles
        road = dataclasses.replace(road, length=1000.0 * veh.n_vehicles
                                   / (road.n_lanes * veh.density))
    drivers = opts["drivers"]
    if not isinstance(drivers, Mapping):
        _fail("drivers", drivers, "must be a dict of [drivers] fields (assign, share, background)")
    overrides = opts["overrides"]
    if isinstance(overrides, str) or not isinstance(overrides, (list, tuple)):
        _fail("overrides", overrides, "must be a list of 'section.field=value' strings")
    try:
        config = config.replace(road=road, vehicles=veh, dynamics=dyn)
        config = config.replace(drivers=dataclasses.replace(config.drivers, **dict(drivers)))
        config = apply_overrides(config, list(overrides))
    except TypeError as err:  # an unknown [drivers] field
        raise EnvError(f"config['drivers']: {err}; allowed: assign, share, background") from None
    except ConfigError as err:
        raise EnvError(f"config: {err}") from None
    if config.causal.window != 0:
        raise EnvError(f"causal.window = {config.causal.window}: the environments need 0 (the "
                       "whole history), because episodes restart one run at a time")
    return config


def _observation(given: Any, n_lanes: int, lane_width: float) -> dict[str, Any]:
    kind = given.get("type") if isinstance(given, Mapping) else None
    if kind not in OBSERVATIONS:
        _fail("observation", given, f"'type' must be one of {', '.join(OBSERVATIONS)}")
    obs = _merge("observation", given, OBSERVATION_DEFAULTS[kind])
    obs["type"] = kind
    if kind == "TimeToCollision":
        obs["horizon"] = _number("observation.horizon", obs["horizon"], gt=0)
        return obs
    count = obs["vehicles_count"]
    if not isinstance(count, (int, np.integer)) or isinstance(count, bool) or count < 1:
        _fail("observation.vehicles_count", count, "must be an integer >= 1")
    features = obs["features"]
    if isinstance(features, str) or not isinstance(features, (list, tuple)) or not features:
        _fail("observation.features", features, f"must be a list of {', '.join(FEATURES)}")
    for name in features:
        if name not in FEATURES:
            _fail("observation.features", name, f"unknown feature; allowed: {', '.join(FEATURES)}")
    for key in ("absolute", "normalize", "clip", "see_behind"):
        obs[key] = _flag(f"observation.{key}", obs[key])
    if obs["order"] != "sorted":
        _fail("observation.order", obs["order"], "only 'sorted' (nearest first) is supported")
    ranges = {"x": (-5.0 * MAX_SPEED, 5.0 * MAX_SPEED),
              "y": (-lane_width * n_lanes, lane_width * n_lanes),
              "vx": (-2.0 * MAX_SPEED, 2.0 * MAX_SPEED), "vy": (-2.0 * MAX_SPEED, 2.0 * MAX_SPEED)}
    given_ranges = obs["features_range"] or {}
    if not isinstance(given_ranges, Mapping):
        _fail("observation.features_range", given_ranges, "must be a dict feature -> [min, max]")
    for name, pair in given_ranges.items():
        if name not in FEATURES:
            _fail("observation.features_range", name, f"unknown feature; allowed: "
                  f"{', '.join(FEATURES)}")
        ranges[name] = _range(f"observation.features_range.{name}", pair)
    obs.update(vehicles_count=int(count), features=tuple(features), features_range=ranges)
    return obs


def _action(given: Any, config: Config) -> dict[str, Any]:
    kind = given.get("type") if isinstance(given, Mapping) else None
    if kind not in ACTIONS:
        _fail("action", given, f"'type' must be one of {', '.join(ACTIONS)}")
    act = _merge("action", given, ACTION_DEFAULTS[kind])
    act["type"] = kind
    act["longitudinal"] = _flag("action.longitudinal", act["longitudinal"])
    act["lateral"] = _flag("action.lateral", act["lateral"])
    if not (act["longitudinal"] or act["lateral"]):
        _fail("action.longitudinal", False, "longitudinal and lateral cannot both be false")
    if kind == "DiscreteMetaAction":
        speeds = act["target_speeds"]
        if isinstance(speeds, str) or not isinstance(speeds, (list, tuple, np.ndarray)) \
                or len(speeds) == 0:
            _fail("action.target_speeds", speeds, "must be a non-empty list of speeds in m/s")
        values = tuple(_number("action.target_speeds", s, ge=0) for s in speeds)
        if list(values) != sorted(values):
            _fail("action.target_speeds", speeds, "must be increasing")
        act["target_speeds"] = np.asarray(values)
    else:
        act["acceleration_range"] = _range("action.acceleration_range", act["acceleration_range"])
        act["lane_change_threshold"] = _number("action.lane_change_threshold",
                                               act["lane_change_threshold"], gt=0)
        if act["lane_change_threshold"] >= 1:
            _fail("action.lane_change_threshold", act["lane_change_threshold"],
                  "must be in (0, 1): |action[1]| above it requests a lane change")
    return act  # (on a road of one lane a lane change is never available: a no-op)


def resolve(config: Mapping[str, Any] | None, defaults: Mapping[str, Any] = DEFAULTS,
            agents: Any = None) -> Options:
    """The Options of `config` over `defaults` (an id's defaults over DEFAULTS), or EnvError.

    `agents` (the multi-agent env): "all" or a list of AV numbers the agents drive; None: the one
    ego (config['ego_vehicle'])."""
    given = {} if config is None else config
    if not isinstance(given, Mapping):
        raise EnvError(f"config = {given!r}: must be a dict")
    unknown = sorted(set(given) - set(DEFAULTS), key=str)
    if unknown:
        raise EnvError(f"config[{unknown[0]!r}]: unknown key; allowed: {', '.join(DEFAULTS)}")
    opts = {**DEFAULTS, **defaults, **given}
    traffic = _driver("traffic", opts["traffic"])
    ego_driver = None if opts["ego_driver"] is None else _driver("ego_driver", opts["ego_driver"])
    engine = _engine_config(opts)
    dt, n = engine.dynamics.dt, engine.vehicles.n_vehicles
    policy_f = _number("policy_frequency", opts["policy_frequency"], gt=0)
    frames = (1.0 / dt) / policy_f
    if abs(frames - round(frames)) > 1e-9 or round(frames) < 1:
        _fail("policy_frequency", opts["policy_frequency"],
              f"simulation_frequency / policy_frequency = {1.0 / dt:g} / {policy_f:g} must be a "
              "whole number >= 1 (engine steps per env step)")
    ego = opts["ego_vehicle"]
    if ego is None:
        ego = n // 2 + 1
    if not isinstance(ego, (int, np.integer)) or isinstance(ego, bool) or not 1 <= ego <= n:
        _fail("ego_vehicle", ego, f"must be an AV number in 1..{n} (vehicles_count + 1)")
    chosen = (int(ego),) if agents is None else _agents(agents, n)
    terms = opts["paper_terms"]
    if isinstance(terms, str) or not isinstance(terms, (list, tuple)) \
            or any(t not in PAPER_TERMS for t in terms):
        _fail("paper_terms", terms, f"must be a list of {', '.join(PAPER_TERMS)}")
    if opts["reward_type"] not in REWARD_TYPES:
        _fail("reward_type", opts["reward_type"], f"must be one of {', '.join(REWARD_TYPES)}")
    reward = {"type": opts["reward_type"], "paper_terms": tuple(terms),
              "speed_range": _range("reward_speed_range", opts["reward_speed_range"]),
              "normalize": _flag("normalize_reward", opts["normalize_reward"]),
              "offroad_terminal": _flag("offroad_terminal", opts["offroad_terminal"])}
    for key in ("collision_reward", "right_lane_reward", "high_speed_reward",
                "lane_change_reward"):
        reward[key] = _number(key, opts[key])
    render = {}
    for key in ("screen_width", "screen_height"):
        value = opts[key]
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 16:
            _fail(key, value, "must be an integer >= 16 (pixels)")
        render[key] = int(value)
    render["scaling"] = _number("scaling", opts["scaling"], gt=0)
    duration = engine.dynamics.duration
    return Options(config=engine, traffic=traffic, ego=chosen[0] - 1,
                   agents=tuple(a - 1 for a in chosen),
                   ego_driver=ego_driver,
                   frames=int(round(frames)),
                   policy_frequency=policy_f, duration=duration,
                   max_steps=max(1, math.ceil(duration * policy_f - 1e-9)),
                   observation=_observation(opts["observation"], engine.road.n_lanes,
                                            engine.road.lane_width),
                   action=_action(opts["action"], engine), reward=reward, render=render)


def _driver(key: str, name: Any) -> str:
    """A driver name that loads (policies.registry.resolve), or EnvError naming the key."""
    if not isinstance(name, str):
        _fail(key, name, "must be a driver name")
    try:
        registry.resolve(name, what=f"config[{key!r}]")
    except ConfigError as err:
        raise EnvError(str(err)) from None
    return name


def _agents(agents: Any, n: int) -> tuple[int, ...]:
    if isinstance(agents, str) and agents == "all":
        return tuple(range(1, n + 1))
    ok = isinstance(agents, (list, tuple, np.ndarray)) and len(agents) > 0 and all(
        isinstance(a, (int, np.integer)) and not isinstance(a, bool) and 1 <= a <= n
        for a in agents) and len(set(int(a) for a in agents)) == len(agents)
    if not ok:
        raise EnvError(f"agents = {agents!r}: must be 'all' or a non-empty list of distinct AV "
                       f"numbers in 1..{n}")
    return tuple(int(a) for a in agents)


def run_index(env_index: np.ndarray, episode: np.ndarray) -> np.ndarray:
    """The engine run of episode `episode` of env `env_index`: episode * 2**24 + env index.

    A pure function of the two, so an env's episodes are the same whatever the number of envs
    beside it (at most 2**24 envs; 2**39 episodes each)."""
    return (np.asarray(episode, np.int64) << RUN_BITS) | np.asarray(env_index, np.int64)
