"""`cegt compare-human`: every policy against the humans of one or more recorded scenes.

Every scene is loaded and every policy resolved before anything is written. Per scene: the full
replay (the humans) and each policy from the same starts (`replay.simulate_scene`); the measures
of `compare`. The folder gets comparison.csv and comparison.md (one row per scene and policy,
then a `total` row per policy when there are several scenes), per_vehicle.csv, mapping/<scene>.csv,
configs/<scene>.toml (the resolved configuration), figures/*.png, compare-human.html, run.json
(versions, sources and their SHA-256, arguments) and manifest.json.
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

from ..config import Config, apply_overrides, dumps_toml
from ..results import inside, version, write_manifest, write_text
from . import compare
from .extra import SceneError
from .load import Scene, load_scene
from .replay import HUMAN, scene_config, scene_record, simulate_scene


def prepare(paths: list[str], policies: list[str],
            overrides: list[str] = ()) -> list[tuple[Scene, Config]]:
    """Every scene loaded and configured (SceneError / ConfigError before anything is written)."""
    from ..policies import registry

    for name in policies:
        registry.resolve(name, what="policy")
    out = []
    for path in paths:
        scene = load_scene(path)
        out.append((scene, apply_overrides(scene_config(scene), list(overrides))))
    names = [s.name for s, _ in out]
    if len({s.path.resolve() for s, _ in out}) != len(out):
        raise SceneError("a scene file is named twice")
    # Scenes of the same benchmark id (synthetic ones) are told apart by their file names.
    return [(dataclasses.replace(s, benchmark_id=f"{s.benchmark_id}-{s.path.stem}")
             if names.count(s.name) > 1 else s, c) for s, c in out]


def run_compare(prepared: list[tuple[Scene, Config]], policies: list[str], controlled: str,
                background: str, out: Path, progress: Callable[[int], None] | None = None,
                arguments: dict | None = None) -> pd.DataFrame:
    """Simulate, measure and write the folder (module docstring); returns the table."""
    started = time.perf_counter()
    rows, per_vehicle, samples, series, records = [], [], {}, {}, []
    order = [HUMAN, *[p for p in policies if p != HUMAN]]
    for scene, config in prepared:
        run = simulate_scene(scene, order, controlled, background, config, progress)
        tr = scene.tracks
        dt = config.dynamics.dt
        steps = config.n_steps
        recorded = tr.present.sum(axis=0) > 1
        arrays = {p: compare.arrays(run.results.trajectories, p, steps, tr.n_vehicles)
                  for p in order}
        vehicles = run.controlled & recorded if controlled != "none" else recorded
        if not vehicles.any():
            vehicles = run.controlled.copy()
        for policy in order:
            row, table, pooled = compare.measures(arrays[policy], arrays[HUMAN], tr.length,
                                                  vehicles, dt, config.metrics.ttc_threshold,
                                                  recorded)
            label = "human" if policy == HUMAN else policy
            rows.append({"scene": scene.name, "policy": label, **row})
            table.insert(0, "policy", label)
            table.insert(0, "scene", scene.name)
            per_vehicle.append(table)
            for key, values in pooled.items():
                samples.setdefault(label, {}).setdefault(key, []).append(values)
        series[scene.name] = time_series(arrays, vehicles, tr.length, dt, order)
        records.append(scene_record(run))
        write_scene_files(out, scene, config)
    table = pd.DataFrame(rows, columns=list(compare.COLUMNS))
    pv = pd.concat(per_vehicle, ignore_index=True)
    if len(prepared) > 1:
        table = pd.concat([table, compare.total_rows(table, pv, samples)], ignore_index=True)
    write_text(out / "comparison.csv", table.to_csv(index=False))
    write_text(out / "comparison.md", compare.markdown(table))
    write_text(out / "per_vehicle.csv", pv.to_csv(index=False))
    from ..viz.realtraffic import render

    figures = render(series, samples, out / "figures")
    meta = {"cegt_version": version(), "seconds": round(time.perf_counter() - started, 3),
            "arguments": arguments or {}, "scenes": records}
    write_text(out / "run.json", json.dumps(meta, indent=2, default=str) + "\n")
    from ..viz.realtraffic import page

    page(table, figures, meta, out / "compare-human.html")
    files = [p for p in out.rglob("*") if p.is_file() and p.name != "manifest.json"
             and not p.name.startswith(".")]
    write_manifest(out, sorted(str(p.relative_to(out)) for p in files))
    return table


def write_scene_files(out: Path, scene: Scene, config: Config) -> None:
    (out / "mapping").mkdir(parents=True, exist_ok=True)
    (out / "configs").mkdir(parents=True, exist_ok=True)
    write_text(inside(out / "mapping", f"{scene.name}.csv"),
               scene.tracks.mapping.to_csv(index=False))
    write_text(inside(out / "configs", f"{scene.name}.toml"), dumps_toml(config, version()))


def time_series(arrays: dict, vehicles: np.ndarray, length: np.ndarray, dt: float,
                order: list[str]) -> dict:
    """What the time figures draw: for the controlled vehicle present longest, its speed and gap
    over time under each policy and as recorded, and the means over the compared vehicles."""
    steps = arrays[HUMAN]["present"].shape[0]
    count = np.where(vehicles, (arrays[HUMAN]["present"]).sum(axis=0), -1)
    k = int(np.argmax(count))
    out = {"t": np.arange(steps) * dt, "vehicle": k + 1, "speed": {}, "gap": {},
           "mean_speed": {}, "mean_gap": {}}
    for policy in order:
        a = arrays[policy]
        kin = compare.kinematics(a["x"], a["v"], a["lane"], a["present"], length)
        label = "human" if policy == HUMAN else policy
        mask = a["present"] & vehicles[None, :]
        out["speed"][label] = np.where(a["present"][:, k], a["v"][:, k], np.nan)
        out["gap"][label] = np.where(a["present"][:, k], kin["gap"][:, k], np.nan)
        with warnings.catch_warnings():  # a step where no compared vehicle is present
            warnings.simplefilter("ignore", RuntimeWarning)
            out["mean_speed"][label] = np.nanmean(np.where(mask, a["v"], np.nan), axis=1)
            out["mean_gap"][label] = np.nanmean(np.where(mask, kin["gap"], np.nan), axis=1)
    return out
