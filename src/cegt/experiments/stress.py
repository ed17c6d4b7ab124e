"""`cegt stress`: every dynamic scene x policy x parameter level, on common random numbers.

The safety benchmark of docs/stress.md. A *scene* is a preset (cutin, braking, stopgo, lanedrop,
the calm case1 and case2, and the highway and ring with human drivers at an AV share) and one
parameter swept over levels; a *policy* is a built-in driver or a *variant*: a built-in with
configuration overrides (`VARIANTS`, e.g. CEGT with a predictive trial scoring). Every cell
(scene, level, policy) runs the same seed and run indices, so the initial states, the driver
assignment and the scripted vehicle are the same for every policy (common random numbers).

Per run, over the vehicles the scene measures (every vehicle but the scripted ones, whose
behaviour is given, e.g. the lane end's standing obstacle):
  collisions      collision events of the run (eq. 31-32; a hit on a scripted vehicle counts)
  min_ttc         s, the least TTC (eq. 30) of a measured vehicle, capped at TTC_CAP
  ttc_below_4s    s per measured vehicle with its TTC below metrics.ttc_threshold
  decel_demand    m/s^2, the peak deceleration needed to avoid a crash, DRAC = (v - v_l)^2 / (2 s)
                  over closing pairs with a positive gap s (Cooper 1977's deceleration rate),
                  capped at DRAC_CAP (near contact it grows without bound)
  string_ratio    speed range of the PLATOON-th measured follower in the scripted leader's lane
                  over the leader's own range, both after scripted.start (< 1: the wave shrinks
                  along the platoon, string stable); NaN in scenes without a scripted leader
  throughput      veh/h of measured vehicles crossing a section: the lane's end (lanedrop), the
                  front-most measured start (open roads) or the ring's seam (ring)

Outputs of DIR:
  stress.json             the study (scenes, levels, policies, variants, runs, seed, version)
  configs/SCENE.toml      each scene's resolved configuration at its first level
  data/SCENE/LEVEL/POLICY one cell: its config.toml, measures.parquet (per run), manifest.json,
                          written last; a rerun skips every complete cell
  stress_runs.parquet|csv the per-run measures of every cell
  stress.parquet|csv      mean and 95 % bootstrap CI per scene, level, policy and metric
  figures/METRIC.png|pdf  one panel per scene, policies as lines with CI bands over the level
  stress.html             the page, opening with a summary
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

from ..config import Config, ConfigError, dumps_toml, parse_override
from ..policies.mixed import assignment, drivers_of, make_policy
from ..results import atomic_write, inside, version, write_manifest, write_text
from ..simulate import simulate_batch
from .paper import Experiment, check_configs, is_complete, run_points
from .reproduction import bootstrap_ci

TTC_CAP = 20.0  # s: a run whose vehicles never close on a leader counts this min TTC
DRAC_CAP = 20.0  # m/s^2: beyond any car's braking (a crash either way); contact would give inf
PLATOON = 10  # the follower whose speed range the string-stability ratio compares
METRICS = ("collisions", "min_ttc", "ttc_below_4s", "decel_demand", "string_ratio", "throughput")
METRIC_LABELS = {"collisions": "collision events per run", "min_ttc": "minimum TTC (s)",
                 "ttc_below_4s": "time below 4 s TTC per vehicle (s)",
                 "decel_demand": "peak deceleration demand DRAC (m/s²)",
                 "string_ratio": "string-stability ratio of speed ranges",
                 "throughput": "throughput (veh/h)"}
MEASURES = "measures.parquet"
INFO_FILE = "stress.json"
TRAJECTORY_CELLS = 2_000_000  # vehicle-steps of trajectories held at once (~400 MB; runs chunked)


@dataclass(frozen=True)
class SceneSpec:
    """A scene of the benchmark: a preset, the swept field and its levels, fixed overrides."""

    preset: str
    parameter: str
    levels: tuple[float, ...]
    quick_levels: tuple[float, ...]
    overrides: tuple[str, ...] = ()
    what: str = ""


MIX = ("drivers.background=human", "vehicles.n_vehicles=30")
SCENES: dict[str, SceneSpec] = {
    "case1": SceneSpec("case1", "rewards.collision_penalty", (-100.0,), (-100.0,),
                       what="the paper's Case 1, calm reference"),
    "case2": SceneSpec("case2", "rewards.collision_penalty", (-100.0,), (-100.0,),
                       what="the paper's Case 2, calm reference"),
    "cutin": SceneSpec("cutin", "scripted.time_gap", (0.5, 1.0, 2.0), (0.5, 1.0),
                       what="cut-in time gap (s)"),
    "braking": SceneSpec("braking", "scripted.deceleration", (4.0, 6.0, 8.0), (4.0, 8.0),
                         what="leader deceleration (m/s²)"),
    "stopgo": SceneSpec("stopgo", "scripted.amplitude", (2.0, 4.0), (4.0,),
                        what="leader speed amplitude (m/s)"),
    "lanedrop": SceneSpec("lanedrop", "vehicles.density", (15.0, 25.0), (25.0,),
                          what="density (veh/km/lane)"),
    "highway-mix": SceneSpec("highway", "drivers.share", (0.0, 0.5, 1.0), (0.0, 1.0), MIX,
                             what="AV share among humans"),
    "ring-mix": SceneSpec("ring", "drivers.share", (0.0, 0.5, 1.0), (0.0, 1.0),
                          MIX + ("road.length=500.0",),
                          what="AV share among humans (ring)"),
}
# Policy variants: a built-in driver with configuration overrides. The predictive ones need the
# `[prediction]` section (prediction.model, prediction.steps); without it they are left out of
# the default list and named as unavailable.
VARIANTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "cegt+ca": ("cegt", ("prediction.model=constant_acceleration", "prediction.steps=10")),
    "cegt+idm": ("cegt", ("prediction.model=idm", "prediction.steps=10")),
    "egt+ca": ("egt", ("prediction.model=constant_acceleration", "prediction.steps=10")),
}
BASE_POLICIES = ("cegt", "egt", "nash", "stackelberg", "idm", "human")
DEFAULT_RUNS, QUICK_RUNS = 100, 4
QUICK_DURATION = 4.0  # s


def variant_available(overrides: tuple[str, ...]) -> str | None:
    """None if every override names an existing field, else why not."""
    for text in overrides:
        try:
            parse_override(text)
        except ConfigError as err:
            return str(err)
    return None


def parse_variant(text: str) -> tuple[str, tuple[str, tuple[str, ...]]]:
    """'NAME=BASE,section.field=value,...' -> (NAME, (BASE, overrides))."""
    name, sep, rest = text.partition("=")
    parts = [p.strip() for p in rest.split(",") if p.strip()]
    if not sep or not name.strip() or not parts:
        raise ConfigError(f"--variant {text!r}: must be NAME=POLICY,section.field=value,...")
    return name.strip(), (parts[0], tuple(parts[1:]))


@dataclass(frozen=True)
class Study:
    scenes: tuple[str, ...]
    policies: tuple[str, ...]
    runs: int
    seed: int = 0
    quick: bool = False
    duration: float | None = None
    variants: dict = field(default_factory=dict)
    levels: dict = field(default_factory=dict)  # scene -> levels (default: the scene's)

    def policy_of(self, label: str) -> tuple[str, tuple[str, ...]]:
        return self.variants[label] if label in self.variants else (label, ())

    def experiments(self) -> list[Experiment]:
        out = []
        for scene in self.scenes:
            spec = SCENES[scene]
            for level in self.levels[scene]:
                for label in self.policies:
                    base, extra = self.policy_of(label)
                    out.append(Experiment(
                        f"{scene}/{level:g}/{label}", spec.preset, (base,), self.runs,
                        spec.overrides + (f"{spec.parameter}={level!r}",) + extra,
                        self.duration, f"scene {scene} at {spec.parameter} = {level:g}, {label}"))
        return out

    def as_dict(self) -> dict:
        return {"scenes": list(self.scenes), "policies": list(self.policies), "runs": self.runs,
                "seed": self.seed, "quick": self.quick, "duration": self.duration,
                "levels": {k: list(v) for k, v in self.levels.items()},
                "parameters": {k: SCENES[k].parameter for k in self.scenes},
                "variants": {k: [b, list(o)] for k, (b, o) in self.variants.items()},
                "unavailable": unavailable(self.variants), "cegt_version": version()}


def unavailable(variants: dict) -> dict[str, str]:
    return {k: why for k, (_, o) in {**VARIANTS, **variants}.items()
            if (why := variant_available(o)) is not None}


def make_study(scenes: str | None = None, policies: str | None = None, runs: int | None = None,
               seed: int = 0, quick: bool = False, duration: float | None = None,
               variants: list[str] = ()) -> Study:
    """Parse and validate a study; every cell's configuration is resolved before anything runs.

    ConfigError (one line) for an unknown scene or policy, a variant whose fields do not exist,
    or a configuration a scene cannot take."""
    extra = dict(parse_variant(v) for v in variants)
    table = {**{k: v for k, v in VARIANTS.items() if variant_available(v[1]) is None}, **extra}
    names = tuple(s.strip() for s in scenes.split(",") if s.strip()) if scenes else tuple(SCENES)
    for name in names:
        if name not in SCENES:
            raise ConfigError(f"--scenes {name}: unknown scene; allowed: {', '.join(SCENES)}")
    if not names:
        raise ConfigError("--scenes: name at least one scene")
    if policies:
        pols = tuple(p.strip() for p in policies.split(",") if p.strip())
        for p in pols:
            if p in VARIANTS and p not in table:
                raise ConfigError(f"--policy {p}: variant not available in this build "
                                  f"({variant_available(VARIANTS[p][1])})")
    else:
        pols = BASE_POLICIES + tuple(table)
    if not pols or len(set(pols)) != len(pols):
        raise ConfigError(f"--policy {policies}: name each policy once, at least one")
    for k, (_, overrides) in extra.items():
        why = variant_available(overrides)
        if why is not None:
            raise ConfigError(f"--variant {k}: {why}")
    levels = {s: SCENES[s].quick_levels if quick else SCENES[s].levels for s in names}
    study = Study(names, pols, runs or (QUICK_RUNS if quick else DEFAULT_RUNS), seed, quick,
                  QUICK_DURATION if quick and duration is None else duration,
                  {k: v for k, v in table.items() if k in pols}, levels)
    check_configs(study.experiments(), seed)
    return study


# ---------------------------------------------------------------- one cell


def _measured(config: Config, policy: str, seed: int, runs: np.ndarray) -> np.ndarray:
    """bool (runs, vehicles): the vehicles measured (not driven by the scripted driver)."""
    from ..config import mixes

    n = config.vehicles.n_vehicles
    if not mixes(config):
        return np.full((len(runs), n), policy != "scripted")
    names = drivers_of(config, policy)
    codes = assignment(config, policy, seed, runs)
    return np.array([name != "scripted" for name in names])[codes]


def batch_measures(config: Config, batch, measured: np.ndarray) -> dict[str, np.ndarray]:
    """The measures (module docstring) of each run of one batch, (runs,) arrays."""
    tr, vs, rs = batch.trajectories, batch.vehicle_summary, batch.run_summary
    v, x, gap, ttc, lane = tr["v"], tr["x"], tr["gap"], tr["ttc"], tr["lane"]  # (T+1, runs, n)
    dt, b = config.dynamics.dt, measured.shape[0]
    min_ttc = np.where(measured, vs["min_ttc"], np.inf).min(axis=1)
    below = np.where(measured, vs["time_ttc_below_4s"], 0.0).sum(axis=1) / \
        np.maximum(measured.sum(axis=1), 1)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        closing = np.where(np.isfinite(ttc) & (ttc > 0), gap / ttc, 0.0)
        drac = np.where((gap > 0) & np.isfinite(gap) & measured[None], closing ** 2 / (2 * gap),
                        0.0)
    decel = np.minimum(np.nanmax(np.where(np.isnan(drac), 0.0, drac), axis=(0, 2)), DRAC_CAP)
    scripted = ~measured
    string = np.full(b, np.nan)
    if config.scripted.profile in ("brake", "oscillate") and scripted.any():
        after = np.arange(v.shape[0]) * dt >= config.scripted.start
        for r in range(b):
            lead = np.flatnonzero(scripted[r])
            if lead.size != 1:
                continue
            k = lead[0]
            same = np.flatnonzero(measured[r] & (lane[0, r] == lane[0, r, k]) & (x[0, r] < x[0, r, k]))
            if same.size == 0:
                continue
            behind = same[np.argsort(-x[0, r, same], kind="stable")]
            f = behind[min(PLATOON, behind.size) - 1]
            span_lead = np.ptp(v[after, r, k])
            string[r] = np.ptp(v[after, r, f]) / span_lead if span_lead > 0 else np.nan
    if config.road.periodic:
        wraps = np.floor(x[-1] / config.road.length) - np.floor(x[0] / config.road.length)
        crossings = np.where(measured, wraps, 0.0).sum(axis=1)
    else:
        if config.scene.obstacle:
            section = x[0, :, config.scene.obstacle - 1]
        else:
            section = np.where(measured, x[0], -np.inf).max(axis=1)
        crossed = (x[0] < section[:, None]) & (x[-1] >= section[:, None]) & measured
        crossings = crossed.sum(axis=1)
    duration = (v.shape[0] - 1) * dt
    return {"collisions": rs["collisions"].astype(float), "min_ttc": np.minimum(min_ttc, TTC_CAP),
            "ttc_below_4s": below, "decel_demand": decel, "string_ratio": string,
            "throughput": crossings * 3600.0 / duration}


def cell_measures(config: Config, policy: str | None = None) -> pd.DataFrame:
    """Simulate one cell (every run of `config`, its one policy) and return its per-run measures.

    Runs are simulated in chunks (a run depends only on (configuration, seed, run)), so the
    trajectories held at once stay under TRAJECTORY_CELLS vehicle-steps."""
    import dataclasses

    policy = policy or config.run.policies[0]
    config = dataclasses.replace(config, run=dataclasses.replace(config.run, record_every=1))
    seed, n = config.run.seed, config.vehicles.n_vehicles
    chunk = max(1, TRAJECTORY_CELLS // (n * (config.n_steps + 1)))
    ids = np.arange(config.run.runs, dtype=np.int64)
    driver = make_policy(policy, config)
    parts = []
    for start in range(0, ids.size, chunk):
        runs = ids[start:start + chunk]
        batch = simulate_batch(config, driver, seed, runs)
        try:
            m = batch_measures(config, batch, _measured(config, policy, seed, runs))
        finally:
            batch.release()
        parts.append(pd.DataFrame({"run": runs, **m}))
    return pd.concat(parts, ignore_index=True)


def run_cell(exp: Experiment, seed: int, folder: Path) -> str:
    """One cell: simulate, then write measures, config and (last) the manifest."""
    config = exp.config(seed)
    table = cell_measures(config)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "manifest.json").unlink(missing_ok=True)
    write_text(folder / "config.toml", dumps_toml(config, version()))
    atomic_write(folder / MEASURES, lambda p: table.to_parquet(p, index=False))
    write_manifest(folder, ["config.toml", MEASURES])
    return exp.name


def cell_complete(exp: Experiment, seed: int, folder: Path) -> bool:
    return (folder / MEASURES).is_file() and is_complete(folder, exp.config(seed))


def run_study(study: Study, out: Path, workers: int = 1, scheduler: str | None = None,
              on_done: Callable[[Experiment, bool], None] | None = None) -> pd.DataFrame:
    """Run the cells that are not complete yet, each saved as it finishes; the per-run table."""
    data_dir = out / "data"
    experiments = study.experiments()
    for e in experiments:
        inside(data_dir, e.name)
    todo = []
    for e in experiments:
        if cell_complete(e, study.seed, data_dir / e.name):
            if on_done is not None:
                on_done(e, True)
        else:
            todo.append(e)
    todo.sort(key=lambda e: -e.size)  # the long cells first, so none ends up last on a worker
    run_points(run_cell, todo, study.seed, data_dir, workers, scheduler, on_done)
    return per_run_table(study, data_dir)


def per_run_table(study: Study, data_dir: Path) -> pd.DataFrame:
    frames = []
    for e in study.experiments():
        scene, level, label = e.name.split("/")
        t = pd.read_parquet(data_dir / e.name / MEASURES)
        t.insert(0, "policy", label)
        t.insert(0, "level", float(level))
        t.insert(0, "parameter", SCENES[scene].parameter)
        t.insert(0, "scene", scene)
        frames.append(t)
    return pd.concat(frames, ignore_index=True)


def summary_table(runs: pd.DataFrame) -> pd.DataFrame:
    """Mean and 95 % percentile-bootstrap CI over runs per scene, level, policy and metric."""
    rows = []
    for (scene, level, policy), g in runs.groupby(["scene", "level", "policy"], sort=False):
        for metric in METRICS:
            values = g[metric].to_numpy(dtype=float)
            values = values[np.isfinite(values)]
            low, high = bootstrap_ci(values, zlib.crc32(f"{scene}/{level:g}/{policy}/{metric}"
                                                        .encode()))
            rows.append({"scene": scene, "parameter": g.parameter.iloc[0], "level": level,
                         "policy": policy, "metric": metric,
                         "mean": float(values.mean()) if values.size else np.nan,
                         "ci_low": low, "ci_high": high, "runs": int(values.size)})
    return pd.DataFrame(rows)


def findings(table: pd.DataFrame, study: Study) -> list[str]:
    """Plain sentences for the page's summary: per scene, at its level with the most collisions
    (mean over policies), the policies from fewest to most collisions, and the least min TTC."""
    out = []
    for scene in study.scenes:
        part = table[(table.scene == scene) & (table.metric == "collisions")]
        if part.empty:
            continue
        level = part.groupby("level")["mean"].mean().idxmax()
        at = part[part.level == level].sort_values("mean", kind="stable")
        ttc = table[(table.scene == scene) & (table.metric == "min_ttc")
                    & (table.level == level)].set_index("policy")["mean"]
        where = f"{scene} at {SCENES[scene].parameter} = {level:g}"
        if not (at["mean"] > 0).any():
            worst = ttc.idxmin()
            out.append(f"{where}: no collisions for any policy; least minimum TTC {worst} "
                       f"({ttc[worst]:.3g} s), most {ttc.idxmax()} ({ttc.max():.3g} s).")
            continue
        ranked = ", ".join(f"{p} {m:.3g}" for p, m in zip(at.policy, at["mean"], strict=True))
        out.append(f"{where}: collisions per run {ranked}.")
    return out


def ordered(table: pd.DataFrame, study: Study) -> pd.DataFrame:
    """Rows in the study's order: scene, level (ascending), policy."""
    key = {"scene": {s: k for k, s in enumerate(study.scenes)},
           "policy": {p: k for k, p in enumerate(study.policies)},
           "metric": {m: k for k, m in enumerate(METRICS)}}
    return table.sort_values(["scene", "level", "policy"] + (["metric"] if "metric" in table
                                                              else ["run"]),
                             key=lambda c: c.map(key[c.name]) if c.name in key else c,
                             kind="stable").reset_index(drop=True)


def write_outputs(study: Study, runs: pd.DataFrame, out: Path) -> list[Path]:
    """Tables, configurations, figures and the page (no simulation); returns the figure files."""
    from ..viz.stress import render, write_page  # only the parent draws (see density.py)

    runs = ordered(runs, study)
    table = ordered(summary_table(runs), study)
    write_text(out / INFO_FILE, json.dumps(study.as_dict(), indent=2, sort_keys=True) + "\n")
    (out / "configs").mkdir(parents=True, exist_ok=True)
    for scene in study.scenes:
        first = next(e for e in study.experiments() if e.name.startswith(scene + "/"))
        write_text(out / "configs" / f"{scene}.toml", dumps_toml(first.config(study.seed),
                                                                 version()))
    for name, frame in (("stress_runs", runs), ("stress", table)):
        atomic_write(out / f"{name}.parquet", lambda p, f=frame: f.to_parquet(p, index=False))
        write_text(out / f"{name}.csv", frame.to_csv(index=False))
    labels = {s: s for s in study.scenes}
    params = {s: SCENES[s].what if len(study.levels[s]) > 1 else "one level (calm reference)"
              for s in study.scenes}
    figures = render(table, study.scenes, study.policies, out / "figures", METRICS,
                     METRIC_LABELS, labels, params)
    write_page(out / "stress.html", table, findings(table, study), figures, study.as_dict(),
               METRICS, METRIC_LABELS)
    return figures

