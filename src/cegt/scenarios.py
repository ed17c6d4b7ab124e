"""Scenario presets: the paper's two cases, their literal and spec variants, and open roads."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from .config import SECTIONS, Config, ConfigError, from_dict, read_toml, ring_length, validate


def _case1() -> Config:
    c = Config()
    return dataclasses.replace(
        c, scenario=dataclasses.replace(c.scenario, name="case1",
                                        description="Case 1: four AVs on a single-lane highway"))


def _case2() -> Config:
    c = Config()
    return dataclasses.replace(
        c,
        scenario=dataclasses.replace(c.scenario, name="case2",
                                     description="Case 2: four AVs on two lanes, AV 3 changes to "
                                                 "lane 1"),
        road=dataclasses.replace(c.road, n_lanes=2),
        vehicles=dataclasses.replace(c.vehicles, lane_changers=(3,), target_lanes=(1,)),
    )


def _paper(base: Config, name: str) -> Config:
    """The first specification's `paper` variant: the equations as written but for its corrections.

    One-step look-ahead (following dt) and no acceleration bound, as the paper; it keeps the
    spec's negative safety base (D3) and the collision penalty in trial scoring (D5), so it is
    not the literal paper: that is `_literal`.
    """
    return dataclasses.replace(
        base,
        scenario=dataclasses.replace(base.scenario, name=name,
                                     description=base.scenario.description
                                     + " (one-step look-ahead, no acceleration bound; "
                                       "negative safety base and penalty in trial scoring as "
                                       "the default: not literal, see case*-literal)"),
        rewards=dataclasses.replace(base.rewards, safety_horizon=base.dynamics.dt,
                                    safety_horizon_steps=1),
        dynamics=dataclasses.replace(base.dynamics, a_min=-math.inf, a_max=math.inf),
    )


LITERAL_SAFETY_BASE = 100.0  # reward*m: eq. 11's "constant baseline reward", positive


def _literal(base: Config, name: str) -> Config:
    """Every equation of the paper as written (docs/model.md, Readings).

    R_safety_base positive (eq. 11: "a constant baseline reward"; +100, the magnitude of the
    default -100 and of P_collision, since the paper gives no value), trial scores without the
    collision penalty (Algorithm 1's r_temp), a look-ahead of one step that follows dt, no
    acceleration bound (eq. 2), and eq. 15's counting: consecutive pairs only, collisions counted
    by steps in contact. What cannot be taken literally stays as in the default: the causal
    correlation (eq. 8-9, a 0/0 as written; D1).
    """
    return dataclasses.replace(
        base,
        scenario=dataclasses.replace(base.scenario, name=name,
                                     description=base.scenario.description
                                     + " (literal: every equation as written)"),
        rewards=dataclasses.replace(base.rewards, safety_base=LITERAL_SAFETY_BASE,
                                    safety_horizon_steps=1, penalty_in_trials=False),
        dynamics=dataclasses.replace(base.dynamics, a_min=-math.inf, a_max=math.inf),
        collision=dataclasses.replace(base.collision, pairs="consecutive"),
        metrics=dataclasses.replace(base.metrics, collision_count="contact_steps"),
    )


def _highway() -> Config:
    c = Config()
    return dataclasses.replace(
        c,
        scenario=dataclasses.replace(c.scenario, name="highway",
                                     description="open straight road; vehicles.n_vehicles, "
                                                 "road.n_lanes and vehicles.density set its size"),
        road=dataclasses.replace(c.road, n_lanes=3),
        vehicles=dataclasses.replace(c.vehicles, n_vehicles=60, placement="density", density=20.0),
    )


def _ring() -> Config:
    c = Config()
    return dataclasses.replace(
        c,
        scenario=dataclasses.replace(c.scenario, name="ring",
                                     description="ring road (periodic): 3 lanes, 20 vehicles per "
                                                 "lane at 20 veh/km/lane; road.length = 1000 "
                                                 "n_vehicles / (n_lanes density)"),
        road=dataclasses.replace(c.road, n_lanes=3, length=ring_length(60, 3, 20.0), periodic=True),
        vehicles=dataclasses.replace(c.vehicles, n_vehicles=60, placement="density", density=20.0),
    )


PRESETS = {
    "case1": _case1,
    "case2": _case2,
    "case1-paper": lambda: _paper(_case1(), "case1-paper"),
    "case2-paper": lambda: _paper(_case2(), "case2-paper"),
    "case1-literal": lambda: _literal(_case1(), "case1-literal"),
    "case2-literal": lambda: _literal(_case2(), "case2-literal"),
    "highway": _highway,
    "ring": _ring,
}

# Presets shipped as TOML files in the package's presets/ folder (e.g. the calibrated cases written
# by `cegt calibrate`), each a full configuration: listed at import, read when used.
PRESET_DIR = Path(__file__).parent / "presets"
PRESETS.update({path.stem: (lambda path=path: from_dict(read_toml(path)))
                for path in sorted(PRESET_DIR.glob("*.toml"))})


def preset(name: str) -> Config:
    """A validated preset by name."""
    if name not in PRESETS:
        raise ConfigError(f"scenario {name!r}: unknown; allowed: {', '.join(PRESETS)} or a .toml "
                          "file")
    return validate(PRESETS[name]())


def resolve(scenario: str) -> Config:
    """A preset name, or a path to a TOML file (`from_file`)."""
    if scenario in PRESETS:
        return preset(scenario)
    if scenario.endswith(".toml") or Path(scenario).exists():
        path = Path(scenario)
        if path.is_dir():
            path = path / "config.toml"
        if not path.exists():
            raise ConfigError(f"scenario {scenario!r}: no such file")
        return from_file(path)
    return preset(scenario)


def missing_fields(data: dict) -> list[str]:
    """The section.field keys of a configuration that a TOML table `data` does not set."""
    return [f"{name}.{f.name}" for name, cls in SECTIONS.items() for f in dataclasses.fields(cls)
            if not (isinstance(data.get(name), dict) and f.name in data[name])]


def from_file(path: Path) -> Config:
    """The configuration of a TOML file: the preset its `[scenario] name` names, with the fields
    the file sets changed ("case2 with that field changed"), or, naming no preset, a complete
    configuration (every field, as `cegt config` and `cegt simulate --out` write it).

    Anything else is a mistake, never a silent Case 1: an empty file, a file of only
    `cegt_version` or `[scenario] description`, a name that is not a preset (a typo), each with
    some fields missing. The fields are checked first, so a bad value is named as such.
    """
    data = read_toml(path)
    section = data.get("scenario")
    name = section.get("name") if isinstance(section, dict) else None
    if isinstance(name, str) and name in PRESETS:
        return from_dict(data, PRESETS[name]())
    config = from_dict(data)  # the fields' own errors first
    missing = missing_fields(data)
    if missing:
        said = (f"[scenario] name = {name!r} is not a preset" if isinstance(name, str)
                else "names no preset ([scenario] name)")
        raise ConfigError(f"{path}: {said} and is not a complete configuration ({len(missing)} "
                          f"field(s) missing, e.g. {missing[0]}); name one of {', '.join(PRESETS)}"
                          " or set every field (`cegt config NAME` writes one)")
    return config
