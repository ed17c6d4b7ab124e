"""One typed, frozen configuration for a simulation, with units, validation and TOML in/out.

Every constant of the paper and of docs/model.md is a field here, with its unit and default. A
configuration is data only: it is read from TOML (never executed) and validated field by field, so
a bad value is reported by name with the range it must lie in.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, get_type_hints

import tomli_w

POLICY_NAMES = ("cegt", "egt", "nash", "stackelberg", "idm", "scripted", "human")  # the built-ins
PAPER_POLICIES = POLICY_NAMES[:5]  # the paper's five (its comparisons): scripted, human are extensions
# How CEGT and EGT predict the leader when they score trial speeds (docs/model.md, E1).
PREDICTION_MODELS = ("constant_velocity", "constant_acceleration", "idm")
ENTRY_POINT_GROUP = "cegt.policies"  # where installed packages register their own drivers
# A driver given as code: `package.module:Factory` (dotted identifiers on both sides).
_CODE_NAME = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range; the message names it."""


def _f(default, unit: str = "", *, gt=None, ge=None, le=None, lt=None, allow_inf=False,
       choices=None, doc: str = "", reading: bool = False):
    """A field with its unit, its allowed range and a one-line meaning (shown by `cegt config`);
    `reading`: a reading switch of docs/model.md (Readings), which only the numpy step follows."""
    meta = dict(unit=unit, gt=gt, ge=ge, le=le, lt=lt, allow_inf=allow_inf, choices=choices, doc=doc,
                reading=reading)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class Scenario:
    name: str = _f("case1", doc="preset this configuration started from")
    description: str = _f("", doc="free text")


@dataclass(frozen=True)
class Road:
    n_lanes: int = _f(1, "lanes", ge=1, doc="number of lanes; lane 0 is the rightmost")
    lane_width: float = _f(3.5, "m", gt=0, doc="lane width; lane centre y = lane * lane_width")
    length: float = _f(1000.0, "m", gt=0, doc="road length (drawn in figures; ring circumference)")
    periodic: bool = _f(False, doc="ring road: positions wrap at `length`")


@dataclass(frozen=True)
class Vehicles:
    n_vehicles: int = _f(4, "vehicles", ge=1, doc="vehicles per run; AV 1 is the front-most at t = 0")
    length: float = _f(5.0, "m", gt=0, doc="vehicle length (x is the centre)")
    width: float = _f(1.8, "m", gt=0, doc="vehicle width")
    placement: str = _f("platoon", choices=("platoon", "density"),
                        doc="platoon: the paper's random gaps; density: gaps scaled to `density`")
    density: float = _f(20.0, "veh/km/lane", gt=0, doc="traffic density for placement = density")
    speed_low: float = _f(10.0, "m/s", ge=0, doc="initial speed ~ U[speed_low, speed_high]")
    speed_high: float = _f(20.0, "m/s", ge=0, doc="initial speed ~ U[speed_low, speed_high]")
    gap_low: float = _f(10.0, "m", ge=0, doc="initial bumper-to-bumper gap ~ U[gap_low, gap_high]")
    gap_high: float = _f(20.0, "m", ge=0, doc="initial bumper-to-bumper gap ~ U[gap_low, gap_high]")
    initial_lanes: tuple[int, ...] = _f((), "lane", ge=0,
                                        doc="lane of AV 1..N at t = 0; empty: all in lane 0 "
                                            "(platoon) or spread over lanes (density)")
    lane_changers: tuple[int, ...] = _f((), "AV number", ge=1,
                                        doc="AVs (1-based) that intend to change lanes")
    target_lanes: tuple[int, ...] = _f((), "lane", ge=0,
                                       doc="target lane of each lane changer (adjacent lane)")


@dataclass(frozen=True)
class Dynamics:
    dt: float = _f(0.1, "s", gt=0, doc="time step")
    duration: float = _f(10.0, "s", gt=0, doc="simulated time")
    v_min: float = _f(0.0, "m/s", ge=0, doc="lowest speed")
    v_max: float = _f(30.0, "m/s", ge=0, doc="highest speed")
    a_min: float = _f(-6.0, "m/s^2", le=0, allow_inf=True, doc="strongest braking (-inf: unbounded)")
    a_max: float = _f(3.0, "m/s^2", ge=0, allow_inf=True, doc="strongest acceleration (inf: unbounded)")


@dataclass(frozen=True)
class Rewards:
    safety_base: float = _f(-100.0, "reward*m", doc="R_safety = safety_base / max(d, 1) (eq. 11)")
    efficiency_base: float = _f(10.0, "reward", doc="R_efficiency = base * v_i / v_avg (eq. 12)")
    gamma: float = _f(0.9, "", gt=0, lt=1, doc="discount in R_cooperation (eq. 13)")
    lam: float = _f(1.0, "", gt=0, doc="lambda, cooperation penalty scale (eq. 13-14)")
    collision_penalty: float = _f(-100.0, "reward", le=0,
                                  doc="P_collision added per colliding pair (Algorithm 2)")
    safety_horizon: float = _f(1.0, "s", gt=0, doc="look-ahead of the predicted gap d")
    safety_horizon_steps: int = _f(0, "steps", ge=0,
                                   doc="look-ahead as a number of time steps (horizon = steps * "
                                       "dynamics.dt, so it follows dt); 0: safety_horizon seconds",
                                   reading=True)
    penalty_in_trials: bool = _f(True, doc="score CEGT/EGT trial speeds with P_collision where the "
                                           "predicted gap means contact; false: Algorithm 1's "
                                           "r_temp without it", reading=True)


@dataclass(frozen=True)
class Causal:
    w_c: float = _f(0.1, "", ge=0, doc="weight of the causal influence (eq. 5)")
    cm: float = _f(0.1, "", ge=0, doc="causal mask: sd of the noise in A_causal (eq. 16)")
    alpha: float = _f(0.0, "", doc="sigmoid inflection point (eq. 17)")
    beta: float = _f(5.0, "", ge=0, doc="sigmoid steepness (eq. 17)")
    window: int = _f(0, "steps", ge=0, doc="history window of the correlation; 0 = whole history")
    adjustment: str = _f("mean", choices=("mean", "own"),
                         doc="influence in A_causal (eq. 16): the run's mean C_bar or each "
                             "vehicle's own C_i", reading=True)
    reward_history: str = _f("step", choices=("step", "cumulative"),
                             doc="reward series correlated with positions (eq. 8-9): step "
                                 "rewards or cumulative reward", reading=True)
    positions: str = _f("raw", choices=("raw", "per_step"),
                        doc="position series (eq. 7, 9): p(k), or p(k) / k normalised by its step",
                        reading=True)


@dataclass(frozen=True)
class Evolution:
    p_imitation: float = _f(0.5, "", ge=0, le=1, doc="EGT's fixed imitation probability")
    vicinity: float = _f(50.0, "m", ge=0, doc="imitation looks at vehicles within this distance")
    sigma: float = _f(0.5, "m/s", ge=0, doc="sd of the imitation perturbation epsilon (eq. 21)")
    trial_range: float = _f(2.0, "m/s", ge=0, doc="trial speeds v - range .. v + range (eq. 23)")
    trial_step: float = _f(0.1, "m/s", gt=0, doc="increment of the trial speeds (eq. 23)")


@dataclass(frozen=True)
class LaneChange:
    probability: float = _f(0.1, "1/step", ge=0, le=1, doc="R_lane threshold (Algorithm 2)")
    time_gap: float = _f(1.0, "s", ge=0, doc="needed gap >= max(d_safe, time_gap * own speed)")
    duration: float = _f(5.0, "s", ge=0.1, le=600.0,
                         doc="T of the quintic lateral path (eq. 27-28); outside 0.1-600 s its "
                             "t^5 system under- or overflows")
    wheelbase: float = _f(2.7, "m", gt=0, doc="kinematic bicycle wheelbase for the steering angle")


@dataclass(frozen=True)
class Collision:
    d_safe: float = _f(5.0, "m", gt=0, doc="|x_i - x_j| < d_safe ... (eq. 32); default vehicle length")
    lateral_threshold: float = _f(3.5, "m", gt=0, doc="... and |y_i - y_j| < this (eq. 32)")
    slowdown: float = _f(0.8, "", ge=0, le=1, doc="speed factor applied to both vehicles of a pair")
    min_spacing: float = _f(0.1, "m", ge=0,
                            doc="a follower's centre stays this far behind its leader's (no "
                                "passing through)")
    distance: str = _f("centre", choices=("centre", "gap"),
                       doc="distance compared with d_safe (eq. 31-32): between centres "
                           "|x_i - x_j|, or the bumper gap |x_i - x_j| - vehicles.length", reading=True)
    pairs: str = _f("any", choices=("any", "consecutive"),
                    doc="pairs that can collide: any two vehicles (eq. 32), or a vehicle and the "
                        "one ahead of it only (d_i,i+1 of eq. 15, 29, Algorithm 2)", reading=True)


@dataclass(frozen=True)
class Metrics:
    ttc_threshold: float = _f(4.0, "s", gt=0, doc="safety threshold on time-to-collision")
    collision_count: str = _f("events", choices=("events", "contact_steps"),
                              doc="what the `collisions` columns count: entries into contact, or "
                                  "steps in contact per pair (eq. 15, 31)", reading=True)


@dataclass(frozen=True)
class Nash:
    max_iterations: int = _f(20, "iterations", ge=1, doc="iterated best response budget")


@dataclass(frozen=True)
class Stackelberg:
    style_error: float = _f(0.3, "", ge=0,
                            doc="sd of the relative error of the predicted follower style, per run")


@dataclass(frozen=True)
class IDM:
    desired_speed: float = _f(30.0, "m/s", gt=0, doc="v0")
    time_headway: float = _f(1.5, "s", ge=0, doc="T")
    min_gap: float = _f(2.0, "m", ge=0, doc="s0")
    max_acceleration: float = _f(1.0, "m/s^2", gt=0, doc="a")
    comfortable_braking: float = _f(1.5, "m/s^2", gt=0, doc="b")
    delta: float = _f(4.0, "", gt=0, doc="acceleration exponent")


@dataclass(frozen=True)
class Mobil:
    politeness: float = _f(0.5, "", ge=0, le=1, doc="p")
    threshold: float = _f(0.1, "m/s^2", ge=0, doc="a_th, incentive threshold")
    safe_braking: float = _f(4.0, "m/s^2", gt=0, doc="b_safe, safety criterion")
    bias: float = _f(0.3, "m/s^2", ge=0, doc="a_bias toward a lane changer's target lane")


@dataclass(frozen=True)
class Prediction:
    """How CEGT and EGT predict the leader over the look-ahead h of eq. 11 when they score trial
    speeds (docs/model.md, Extensions E1; not the paper's model). The horizon's length is the
    look-ahead h itself (`rewards.safety_horizon` s, or `rewards.safety_horizon_steps` * dt);
    `steps` cuts it into H sub-steps of h / H, the leader's model is integrated over them and the
    scored gap is the least gap at their ends. The defaults (constant velocity, H = 1) are the
    paper's scoring, bit for bit."""

    model: str = _f("constant_velocity", choices=PREDICTION_MODELS,
                    doc="the leader over the look-ahead: constant_velocity (holds its speed: the "
                        "paper), constant_acceleration (keeps its last applied acceleration), "
                        "idm (follows IDM, config.idm, behind its own leader at constant speed)")
    steps: int = _f(1, "steps", ge=1, le=1000,
                    doc="H, sub-steps of the look-ahead h (each h / H s; with h = 1 s and dt = "
                        "0.1 s, H = 10 steps of dt); the scored gap is the least at their ends")


@dataclass(frozen=True)
class Run:
    policies: tuple[str, ...] = _f(("cegt",), "driver",
                                   doc="policies to compare on common runs: built-in (cegt, egt, "
                                       "nash, stackelberg, idm), package.module:Factory or an "
                                       "entry point of group cegt.policies (docs/policies.md)")
    runs: int = _f(10, "runs", ge=1, doc="Monte-Carlo runs")
    seed: int = _f(0, "", ge=0, le=2**63 - 1,
                   doc="seed; run r depends only on (configuration, seed, r)")
    record_every: int = _f(1, "steps", ge=0,
                           doc="keep the trajectories of every K-th step (0: per-run and "
                               "per-vehicle summaries only; the summaries always use every step)")


@dataclass(frozen=True)
class Drivers:
    """Who drives which vehicle (docs/policies.md). The defaults (share 1, nothing assigned): the
    policy under test drives every vehicle, as a run always did."""

    assign: tuple[str, ...] = _f((), "AV=driver",
                                 doc="fixed drivers: 'AV=driver' or 'AV-AV=driver' (AV numbers "
                                     "1-based), e.g. '3-4=idm' or '1=mypkg.mod:Factory'; the same "
                                     "in every policy comparison")
    share: float = _f(1.0, "", ge=0, le=1,
                      doc="share of the other vehicles driven by the policy under test: "
                          "round(share * others) per run (half up), which ones drawn from (seed, "
                          "run)")
    background: str = _f("idm", "driver",
                         doc="driver of the other vehicles the share leaves ('' for none: then "
                             "share must be 1)")


@dataclass(frozen=True)
class Scripted:
    """The `scripted` driver's profile (docs/stress.md): every vehicle it drives follows it.

    Which vehicles are scripted is `drivers.assign` (e.g. "1=scripted"); a cut-in's target lane is
    `vehicles.lane_changers` / `vehicles.target_lanes`. Times count from t = 0.
    """

    profile: str = _f("constant", choices=("constant", "brake", "oscillate", "cut_in"),
                      doc="constant: hold `speed`; brake: brake at `deceleration` from `start` to "
                          "`low_speed`, hold it `hold` s, resume at `resume`; oscillate: `speed` "
                          "+ `amplitude` sin(2 pi (t - start) / `period`) from `start`; cut_in: "
                          "approach the gap ahead of AV `reference`, change lanes at `start`")
    speed: float = _f(20.0, "m/s", ge=0, doc="cruise speed of the profile")
    start: float = _f(3.0, "s", ge=0, doc="time the manoeuvre starts (brake, oscillation, cut-in)")
    deceleration: float = _f(6.0, "m/s^2", gt=0,
                             doc="brake: deceleration (dynamics.a_min must allow it)")
    low_speed: float = _f(0.0, "m/s", ge=0, doc="brake: speed braked to (0: a stop)")
    hold: float = _f(2.0, "s", ge=0, doc="brake: time held at low_speed before resuming")
    resume: float = _f(1.5, "m/s^2", gt=0, doc="brake: acceleration back to `speed`")
    amplitude: float = _f(3.0, "m/s", ge=0, doc="oscillate: speed amplitude")
    period: float = _f(10.0, "s", gt=0, doc="oscillate: period")
    reference: int = _f(1, "AV number", ge=1,
                        doc="cut_in: the AV into whose gap ahead the scripted vehicle cuts")
    time_gap: float = _f(1.0, "s", gt=0,
                         doc="cut_in: bumper gap ahead of the reference AV at `start`, in s of "
                             "the reference AV's speed")
    relative_speed: float = _f(0.0, "m/s",
                               doc="cut_in: own speed minus the reference AV's at `start` "
                                   "(negative: slower, closing)")
    approach: float = _f(0.5, "s", gt=0,
                         doc="cut_in: time constant of the position control that brings the "
                             "vehicle to its place before `start`")


@dataclass(frozen=True)
class Human:
    """The `human` driver (docs/stress.md): IDM with per-vehicle parameters and Krauss dawdling,
    MOBIL for lane changes; `[idm]` and `[mobil]` hold the means."""

    spread: float = _f(0.1, "", ge=0, le=1,
                       doc="relative spread of each vehicle's IDM parameters (v0, T, s0, a, b): "
                           "mean * exp(spread * N(0, 1)), drawn from (seed, run, vehicle)")
    dawdle: float = _f(0.5, "", ge=0, le=1,
                       doc="Krauss's imperfection sigma: each step the target speed drops by "
                           "sigma * a * dt * U(0, 1) (SUMO's default 0.5)")


@dataclass(frozen=True)
class Scene:
    """Road features of the dynamic scenes (docs/stress.md); the defaults add none."""

    closed_lane: int = _f(-1, "lane", ge=-1,
                          doc="a lane that ends at `lane_end` (-1: none): the vehicles starting "
                              "in it intend to leave it for the adjacent lane")
    lane_end: float = _f(300.0, "m", ge=0,
                         doc="where closed_lane ends: this far ahead of the front-most vehicle's "
                             "position at t = 0 (so the scene scales with vehicles.n_vehicles)")
    placed: int = _f(0, "AV number", ge=0,
                     doc="AV that starts `offset` m ahead of AV `beside` (in its own lane) "
                         "instead of where the placement puts it (0: none), e.g. a cut-in vehicle")
    beside: int = _f(1, "AV number", ge=1, doc="the AV that `placed` is placed relative to")
    offset: float = _f(0.0, "m", doc="how far ahead of AV `beside` AV `placed` starts (centres)")
    obstacle: int = _f(0, "AV number", ge=0,
                       doc="AV placed standing at (lane_end, closed_lane) at t = 0, the lane's "
                           "end (0: none); drive it with a scripted constant speed 0")


@dataclass(frozen=True)
class Config:
    """The whole configuration: sections as in the TOML file."""

    scenario: Scenario = field(default_factory=Scenario)
    road: Road = field(default_factory=Road)
    vehicles: Vehicles = field(default_factory=Vehicles)
    dynamics: Dynamics = field(default_factory=Dynamics)
    rewards: Rewards = field(default_factory=Rewards)
    causal: Causal = field(default_factory=Causal)
    evolution: Evolution = field(default_factory=Evolution)
    lane_change: LaneChange = field(default_factory=LaneChange)
    collision: Collision = field(default_factory=Collision)
    metrics: Metrics = field(default_factory=Metrics)
    nash: Nash = field(default_factory=Nash)
    stackelberg: Stackelberg = field(default_factory=Stackelberg)
    idm: IDM = field(default_factory=IDM)
    mobil: Mobil = field(default_factory=Mobil)
    prediction: Prediction = field(default_factory=Prediction)
    run: Run = field(default_factory=Run)
    drivers: Drivers = field(default_factory=Drivers)
    scripted: Scripted = field(default_factory=Scripted)
    human: Human = field(default_factory=Human)
    scene: Scene = field(default_factory=Scene)

    @property
    def n_steps(self) -> int:
        """Number of steps: duration / dt, rounded to the nearest integer."""
        return max(1, int(round(self.dynamics.duration / self.dynamics.dt)))

    def replace(self, **sections: Any) -> Config:
        return validate(dataclasses.replace(self, **sections))


_SECTION_TYPES: dict[str, type] = get_type_hints(Config)
SECTIONS: dict[str, type] = {f.name: _SECTION_TYPES[f.name] for f in fields(Config)}


def readings_set(config: Config) -> list[str]:
    """The reading switches (fields marked `reading`) set away from their defaults, as keys: only
    the numpy step follows them (fused.supports falls back to it when this is not empty)."""
    defaults = Config()
    return [f"{name}.{f.name}" for name in SECTIONS for f in fields(SECTIONS[name])
            if f.metadata["reading"]
            and getattr(getattr(config, name), f.name) != getattr(getattr(defaults, name), f.name)]


# ---------------------------------------------------------------- conversion and validation


def _type_name(tp) -> str:
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(
        tp, "a list of " + _type_name(tp.__args__[0]) + "s" if hasattr(tp, "__args__") else str(tp))


def _coerce(where: str, tp, value):
    """Convert a TOML value to the field type, or raise ConfigError naming the field."""
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
    elif tp is float:
        if isinstance(value, float) or (isinstance(value, int) and not isinstance(value, bool)
                                        and abs(value) <= 2 ** 1023):
            return float(value)  # a larger int has no float (OverflowError): rejected below
    elif tp is str:
        if isinstance(value, str):
            return value
    elif getattr(tp, "__origin__", None) is tuple:
        item = tp.__args__[0]
        if isinstance(value, (list, tuple)):
            return tuple(_coerce(f"{where}[{k}]", item, v) for k, v in enumerate(value))
        if isinstance(value, str) and item is str:
            return tuple(p.strip() for p in value.split(",") if p.strip())
    raise ConfigError(f"{where} = {value!r}: must be {_type_name(tp)}")


def _check_range(where: str, value, meta) -> None:
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if isinstance(v, float) and math.isnan(v):
            raise ConfigError(f"{where} = nan: must be a number")
        if isinstance(v, float) and math.isinf(v) and not meta["allow_inf"]:
            raise ConfigError(f"{where} = {v}: must be finite")
        if meta["choices"] is not None and v not in meta["choices"]:
            raise ConfigError(f"{where} = {v!r}: must be one of {', '.join(meta['choices'])}")
        for key, ok, text in (("gt", lambda a, b: a > b, ">"), ("ge", lambda a, b: a >= b, ">="),
                              ("lt", lambda a, b: a < b, "<"), ("le", lambda a, b: a <= b, "<=")):
            bound = meta[key]
            if bound is not None and isinstance(v, (int, float)) and not ok(v, bound):
                raise ConfigError(f"{where} = {v!r}: must be {text} {bound}")


def _section_from_dict(name: str, data: dict) -> Any:
    cls = _SECTION_TYPES[name]
    if not isinstance(data, dict):
        raise ConfigError(f"[{name}] must be a table of fields, got {data!r}")
    hints = get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known), key=repr)  # keys of any type (a Python caller's)
    if unknown:
        raise ConfigError(f"{name}.{unknown[0]}: unknown field; allowed: {', '.join(known)}")
    values = {}
    for key, value in data.items():
        where = f"{name}.{key}"
        values[key] = _coerce(where, hints[key], value)
        _check_range(where, values[key], known[key].metadata)
    return dataclasses.replace(cls(), **values)


def from_dict(data: dict, base: Config | None = None) -> Config:
    """Build a validated Config from nested dicts (TOML layout), over `base` or the defaults."""
    if not isinstance(data, dict):
        raise ConfigError(f"configuration must be a table, got {type(data).__name__}")
    base = base or Config()
    sections = {}
    for name, section in data.items():
        if name == "cegt_version":
            continue
        if name not in SECTIONS:
            raise ConfigError(f"[{name}]: unknown section; allowed: {', '.join(SECTIONS)}")
        current = dataclasses.asdict(getattr(base, name))
        if not isinstance(section, dict):
            raise ConfigError(f"[{name}] must be a table of fields, got {section!r}")
        current.update(section)
        sections[name] = _section_from_dict(name, current)
    return validate(dataclasses.replace(base, **sections))


def to_dict(config: Config) -> dict:
    return {f.name: dataclasses.asdict(getattr(config, f.name)) for f in fields(Config)}


def validate(config: Config) -> Config:
    """Check each field's range and the relations between fields; return the config unchanged."""
    for name in SECTIONS:
        section = getattr(config, name)
        for f in fields(section):
            _check_range(f"{name}.{f.name}", getattr(section, f.name), f.metadata)
    veh, dyn, road = config.vehicles, config.dynamics, config.road
    pairs = (("dynamics.v_min", dyn.v_min, "dynamics.v_max", dyn.v_max),
             ("vehicles.speed_low", veh.speed_low, "vehicles.speed_high", veh.speed_high),
             ("vehicles.gap_low", veh.gap_low, "vehicles.gap_high", veh.gap_high))
    for lo_name, lo, hi_name, hi in pairs:
        if lo > hi:
            raise ConfigError(f"{lo_name} = {lo!r}: must be <= {hi_name} = {hi!r}")
    for name, lanes in (("vehicles.initial_lanes", veh.initial_lanes),
                        ("vehicles.target_lanes", veh.target_lanes)):
        for k, lane in enumerate(lanes):
            if not 0 <= lane < road.n_lanes:
                raise ConfigError(f"{name}[{k}] = {lane}: lane must be in 0..{road.n_lanes - 1} "
                                  f"(road.n_lanes = {road.n_lanes})")
    if veh.initial_lanes and len(veh.initial_lanes) != veh.n_vehicles:
        raise ConfigError(f"vehicles.initial_lanes has {len(veh.initial_lanes)} entries: must be "
                          f"empty or one per vehicle ({veh.n_vehicles})")
    if len(veh.lane_changers) != len(veh.target_lanes):
        raise ConfigError(f"vehicles.target_lanes has {len(veh.target_lanes)} entries: must have "
                          f"one per lane changer ({len(veh.lane_changers)})")
    if len(set(veh.lane_changers)) != len(veh.lane_changers):
        raise ConfigError(f"vehicles.lane_changers = {list(veh.lane_changers)}: must not repeat")
    for k, av in enumerate(veh.lane_changers):
        if not 1 <= av <= veh.n_vehicles:
            raise ConfigError(f"vehicles.lane_changers[{k}] = {av}: must be an AV number in "
                              f"1..{veh.n_vehicles}")
        start = veh.initial_lanes[av - 1] if veh.initial_lanes else 0
        if veh.placement == "platoon" and abs(veh.target_lanes[k] - start) != 1:
            raise ConfigError(f"vehicles.target_lanes[{k}] = {veh.target_lanes[k]}: must be a lane "
                              f"adjacent to AV {av}'s initial lane {start}")
    if config.run.policies == ():
        raise ConfigError(f"run.policies is empty: must name at least one of "
                          f"{', '.join(POLICY_NAMES)}")
    if len(set(config.run.policies)) != len(config.run.policies):
        raise ConfigError(f"run.policies = {list(config.run.policies)}: a policy is named twice")
    for k, name in enumerate(config.run.policies):
        check_driver_name(f"run.policies[{k}]", name)
    _check_drivers(config.drivers, veh.n_vehicles)
    if dyn.dt > dyn.duration:
        raise ConfigError(f"dynamics.dt = {dyn.dt!r}: must be <= dynamics.duration = "
                          f"{dyn.duration!r} (at least one step)")
    if veh.placement == "density" and veh.density * veh.length > 1000.0:
        raise ConfigError(f"vehicles.density = {veh.density!r}: too high for vehicles.length = "
                          f"{veh.length!r} m; at most {1000.0 / veh.length:.6g} veh/km/lane "
                          "(vehicles would overlap)")
    if road.periodic:
        _check_ring(config)
    _check_scene(config)
    return config


def _check_scene(config: Config) -> None:
    scene, road, veh = config.scene, config.road, config.vehicles
    if scene.closed_lane >= road.n_lanes or (scene.closed_lane >= 0 and road.n_lanes < 2):
        raise ConfigError(f"scene.closed_lane = {scene.closed_lane}: must be -1 or a lane in "
                          f"0..{road.n_lanes - 1} of a road with another lane to merge into "
                          f"(road.n_lanes = {road.n_lanes})")
    if scene.obstacle > veh.n_vehicles:
        raise ConfigError(f"scene.obstacle = {scene.obstacle}: must be 0 or an AV number in "
                          f"1..{veh.n_vehicles}")
    for name in ("placed", "beside"):
        if getattr(scene, name) > veh.n_vehicles:
            raise ConfigError(f"scene.{name} = {getattr(scene, name)}: must be an AV number in "
                              f"1..{veh.n_vehicles}")
    if scene.placed and scene.placed == scene.beside:
        raise ConfigError(f"scene.placed = {scene.placed}: must differ from scene.beside")
    if scene.obstacle and scene.closed_lane < 0:
        raise ConfigError(f"scene.obstacle = {scene.obstacle}: needs scene.closed_lane (the lane "
                          "whose end it marks)")
    if config.scripted.reference > veh.n_vehicles:
        raise ConfigError(f"scripted.reference = {config.scripted.reference}: must be an AV "
                          f"number in 1..{veh.n_vehicles}")


def driver_problem(name: str) -> str | None:
    """Why `name` cannot name a driver, or None: a built-in, `package.module:Factory` (checked as
    text only: reading a configuration never imports code) or an installed entry point of group
    `cegt.policies` (its metadata only is read). `policies.registry.resolve` loads it."""
    if name in POLICY_NAMES or _CODE_NAME.match(name):
        return None
    names = entry_point_names()
    if name in names:
        return None
    installed = ", ".join(names) or "none installed"
    return (f"unknown driver; allowed: {', '.join(POLICY_NAMES)}, package.module:Factory or an "
            f"entry point of group {ENTRY_POINT_GROUP} ({installed})")


def entry_point_names() -> tuple[str, ...]:
    """Names of the drivers installed packages register in group `cegt.policies`."""
    from importlib.metadata import entry_points

    return tuple(sorted({ep.name for ep in entry_points(group=ENTRY_POINT_GROUP)}))


def check_driver_name(where: str, name: str) -> None:
    problem = driver_problem(name)
    if problem is not None:
        raise ConfigError(f"{where} = {name!r}: {problem}")


_ASSIGN = re.compile(r"^\s*(\d+)\s*(?:-\s*(\d+)\s*)?=\s*(\S+)\s*$")


def parse_assign(entries: tuple[str, ...], n_vehicles: int) -> tuple[tuple[int, int, str], ...]:
    """`drivers.assign` as (first AV, last AV, driver), AV numbers 1-based, or ConfigError naming
    the entry: a malformed entry, an AV outside 1..n_vehicles, a vehicle assigned twice."""
    out, owner = [], {}
    for k, text in enumerate(entries):
        where = f"drivers.assign[{k}] = {text!r}"
        m = _ASSIGN.match(text)
        if m is None:
            raise ConfigError(f"{where}: must be 'AV=driver' or 'AV-AV=driver', e.g. '3-4=idm'")
        first, last = int(m.group(1)), int(m.group(2) or m.group(1))
        if not 1 <= first <= last <= n_vehicles:
            raise ConfigError(f"{where}: AV numbers must be 1 <= first <= last <= "
                              f"vehicles.n_vehicles = {n_vehicles}")
        for av in range(first, last + 1):
            if av in owner:
                raise ConfigError(f"{where}: AV {av} is already assigned by drivers.assign"
                                  f"[{owner[av]}]")
            owner[av] = k
        problem = driver_problem(m.group(3))
        if problem is not None:
            raise ConfigError(f"{where}: driver {m.group(3)!r}: {problem}")
        out.append((first, last, m.group(3)))
    return tuple(out)


def _check_drivers(drivers: Drivers, n_vehicles: int) -> None:
    parse_assign(drivers.assign, n_vehicles)
    if drivers.background:
        check_driver_name("drivers.background", drivers.background)
    elif drivers.share < 1:
        raise ConfigError(f"drivers.background = '': must name a driver when drivers.share = "
                          f"{drivers.share!r} < 1 leaves vehicles to it")


def mixes(config: Config) -> bool:
    """Whether a run has more than the policy under test driving (a `drivers` entry or share)."""
    return bool(config.drivers.assign) or config.drivers.share < 1


def ring_length(n_vehicles: int, n_lanes: int, density: float) -> float:
    """Circumference (m) of a ring holding n_vehicles / n_lanes vehicles per lane at `density`
    (veh/km/lane): 1000 * n_vehicles / (n_lanes * density), the rule of a ring road."""
    return 1000.0 * n_vehicles / (n_lanes * density)


def _check_ring(config: Config) -> None:
    """A ring road (road.periodic): its vehicles must fit, and with density placement its length
    follows from the vehicles (`ring_length`), so that the density is the one asked for."""
    veh, road, col = config.vehicles, config.road, config.collision
    reach = col.d_safe + (veh.length if col.distance == "gap" else 0.0)  # centre distance
    if road.length < 2 * reach:
        raise ConfigError(f"road.length = {road.length!r}: a ring must be at least twice the "
                          f"contact distance (collision.d_safe, as a {col.distance} distance) = "
                          f"{2 * reach!r} m round")
    if veh.placement == "density":
        if veh.n_vehicles % road.n_lanes:
            raise ConfigError(f"vehicles.n_vehicles = {veh.n_vehicles}: on a ring road it must "
                              f"be a multiple of road.n_lanes = {road.n_lanes} (equal lanes)")
        if veh.density * veh.length > 1000.0:
            raise ConfigError(f"vehicles.density = {veh.density!r}: too high for vehicles.length "
                              f"= {veh.length!r} m; a ring lane holds at most "
                              f"{1000.0 / veh.length:.6g} veh/km")
        need = ring_length(veh.n_vehicles, road.n_lanes, veh.density)
        if not math.isclose(road.length, need, rel_tol=1e-9):
            raise ConfigError(f"road.length = {road.length!r}: a ring with density placement "
                              f"must be 1000 * n_vehicles / (n_lanes * density) = {need!r} m "
                              f"(vehicles.n_vehicles = {veh.n_vehicles}, road.n_lanes = "
                              f"{road.n_lanes}, vehicles.density = {veh.density!r}); set "
                              f"road.length={need!r}")
    else:
        lanes = veh.initial_lanes or (0,) * veh.n_vehicles
        most = max(lanes.count(k) for k in set(lanes))
        if most * (veh.length + veh.gap_high) > road.length:
            raise ConfigError(f"road.length = {road.length!r}: a platoon of {most} vehicles "
                              f"(length + gap_high = {veh.length + veh.gap_high!r} m each) may "
                              "not fit on the ring; make the ring longer or use "
                              "vehicles.placement = density")


# ---------------------------------------------------------------- TOML and overrides


def read_toml(path: str | Path) -> dict:
    """The tables of a TOML file, or ConfigError naming the file and what is wrong with it."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: cannot read configuration ({err.__class__.__name__}: {err})") \
            from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        # tomllib says where ("at line 3, column 7"); quote that line, which names the key.
        line = re.search(r"at line (\d+)", str(err))
        lines = text.splitlines()
        quoted = ""
        if line and 0 < int(line.group(1)) <= len(lines):
            quoted = f": {lines[int(line.group(1)) - 1].strip()[:80]!r}"
        raise ConfigError(f"{path}: malformed TOML: {err}{quoted}") from None
    return data


def load_toml(path: str | Path, base: Config | None = None) -> Config:
    """Read a TOML configuration file; a partial file overrides `base` (or the defaults)."""
    return from_dict(read_toml(path), base)


def dumps_toml(config: Config, version: str | None = None) -> str:
    data = to_dict(config)
    if version is not None:
        data = {"cegt_version": version, **data}
    return tomli_w.dumps(data)


def parse_override(text: str) -> tuple[str, str, Any]:
    """Parse 'section.field=value' (value in TOML syntax, bare words taken as strings)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: must be section.field=value")
    key, raw = (part.strip() for part in text.split("=", 1))
    if key.count(".") != 1:
        raise ConfigError(f"--set {key!r}: key must be section.field, e.g. dynamics.dt")
    section, name = key.split(".")
    if section not in SECTIONS:
        raise ConfigError(f"--set {key}: unknown section {section!r}; allowed: {', '.join(SECTIONS)}")
    allowed = [f.name for f in fields(SECTIONS[section])]
    if name not in allowed:
        raise ConfigError(f"--set {key}: unknown field; allowed in [{section}]: {', '.join(allowed)}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return section, name, value


def apply_overrides(config: Config, overrides: list[str]) -> Config:
    """Apply `--set section.field=value` overrides in order."""
    data: dict[str, dict] = {}
    for text in overrides:
        section, name, value = parse_override(text)
        data.setdefault(section, {})[name] = value
    return from_dict(data, config) if data else config


def describe(config: Config) -> list[tuple[str, Any, str, str]]:
    """(key, value, unit, meaning) of every field, for documentation and `cegt config --explain`."""
    rows = []
    for name in SECTIONS:
        section = getattr(config, name)
        for f in fields(section):
            rows.append((f"{name}.{f.name}", getattr(section, f.name), f.metadata["unit"],
                         f.metadata["doc"]))
    return rows
