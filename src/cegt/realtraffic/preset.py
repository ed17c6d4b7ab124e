"""Scene runs from the command line: `--scenario PATH.xml`, and the presets `cegt import` writes.

A scene preset is a whole configuration (TOML, editable like any preset) with one more table,
`[commonroad]`: `source` (the XML file, absolute), `controlled` and `background`. Running it
re-reads the scene from `source` and uses the preset's fields; the fields the recording fixes
(vehicle count, time step) must still match it, the duration may be shorter.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import tomli_w

from ..config import Config, apply_overrides, from_dict, read_toml, to_dict
from ..results import version
from .extra import SceneError
from .load import Scene, load_scene
from .replay import HUMAN, SceneRun, save_scene_run, scene_config, simulate_scene

TABLE = "commonroad"


def is_scene_preset(path: str) -> bool:
    """Whether `path` is a TOML file with a [commonroad] table (without reading the scene)."""
    p = Path(path)
    if p.suffix.lower() != ".toml" or not p.is_file():
        return False
    try:
        return TABLE in read_toml(p)
    except Exception:  # an unreadable file: the normal preset path reports it
        return False


@dataclass(frozen=True)
class Job:
    scene: Scene
    config: Config
    policies: tuple[str, ...]
    controlled: str
    background: str


def _default_controlled(scene: Scene) -> str:
    return "ego" if scene.tracks.ego.any() else "all"


def resolve(scenario: str, policy: str | None, seed: int | None, duration: float | None,
            overrides: list[str], controlled: str | None, background: str) -> Job:
    """The scene, configuration and drivers of `cegt simulate --scenario PATH.xml|PRESET.toml`."""
    if scenario.lower().endswith(".xml"):
        scene = load_scene(scenario)
        config = scene_config(scene)
    else:
        data = read_toml(scenario)
        table = data.pop(TABLE)
        if not isinstance(table, dict) or not isinstance(table.get("source"), str):
            raise SceneError(f"{scenario}: [{TABLE}] must name the scene's file as source = "
                             "\"PATH.xml\"")
        source = Path(table["source"])
        if not source.is_absolute():
            source = Path(scenario).parent / source
        scene = load_scene(source)
        config = from_dict(data)
        controlled = controlled or table.get("controlled")
        background = table.get("background", background) if background == "replay" \
            else background
    config = apply_overrides(config, overrides)
    if seed is not None:
        config = config.replace(run=dataclasses.replace(config.run, seed=seed))
    if duration is not None:
        config = config.replace(dynamics=dataclasses.replace(config.dynamics,
                                                             duration=duration))
    names = tuple(p.strip() for p in policy.split(",") if p.strip()) if policy \
        else config.run.policies
    engine = tuple(n for n in names if n != HUMAN)
    if engine:
        config = config.replace(run=dataclasses.replace(config.run, policies=engine))
    return Job(scene, config, names, controlled or _default_controlled(scene), background)


def run(job: Job, progress=None) -> SceneRun:
    return simulate_scene(job.scene, job.policies, job.controlled, job.background, job.config,
                          progress)


def save(run_: SceneRun, out: Path) -> Path:
    return save_scene_run(run_, out)


def preset_text(path: str, controlled: str | None, background: str) -> str:
    """The preset of a scene (module docstring), as TOML text; the scene is read and checked."""
    scene = load_scene(path)
    config = scene_config(scene)
    controlled = controlled or _default_controlled(scene)
    from .replay import controlled_mask, driver_names

    driver_names(scene, "cegt", controlled_mask(controlled, scene), background)  # checks both
    data = {"cegt_version": version(), **to_dict(config),
            TABLE: {"source": str(Path(path).resolve()), "controlled": controlled,
                    "background": background}}
    return tomli_w.dumps(data)
