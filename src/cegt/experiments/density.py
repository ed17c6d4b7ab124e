"""`cegt density`: each policy's fundamental diagram on the ring road.

On a ring (the `ring` preset, road.periodic) no vehicle enters or leaves, so the density k
(vehicles per km per lane) is fixed for the whole run; the study runs every policy at each density
on the same seed and run indices. A ring of N vehicles on n lanes at density k has circumference
L = 1000 N / (n k) (`config.ring_length`), so N is held fixed (20 per lane unless
`--set vehicles.n_vehicles=...`) and the ring shrinks as the density grows.

Per run and policy, over steps 1..T:
  mean_speed            m/s, the run's mean speed over vehicles and steps
  flow                  veh/h/lane, q = k v (3.6 k v with v in m/s): on a ring, flow is density
                        times the space-mean speed
  collisions_per_vkm    collision events / vehicle-km driven (the odometer x, step 0 to T)
  ttc_below_4s          s per vehicle with its TTC below the 4 s threshold

Outputs of DIR:
  density.json          the study's parameters
  data/density=K/       one results folder per density (every policy); of the trajectories only
                        steps 0 and T (for the distance driven). A rerun skips every density whose
                        folder is complete (`paper.is_complete`).
  density.csv|md        mean and 95 % bootstrap CI over runs per density, policy and metric
  density_runs.csv      the per-run values behind them
  figures/              fundamental_diagram.png|pdf (flow against density), speed_density.png|pdf
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

from ..api import simulate
from ..config import ConfigError, driver_problem, parse_override, ring_length
from ..policies.registry import resolve as resolve_driver
from ..results import Results, load_results, version, write_text
from .paper import Experiment, check_configs, pending, run_points
from .reproduction import bootstrap_ci

SCENARIO = "ring"
PER_LANE = 20  # vehicles per lane when --set vehicles.n_vehicles is not given (the ring preset's)
DEFAULT_DURATION = 60.0  # s: long enough for the speed to reflect the density, not the start
MAX_POINTS = 200
METRICS = ("flow", "mean_speed", "collisions_per_vkm", "ttc_below_4s")
METRIC_LABELS = {"flow": "flow (veh/h/lane)", "mean_speed": "mean speed (m/s)",
                 "collisions_per_vkm": "collision events per vehicle-km",
                 "ttc_below_4s": "time below 4 s TTC per vehicle (s)"}
# Fields the study sets itself at every density (the ring rule ties road.length to the density).
OWN_FIELDS = {"road.length": "it follows from the density: 1000 n_vehicles / (n_lanes k)",
              "road.periodic": "the study runs on the ring", "road.n_lanes": "use --lanes",
              "vehicles.density": "use --densities",
              "vehicles.placement": "the study places vehicles by density"}
INFO_FILE = "density.json"


def parse_densities(text: str) -> tuple[float, ...]:
    """'LOW:HIGH:STEP' (HIGH included when on the grid) or 'K1,K2,...' in veh/km/lane."""
    text = text.strip()
    form = "must be LOW:HIGH:STEP or K1,K2,... (numbers, veh/km/lane)"
    parts = text.split(":") if ":" in text else [p for p in text.split(",") if p.strip()]
    if ":" in text and len(parts) != 3:
        raise ConfigError(f"--densities {text!r}: {form}")
    try:
        numbers = [float(p) for p in parts]
    except ValueError:
        raise ConfigError(f"--densities {text!r}: {form}") from None
    if not all(math.isfinite(v) for v in numbers):
        raise ConfigError(f"--densities {text!r}: every number must be finite")
    if ":" in text:
        low, high, step = numbers
        if not step > 0 or low > high:
            raise ConfigError(f"--densities {text!r}: need STEP > 0 and LOW <= HIGH")
        count = int(math.floor((high - low) / step + 1e-9)) + 1
        if count > MAX_POINTS:
            raise ConfigError(f"--densities {text!r}: {count} densities; at most {MAX_POINTS}")
        numbers = [float(f"{low + i * step:.10g}") for i in range(count)]
    if not numbers:
        raise ConfigError(f"--densities {text!r}: name at least one density")
    for k in numbers:
        if not k > 0:
            raise ConfigError(f"--densities {text!r}: density {k:g} must be > 0 veh/km/lane")
    if len(set(numbers)) != len(numbers):
        raise ConfigError(f"--densities {text!r}: a density is named twice")
    return tuple(numbers)


def label(k: float) -> str:
    return f"{k:g}"


@dataclass(frozen=True)
class Study:
    """Densities x policies on the ring, with runs, seed, duration and fixed overrides."""

    densities: tuple[float, ...]
    policies: tuple[str, ...]
    lanes: int
    n_vehicles: int
    runs: int
    seed: int = 0
    duration: float = DEFAULT_DURATION
    overrides: tuple[str, ...] = ()

    def experiment(self, k: float) -> Experiment:
        length = ring_length(self.n_vehicles, self.lanes, k)
        own = (f"road.n_lanes={self.lanes}", f"vehicles.n_vehicles={self.n_vehicles}",
               f"vehicles.density={k!r}", f"road.length={length!r}")
        return Experiment(f"density={label(k)}", SCENARIO, self.policies, self.runs,
                          self.overrides + own, self.duration,
                          f"ring at {label(k)} veh/km/lane ({length:.6g} m)")

    def experiments(self) -> list[Experiment]:
        return [self.experiment(k) for k in self.densities]

    def as_dict(self) -> dict:
        return {"densities": list(self.densities), "policies": list(self.policies),
                "lanes": self.lanes, "n_vehicles": self.n_vehicles, "runs": self.runs,
                "seed": self.seed, "duration": self.duration, "overrides": list(self.overrides),
                "cegt_version": version()}


def make_study(densities: str, policies: str, lanes: int, runs: int, seed: int = 0,
               duration: float | None = None, overrides: list[str] = ()) -> Study:
    """Parse and validate a study; every density's configuration is checked before anything runs.

    ConfigError (one line) for a malformed density list, an unknown or broken driver
    (registry.resolve), a field the study sets itself, or a density the vehicles cannot hold.
    """
    ks = parse_densities(densities)
    pols = tuple(p.strip() for p in policies.split(",") if p.strip())
    if not pols:
        raise ConfigError(f"--policy {policies!r}: name at least one policy")
    for name in pols:  # a built-in or a driver of one's own (docs/policies.md)
        problem = driver_problem(name)
        if problem is not None:
            raise ConfigError(f"--policy {name}: {problem}")
        resolve_driver(name)  # loaded now: a broken one is its one-line DriverError
    if len(set(pols)) != len(pols):
        raise ConfigError(f"--policy {policies}: a policy is named twice")
    n_vehicles = PER_LANE * lanes
    for text in overrides:
        section, name, value = parse_override(text)
        key = f"{section}.{name}"
        if key in OWN_FIELDS:
            raise ConfigError(f"--set {key}: set by the density study ({OWN_FIELDS[key]})")
        if key == "vehicles.n_vehicles":
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"--set {text}: vehicles.n_vehicles must be an integer >= 1")
            n_vehicles = value
    study = Study(ks, pols, lanes, n_vehicles, runs, seed,
                  DEFAULT_DURATION if duration is None else duration, tuple(overrides))
    check_configs(study.experiments(), seed)
    return study


# ---------------------------------------------------------------- running


def run_point(exp: Experiment, seed: int, folder: Path) -> str:
    """Simulate one density (every policy) and save it with the trajectories of steps 0 and T."""
    res = simulate(exp.config(seed))
    traj = res.trajectories
    ends = traj[(traj.step == 0) | (traj.step == traj.step.max())].reset_index(drop=True)
    Results(config=res.config, trajectories=ends, runs=res.runs, vehicles=res.vehicles,
            steps=res.steps, version=res.version).save(folder)
    return exp.name


def run_study(study: Study, out: Path, workers: int = 1, scheduler: str | None = None,
              on_done: Callable[[Experiment, bool], None] | None = None) -> dict[float, Results]:
    """Run the densities that are not complete yet, each saved as it finishes; load them all."""
    data_dir = out / "data"  # each density's folder is made when it is saved
    experiments = study.experiments()
    todo = pending(experiments, study.seed, data_dir, on_done)
    run_points(run_point, todo, study.seed, data_dir, workers, scheduler, on_done)
    return {k: load_results(data_dir / e.name) for k, e in zip(study.densities, experiments,
                                                                strict=True)}


# ---------------------------------------------------------------- measures and tables


def run_measures(k: float, res: Results) -> pd.DataFrame:
    """The study's measures of every (policy, run) at density k (veh/km/lane)."""
    traj = res.trajectories
    last = traj.step.max()
    key = ["policy", "run", "vehicle"]
    x0 = traj[traj.step == 0].set_index(key).x
    x1 = traj[traj.step == last].set_index(key).x
    vkm = ((x1 - x0) / 1000.0).groupby(level=["policy", "run"], observed=True).sum()
    per_vehicle = res.vehicles.groupby(["policy", "run"], observed=True).time_ttc_below_4s.mean()
    runs = res.runs.set_index(["policy", "run"])
    with np.errstate(invalid="ignore", divide="ignore"):
        out = pd.DataFrame({
            "density": k,
            "flow": 3.6 * k * runs.mean_speed,
            "mean_speed": runs.mean_speed,
            "collisions_per_vkm": runs.collisions / vkm.reindex(runs.index).where(lambda d: d > 0),
            "ttc_below_4s": per_vehicle.reindex(runs.index),
            "collisions": runs.collisions,
            "vehicle_km": vkm.reindex(runs.index),
        })
    out = out.reset_index()
    out["policy"] = out.policy.astype(str)
    return out[["density", "policy", "run"] + list(METRICS) + ["collisions", "vehicle_km"]]


def per_run_table(study: Study, data: dict[float, Results]) -> pd.DataFrame:
    return pd.concat([run_measures(k, data[k]) for k in study.densities], ignore_index=True)


def summary_table(runs: pd.DataFrame) -> pd.DataFrame:
    """Mean and 95 % percentile-bootstrap CI over runs per density, policy and metric."""
    rows = []
    for (k, policy), g in runs.groupby(["density", "policy"], sort=False):
        for metric in METRICS:
            values = g[metric].to_numpy(dtype=float)
            values = values[np.isfinite(values)]
            seed = zlib.crc32(f"{label(k)}/{policy}/{metric}".encode())
            low, high = bootstrap_ci(values, seed)
            rows.append({"density": k, "policy": policy, "metric": metric,
                         "mean": float(values.mean()) if values.size else np.nan,
                         "ci_low": low, "ci_high": high, "runs": int(values.size)})
    return pd.DataFrame(rows)


def to_markdown(table: pd.DataFrame, study: Study) -> str:
    """One table per metric: densities down, policies across, `mean [CI low, CI high]`."""
    lines = [f"# Density study on the ring road ({study.lanes} lanes, {study.n_vehicles} "
             f"vehicles, {study.duration:g} s, {study.runs} runs, seed {study.seed})", "",
             "Mean over runs and 95 % percentile-bootstrap interval. Flow q = k v (veh/h/lane) "
             "from the measured mean speed; collision events per vehicle-km driven; time below "
             "4 s TTC per vehicle.", ""]
    for metric in METRICS:
        part = table[table.metric == metric]
        lines += [f"## {METRIC_LABELS[metric]}", "",
                  "| density (veh/km/lane) | " + " | ".join(study.policies) + " |",
                  "| --- |" + " --- |" * len(study.policies)]
        for k in study.densities:
            cells = []
            for p in study.policies:
                row = part[(part.density == k) & (part.policy == p)]
                if row.empty or not np.isfinite(row["mean"].iloc[0]):
                    cells.append("n/a")
                else:
                    r = row.iloc[0]
                    cells.append(f"{r['mean']:.4g} [{r.ci_low:.4g}, {r.ci_high:.4g}]")
            lines.append(f"| {label(k)} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def write_outputs(study: Study, data: dict[float, Results], out: Path) -> list[Path]:
    """Tables and figures from the loaded densities (no simulation); returns the figure files."""
    # Here, not at the top: the spawned workers import this module for run_point, and matplotlib
    # (with viz) adds 1.5-2 s and 28 MB to each of them (2-core VM); only the parent draws.
    from ..viz.density import render

    runs = per_run_table(study, data)
    table = summary_table(runs)
    write_text(out / INFO_FILE, json.dumps(study.as_dict(), indent=2, sort_keys=True) + "\n")
    write_text(out / "density_runs.csv", runs.to_csv(index=False))
    write_text(out / "density.csv", table.to_csv(index=False))
    write_text(out / "density.md", to_markdown(table, study))
    return render(runs, study.policies, out / "figures", study.lanes, study.n_vehicles)
