"""`cegt sensitivity`: one-at-a-time sweeps and two-parameter grids over any configuration field.

A sweep is a grid of points (one value per swept field, or a value pair for a grid) times the
requested scenarios. Every point runs every requested policy on the same seed and run indices, so
neighbouring points face identical initial states and identical random streams (common random
numbers): what differs between them is the parameter, not the noise.

Each point is one `Experiment` saved under `DIR/data/SCENARIO/NAME=VALUE[,NAME=VALUE]/` as soon as
it finishes, and a rerun skips every point whose folder is complete (same rule as `cegt paper`:
`paper.is_complete`). A point folder keeps the per-run and per-vehicle tables and, of the
trajectories, only step 0 (the initial states, so the common random numbers can be checked); the
full trajectories of a sweep would take gigabytes.

Outputs of DIR:
  sensitivity.json       the sweep's parameters
  sensitivity.csv|md     mean and 95 % bootstrap CI per scenario, point, policy and metric
  rankings.csv           per point: CEGT against each other policy, paired one-sided Wilcoxon
                         test in the direction the paper claims
  figures/*.png          metric against parameter (1-D) or heatmaps (2-D)
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, get_type_hints

import numpy as np
import pandas as pd

from ..api import simulate
from ..config import SECTIONS, ConfigError, parse_override
from ..results import Results, load_results, version, write_text
from .paper import Experiment, check_configs, pending, run_points
from .reproduction import bootstrap_ci, wilcoxon_p

DEFAULT_STEPS = 5
METRICS = ("collisions", "mean_speed", "total_reward", "time_ttc_below_4s")
METRIC_LABELS = {"collisions": "collisions per run", "mean_speed": "mean speed (m/s)",
                 "total_reward": "total reward", "time_ttc_below_4s": "time below 4 s TTC (s)"}
# The direction in which the paper says CEGT beats the other policies.
PAPER_DIRECTION = {"collisions": "less", "mean_speed": "greater", "total_reward": "greater",
                   "time_ttc_below_4s": "less"}
INFO_FILE = "sensitivity.json"


@dataclass(frozen=True)
class Param:
    """One swept configuration field and its values."""

    key: str  # section.field
    values: tuple[float, ...]
    integer: bool = False
    log: bool = False  # values evenly spaced in log (figures draw a log axis)

    def text(self, value: float) -> str:
        return str(int(value)) if self.integer else f"{value:.6g}"


def parse_param(text: str) -> Param:
    """'section.field=LOW:HIGH[:STEPS[:log]]' -> Param, or ConfigError naming what is wrong.

    STEPS values from LOW to HIGH, evenly spaced (`log`: evenly spaced logarithms, LOW > 0)."""
    if "=" not in text:
        raise ConfigError(f"--param {text!r}: must be section.field=LOW:HIGH[:STEPS[:log]]")
    key, spec = (part.strip() for part in text.split("=", 1))
    try:
        section, name, _ = parse_override(f"{key}=0")
    except ConfigError as err:
        raise ConfigError(str(err).replace("--set", "--param", 1)) from None
    tp = get_type_hints(SECTIONS[section])[name]
    if tp not in (int, float):
        raise ConfigError(f"--param {key}: not a numeric field; only numbers can be swept")
    parts = spec.split(":")
    log = len(parts) == 4 and parts[3].strip() == "log"
    if len(parts) not in (2, 3) and not log:
        raise ConfigError(f"--param {text!r}: the range must be LOW:HIGH, LOW:HIGH:STEPS or "
                          "LOW:HIGH:STEPS:log")
    try:
        low, high = float(parts[0]), float(parts[1])
    except ValueError:
        raise ConfigError(f"--param {text!r}: LOW and HIGH must be numbers") from None
    if not (math.isfinite(low) and math.isfinite(high)):
        raise ConfigError(f"--param {text!r}: LOW and HIGH must be finite")
    try:
        steps = int(parts[2]) if len(parts) >= 3 else DEFAULT_STEPS
    except ValueError:
        raise ConfigError(f"--param {text!r}: STEPS must be an integer") from None
    if steps < 2 or steps > 101:
        raise ConfigError(f"--param {text!r}: STEPS = {steps}: must be in 2..101")
    if not low < high:
        raise ConfigError(f"--param {text!r}: LOW = {low:g} must be < HIGH = {high:g}")
    if log and not low > 0:
        raise ConfigError(f"--param {text!r}: a log range needs LOW > 0")
    integer = tp is int
    grid = np.geomspace(low, high, steps) if log else np.linspace(low, high, steps)
    values = tuple(dict.fromkeys(int(round(v)) if integer else float(f"{v:.6g}") for v in grid))
    return Param(f"{section}.{name}", values, integer, log)


@dataclass(frozen=True)
class Sweep:
    """A sweep: one or two parameters, scenarios, policies, runs, seed, fixed overrides."""

    params: tuple[Param, ...]
    scenarios: tuple[str, ...]
    policies: tuple[str, ...]
    runs: int
    seed: int = 0
    duration: float | None = None
    overrides: tuple[str, ...] = ()

    def points(self) -> list[tuple[float, ...]]:
        """Every value combination, the first parameter varying slowest."""
        if len(self.params) == 1:
            return [(v,) for v in self.params[0].values]
        return [(a, b) for a in self.params[0].values for b in self.params[1].values]

    def point_name(self, point: tuple[float, ...]) -> str:
        return ",".join(f"{p.key}={p.text(v)}" for p, v in zip(self.params, point, strict=True))

    def experiment(self, scenario: str, point: tuple[float, ...]) -> Experiment:
        sets = tuple(f"{p.key}={p.text(v)}" for p, v in zip(self.params, point, strict=True))
        return Experiment(f"{scenario_label(scenario)}/{self.point_name(point)}", scenario,
                          self.policies, self.runs, self.overrides + sets, self.duration,
                          f"{scenario} at {self.point_name(point)}")

    def experiments(self) -> list[Experiment]:
        return [self.experiment(s, p) for s in self.scenarios for p in self.points()]

    def as_dict(self) -> dict:
        return {"params": {p.key: list(p.values) for p in self.params},
                "log": [p.key for p in self.params if p.log],
                "scenarios": list(self.scenarios), "policies": list(self.policies),
                "runs": self.runs, "seed": self.seed, "duration": self.duration,
                "overrides": list(self.overrides), "cegt_version": version()}


def scenario_label(scenario: str) -> str:
    """A folder name for a scenario: the preset name, or a TOML file's stem."""
    return Path(scenario).stem if scenario.endswith(".toml") else scenario


def make_sweep(params: list[str], scenarios: str, policies: str, runs: int, seed: int = 0,
               duration: float | None = None, overrides: list[str] = ()) -> Sweep:
    """Parse and validate a sweep; every point's configuration is checked before anything runs."""
    if len(params) not in (1, 2):
        raise ConfigError(f"--param given {len(params)} times: give it once (a sweep) or twice "
                          "(a two-parameter grid)")
    parsed = tuple(parse_param(p) for p in params)
    if len(parsed) == 2 and parsed[0].key == parsed[1].key:
        raise ConfigError(f"--param {parsed[0].key} is given twice")
    for text in overrides:
        section, name, _ = parse_override(text)
        if any(p.key == f"{section}.{name}" for p in parsed):
            raise ConfigError(f"--set {section}.{name}: is also swept by --param")
    names = tuple(s.strip() for s in scenarios.split(",") if s.strip())
    if not names:
        raise ConfigError(f"--scenario {scenarios!r}: name at least one scenario")
    if len({scenario_label(s) for s in names}) != len(names):
        raise ConfigError(f"--scenario {scenarios!r}: a scenario is named twice")
    pols = tuple(p.strip() for p in policies.split(",") if p.strip())
    sweep = Sweep(parsed, names, pols, runs, seed, duration, tuple(overrides))
    check_configs(sweep.experiments(), seed)
    return sweep


# ---------------------------------------------------------------- running


def run_point(exp: Experiment, seed: int, folder: Path) -> str:
    """Simulate one point and save it without the bulk of the trajectories (runs in a worker)."""
    res = simulate(exp.config(seed))
    traj = res.trajectories
    slim = Results(config=res.config, trajectories=traj[traj.step == 0].reset_index(drop=True),
                   runs=res.runs, vehicles=res.vehicles, steps=res.steps.iloc[0:0],
                   version=res.version)
    slim.save(folder)
    return exp.name


def run_sweep(sweep: Sweep, out: Path, workers: int = 1, scheduler: str | None = None,
              on_done: Callable[[Experiment, bool], None] | None = None) -> dict[str, Results]:
    """Run the points that are not complete yet, each saved as it finishes; load every point."""
    data_dir = out / "data"
    data_dir.mkdir(parents=True, exist_ok=True)
    write_text(out / INFO_FILE, json.dumps(sweep.as_dict(), indent=2, sort_keys=True) + "\n")
    experiments = sweep.experiments()
    todo = pending(experiments, sweep.seed, data_dir, on_done)
    run_points(run_point, todo, sweep.seed, data_dir, workers, scheduler, on_done)
    return {e.name: load_results(data_dir / e.name) for e in experiments}


# ---------------------------------------------------------------- tables


def _seed(*parts) -> int:
    return zlib.crc32("|".join(map(str, parts)).encode())


def summary_table(sweep: Sweep, data: dict[str, Results]) -> pd.DataFrame:
    """One row per (scenario, point, policy): mean and 95 % bootstrap CI of every metric."""
    rows = []
    for scenario in sweep.scenarios:
        for point in sweep.points():
            exp = sweep.experiment(scenario, point)
            runs = data[exp.name].runs
            for policy in sweep.policies:
                r = runs[runs.policy == policy]
                row = {"scenario": scenario_label(scenario),
                       **{p.key: v for p, v in zip(sweep.params, point, strict=True)},
                       "policy": policy, "n": len(r)}
                for m in METRICS:
                    x = r[m].to_numpy(float)
                    lo, hi = bootstrap_ci(x, _seed(exp.name, policy, m))
                    row.update({m: float(x.mean()) if x.size else np.nan, f"{m}_ci_low": lo,
                                f"{m}_ci_high": hi})
                rows.append(row)
    return pd.DataFrame(rows)


def ranking_table(sweep: Sweep, data: dict[str, Results]) -> pd.DataFrame:
    """Per point: CEGT against every other requested policy, metric by metric (paired over runs),
    judged in the paper's direction (fewer collisions, higher speed and reward, less time below the
    TTC threshold): holds when the one-sided Wilcoxon p < 0.05."""
    if "cegt" not in sweep.policies:
        return pd.DataFrame()
    rows = []
    for scenario in sweep.scenarios:
        for point in sweep.points():
            exp = sweep.experiment(scenario, point)
            runs = data[exp.name].runs
            mine = runs[runs.policy == "cegt"].set_index("run")
            for other in (p for p in sweep.policies if p != "cegt"):
                theirs = runs[runs.policy == other].set_index("run")
                common = mine.index.intersection(theirs.index)
                for m in METRICS:
                    diff = (mine.loc[common, m] - theirs.loc[common, m]).to_numpy(float)
                    direction = PAPER_DIRECTION[m]
                    p_value = wilcoxon_p(diff, direction)
                    better = diff.mean() < 0 if direction == "less" else diff.mean() > 0
                    rows.append({"scenario": scenario_label(scenario),
                                 **{p.key: v for p, v in zip(sweep.params, point, strict=True)},
                                 "metric": m, "other": other, "claim": f"CEGT "
                                 f"{'<' if direction == 'less' else '>'} {other}",
                                 "mean_diff": float(diff.mean()), "p_value": p_value,
                                 "holds": bool(better and p_value < 0.05)})
    return pd.DataFrame(rows)


def to_markdown(sweep: Sweep, table: pd.DataFrame) -> str:
    keys = [p.key for p in sweep.params]
    head = ["scenario", *keys, "policy", *(METRIC_LABELS[m] for m in METRICS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in table.iterrows():
        cells = [r.scenario, *(f"{r[k]:.6g}" for k in keys), r.policy]
        cells += [f"{r[m]:.3g} ({r[m + '_ci_low']:.3g} to {r[m + '_ci_high']:.3g})"
                  for m in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", f"Mean over {sweep.runs} runs per point (common initial states at every point, "
              f"seed {sweep.seed}) and 95 % percentile bootstrap interval of the mean."]
    return "\n".join(lines) + "\n"


def write_outputs(sweep: Sweep, data: dict[str, Results], out: Path) -> list[Path]:
    """Tables and figures of a finished sweep (deterministic: a rerun writes the same bytes)."""
    # Here, not at the top: the spawned workers import this module for run_point, and matplotlib
    # (with viz) adds 1.5-2 s and 28 MB to each of them (2-core VM); only the parent draws.
    from ..viz.sensitivity import render_sweep

    table = summary_table(sweep, data)
    write_text(out / "sensitivity.csv", table.to_csv(index=False, float_format="%.6g",
                                                     lineterminator="\n"))
    write_text(out / "sensitivity.md", to_markdown(sweep, table))
    rankings = ranking_table(sweep, data)
    if not rankings.empty:
        write_text(out / "rankings.csv", rankings.to_csv(index=False, float_format="%.6g",
                                                         lineterminator="\n"))
    return render_sweep(sweep, table, out / "figures", {m: METRIC_LABELS[m] for m in METRICS},
                        {s: scenario_label(s) for s in sweep.scenarios})


# ---------------------------------------------------------------- ranking many sweeps


def rank_sweeps(folders: list[Path], policy: str = "cegt") -> pd.DataFrame:
    """A ranked sensitivity table from several one-parameter sweep folders.

    For each swept field, per scenario: the range of `policy`'s mean collisions and mean speed over
    the sweep, and how many of the paper's rankings (rankings.csv) change verdict along it. The
    `effect` that orders the rows puts both on the scales of the calibration objective: the spread
    (largest minus smallest point mean) of mean collisions divided by the reproduction tolerance
    max(0.25 K*, 0.25) (K* = 1.5 for case1, 0.4 for case2, presets named case1* / case2*), plus
    the spread of mean speed in m/s, summed over scenarios.
    """
    targets = {"case1": 1.5, "case2": 0.4}
    rows = []
    for folder in folders:
        folder = Path(folder)
        info = json.loads((folder / INFO_FILE).read_text(encoding="utf-8"))
        if len(info["params"]) != 1:
            continue
        key, values = next(iter(info["params"].items()))
        table = pd.read_csv(folder / "sensitivity.csv")
        mine = table[table.policy == policy]
        row = {"parameter": key, "swept": f"{min(values):g} .. {max(values):g}", "effect": 0.0}
        for scenario, part in mine.groupby("scenario", sort=True):
            target = next((v for k, v in targets.items() if str(scenario).startswith(k)), 1.0)
            c_lo, c_hi = part.collisions.min(), part.collisions.max()
            s_lo, s_hi = part.mean_speed.min(), part.mean_speed.max()
            row[f"{scenario} collisions"] = f"{c_lo:.2f} .. {c_hi:.2f}"
            row[f"{scenario} speed (m/s)"] = f"{s_lo:.1f} .. {s_hi:.1f}"
            row["effect"] += (c_hi - c_lo) / max(0.25 * target, 0.25) + (s_hi - s_lo)
        rankings_path = folder / "rankings.csv"
        if rankings_path.is_file():
            r = pd.read_csv(rankings_path)
            groups = r.groupby(["scenario", "metric", "other"]).holds
            row["rankings held (of all point-claims)"] = f"{int(r.holds.sum())}/{len(r)}"
            row["claims that flip"] = int((groups.nunique() > 1).sum())
        rows.append(row)
    ranked = pd.DataFrame(rows)
    if ranked.empty:
        return ranked
    ranked = ranked.sort_values(["effect", "parameter"], ascending=[False, True])
    ranked["effect"] = ranked["effect"].round(2)
    return ranked.reset_index(drop=True)


def ranked_markdown(ranked: pd.DataFrame) -> str:
    cols = list(ranked.columns)
    lines = ["| rank | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
    for i, (_, r) in enumerate(ranked.iterrows(), 1):
        lines.append(f"| {i} | " + " | ".join(str(r[c]) for c in cols) + " |")
    return "\n".join(lines) + "\n"
