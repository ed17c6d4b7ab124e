"""`cegt calibrate`: search the constants the paper leaves unstated for the region where CEGT
behaves as the paper reports.

What is searched (`SPACE`): the shared constants of the world (time step, speed and acceleration
limits, collision threshold and slowdown, lane-change duration) and of the CEGT/EGT game (reward
bases, look-ahead, causal mask, weight and sigmoid, imitation noise). The baselines' own sections
(nash, stackelberg, idm, mobil) stay at their documented defaults, and only CEGT is simulated: the
objective never sees a baseline.

The objective (docs/reproduction.md) is a sum of squared, tolerance-scaled misses over both cases,
c in {case1, case2}:

    J = sum_c [ ((K_c - K*_c) / max(0.25 K*_c, 0.25))^2        mean collisions, K* = 1.5, 0.4
              + (dist(V_c, [10, 15] m/s) / 1 m/s)^2             mean speed of AV 2-4
              + (max(0, B_c - 0.1) / 0.02)^2                    99th percentile of |C_i|
              + (dist(S_c, [1, 3] s) / 0.5 s)^2 ]               median causal settling time

where dist(x, [a, b]) is the distance from x to the interval (0 inside). A term of 1 is a miss by
one tolerance (for collisions: the reproduction table's tolerance), so J <= 1 means "within every
tolerance" only if at most one term is near its edge; `matches` counts the terms inside.

The search, deterministic for a given (budget, runs, seed, duration): evaluation 0 is the default
configuration; then a Latin hypercube of two thirds of the budget over `SPACE` (seeded with `seed`);
then a compass pattern search from the best point so far (poll +-step along every axis in the unit
cube, all poll points at once so they run in parallel; move to the best improving point, else halve
the step) until the budget is spent. Every evaluation uses the same seed and run indices (common
random numbers). Values are rounded to 4 significant digits before they are simulated, so the
preset holds exactly the values that were evaluated.

`--objective gaps` (`GAPS`) asks the other question of issue 15: is there a region where CEGT beats
EGT as the paper reports? It simulates CEGT and EGT on the same runs and adds to the eight terms
above the paper's gaps: EGT's mean collisions (2.8 in Case 1, 2.5 in Case 2, Fig. 9 and 17, same
tolerance rule) and, in Case 1, the reward gap (R_CEGT - R_EGT) / |R_EGT| against the paper's
93,359 / 57,848 - 1 = 0.614 (Fig. 8; tolerance 25 % of the ratio), with the reward taken without
A_causal (CEGT's realised reward includes it, EGT's does not, so the gap would move by its sum
whatever the behaviour). It searches `gaps_space()`: the constants above, beta up to 50 (R1), EGT's
fixed imitation rate (R4) and, as categories, the readings' switches of this version (R2, R3, R5
and the literal switches: penalty in trial scoring, consecutive pairs, bumper-gap distance, eq. 15
counting). A category is polled by trying each of its other options.

Resumable: every finished evaluation is written to DIR/evaluations.csv (rows in search order,
through an atomic rename); a rerun with the same settings replays the search, takes what the file
holds and computes only the rest, so it reaches the same final answer.
"""

from __future__ import annotations

import csv
import datetime
import io
import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..api import resolve_config, simulate
from ..config import Config, ConfigError, dumps_toml
from ..results import version, write_text
from .executor import map_tasks
from .reproduction import _av_speed, causal_bound, settling_time

CASES = ("case1", "case2")
TARGET_COLLISIONS = {"case1": 1.5, "case2": 0.4}
SPEED_RANGE = (10.0, 15.0)      # m/s, AV 2-4 under CEGT (Fig. 14, 19)
CAUSAL_BOUND = 0.1              # |C_i| (Fig. 7, 16)
SETTLING_RANGE = (1.0, 3.0)     # s (Fig. 7)
SCALE_SPEED = 1.0               # m/s
SCALE_BOUND = 0.02
SCALE_SETTLING = 0.5            # s
LHS_SHARE = 2 / 3
INITIAL_STEP = 0.25             # pattern-search step, in unit-cube coordinates
MIN_STEP = 1 / 256
SETTINGS_FILE = "calibration.json"
EVALUATIONS_FILE = "evaluations.csv"
BEST_FILE = "best.json"


@dataclass(frozen=True)
class Dim:
    """One searched field: its range and whether it is searched on a log scale."""

    key: str
    low: float
    high: float
    log: bool = False
    why: str = ""

    def value(self, u: float) -> float:
        if self.log:
            v = math.exp(math.log(self.low) + u * (math.log(self.high) - math.log(self.low)))
        else:
            v = self.low + u * (self.high - self.low)
        return round_sig(min(max(v, self.low), self.high))

    def unit(self, value: float) -> float:
        if self.log:
            u = (math.log(value) - math.log(self.low)) / (math.log(self.high) - math.log(self.low))
        else:
            u = (value - self.low) / (self.high - self.low)
        return min(max(u, 0.0), 1.0)


@dataclass(frozen=True)
class Choice:
    """One searched switch: a field with a few options (a reading of the paper), a category."""

    key: str
    options: tuple
    why: str = ""
    log = False

    def value(self, u: float):
        return self.options[min(int(u * len(self.options)), len(self.options) - 1)]

    def unit(self, value) -> float:
        return (self.options.index(value) + 0.5) / len(self.options)

    def parse(self, text: str):
        """The option written as `text` in evaluations.csv."""
        for option in self.options:
            if str(option) == text:
                return option
        raise ValueError(f"{self.key} = {text!r}: not one of {self.options}")


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    return repr(value)


SPACE: tuple[Dim, ...] = (
    Dim("rewards.safety_base", -2000.0, 2000.0, why="sign and size of R_safety (eq. 11)"),
    Dim("rewards.efficiency_base", 1.0, 100.0, True, "R_efficiency base (eq. 12)"),
    Dim("rewards.safety_horizon", 0.05, 2.0, True, "look-ahead of the predicted gap"),
    Dim("dynamics.dt", 0.05, 0.2, why="time step"),
    Dim("dynamics.a_min", -10.0, -0.5, why="strongest braking"),
    Dim("dynamics.a_max", 0.25, 6.0, True, "strongest acceleration"),
    Dim("dynamics.v_max", 20.0, 40.0, why="speed limit (>= the highest initial speed)"),
    Dim("collision.d_safe", 5.0, 15.0, why="collision threshold on |x_i - x_j| (eq. 32)"),
    Dim("collision.slowdown", 0.5, 1.0, why="speed factor after a collision"),
    Dim("lane_change.duration", 2.0, 8.14, why="duration of the quintic lane change"),
    Dim("causal.cm", 0.01, 1.0, True, "causal mask, noise of A_causal (eq. 16)"),
    Dim("causal.w_c", 0.01, 0.3, True, "weight of the causal influence (eq. 5)"),
    Dim("causal.alpha", -1.0, 1.0, why="sigmoid inflection (eq. 17)"),
    Dim("causal.beta", 0.5, 20.0, True, "sigmoid steepness (eq. 17)"),
    Dim("evolution.sigma", 0.1, 2.0, True, "imitation noise (eq. 21)"),
)
METRIC_NAMES = ("collisions", "av_speed", "causal_bound", "settling", "mean_speed",
                "time_ttc_below_4s")
TERMS = ("collisions", "speed", "bound", "settling")


# The paper's CEGT-vs-EGT gaps (--objective gaps).
OBJECTIVES = ("cegt", "gaps")
TARGET_EGT_COLLISIONS = {"case1": 2.8, "case2": 2.5}   # Fig. 9, 17
TARGET_REWARD_RATIO = 93359.0 / 57848.0                 # Fig. 8, Case 1 at t = 10 s
SCALE_REWARD_RATIO = max(0.25 * TARGET_REWARD_RATIO, 0.25)
GAP_METRIC_NAMES = ("collisions", "egt_collisions", "av_speed", "causal_bound", "settling",
                    "mean_speed", "egt_mean_speed", "time_ttc_below_4s", "egt_time_ttc_below_4s",
                    "reward", "egt_reward", "reward_no_causal", "reward_gap", "p_collisions",
                    "p_ttc", "p_reward", "imitation", "egt_imitation")
GAP_TERMS = ("collisions", "egt_collisions", "speed", "bound", "settling")
# The readings' switches searched as categories, where this version has the field.
GAP_SWITCHES = (
    ("causal.adjustment", ("mean", "own"), "R2: C_bar or each vehicle's own C_i in A_causal"),
    ("causal.reward_history", ("step", "cumulative"), "R3: step or cumulative reward (eq. 8-9)"),
    ("causal.positions", ("raw", "per_step"), "R5: p(k) or p(k) / k (eq. 9)"),
    ("rewards.penalty_in_trials", (True, False), "P_collision in trial scoring (Algorithm 1)"),
    ("collision.pairs", ("any", "consecutive"), "pairs that can collide (eq. 15, 32)"),
    ("collision.distance", ("centre", "gap"), "d_safe on centres or on the bumper gap"),
    ("metrics.collision_count", ("events", "contact_steps"), "what is counted (eq. 15, 33)"),
)


def _has_field(key: str) -> bool:
    from dataclasses import fields

    from ..config import SECTIONS

    section, name = key.split(".")
    return section in SECTIONS and name in {f.name for f in fields(SECTIONS[section])}


def gaps_space() -> tuple:
    """SPACE with beta up to 50 (R1), EGT's imitation rate (R4) and the readings' switches."""
    dims: list = [replace(d, high=50.0, why="sigmoid steepness (eq. 17), R1")
                  if d.key == "causal.beta" else d for d in SPACE]
    dims.append(Dim("evolution.p_imitation", 0.05, 0.95, why="R4: EGT's fixed imitation rate"))
    dims += [Choice(key, options, why) for key, options, why in GAP_SWITCHES if _has_field(key)]
    return tuple(dims)


def space_of(objective: str = "cegt") -> tuple:
    if objective not in OBJECTIVES:
        raise ConfigError(f"--objective {objective}: unknown; allowed: {', '.join(OBJECTIVES)}")
    return SPACE if objective == "cegt" else gaps_space()


def round_sig(value: float, digits: int = 4) -> float:
    return float(f"{value:.{digits}g}")


def default_values(space: tuple = SPACE) -> tuple:
    base = Config()
    out = []
    for d in space:
        section, name = d.key.split(".")
        value = getattr(getattr(base, section), name)
        out.append(value if isinstance(d, Choice) else round_sig(value))
    return tuple(out)


def overrides(values: tuple, space: tuple = SPACE) -> list[str]:
    return [f"{d.key}={_toml(v)}" for d, v in zip(space, values, strict=True)]


@dataclass(frozen=True)
class Settings:
    runs: int = 100
    seed: int = 0
    duration: float | None = None
    objective: str = "cegt"  # "cegt" (CEGT's own claims) or "gaps" (CEGT against EGT)

    @property
    def space(self) -> tuple:
        return space_of(self.objective)

    def as_dict(self, budget: int) -> dict:
        info = {**asdict(self), "budget": budget, "cegt_version": version(),
                "space": [[d.key, list(d.options)] if isinstance(d, Choice)
                          else [d.key, d.low, d.high, d.log] for d in self.space],
                "targets": {"collisions": TARGET_COLLISIONS, "speed": SPEED_RANGE,
                            "causal_bound": CAUSAL_BOUND, "settling": SETTLING_RANGE}}
        if self.objective == "cegt":  # the folders written before --objective existed
            del info["objective"]
        else:
            info["targets"].update(egt_collisions=TARGET_EGT_COLLISIONS,
                                   reward_ratio=TARGET_REWARD_RATIO)
        return info

    def command(self, budget: int) -> str:
        text = f"cegt calibrate --budget {budget} --runs {self.runs} --seed {self.seed}"
        text += f" --duration {self.duration:g}" if self.duration is not None else ""
        return text + (f" --objective {self.objective}" if self.objective != "cegt" else "")


# ---------------------------------------------------------------- the objective


def _dist(x: float, lo: float, hi: float) -> float:
    return max(lo - x, 0.0, x - hi)


def case_metrics(case: str, values: tuple[float, ...], settings: Settings,
                 seed: int | None = None) -> dict[str, float]:
    """CEGT's metrics of one case at `values` (every run of the case)."""
    res = simulate(case, policies="cegt", runs=settings.runs,
                   seed=settings.seed if seed is None else seed, duration=settings.duration,
                   overrides=overrides(values, settings.space))
    runs = res.runs
    return {"collisions": float(runs.collisions.mean()),
            "av_speed": float(_av_speed(res, "cegt").mean()),
            "causal_bound": float(causal_bound(res, settings.runs)["samples"][0]),
            "settling": float(np.median(settling_time(res, settings.runs)["samples"])),
            "mean_speed": float(runs.mean_speed.mean()),
            "time_ttc_below_4s": float(runs.time_ttc_below_4s.mean())}


def terms(metrics: dict[str, float]) -> dict[str, float]:
    """The objective's scaled misses, per case and term, and their squared sum `objective`."""
    out = {}
    for case in CASES:
        target = TARGET_COLLISIONS[case]
        out[f"{case}_z_collisions"] = (metrics[f"{case}_collisions"] - target) / max(
            0.25 * target, 0.25)
        out[f"{case}_z_speed"] = _dist(metrics[f"{case}_av_speed"], *SPEED_RANGE) / SCALE_SPEED
        out[f"{case}_z_bound"] = max(0.0, metrics[f"{case}_causal_bound"] - CAUSAL_BOUND) \
            / SCALE_BOUND
        out[f"{case}_z_settling"] = _dist(metrics[f"{case}_settling"], *SETTLING_RANGE) \
            / SCALE_SETTLING
    zs = [v for v in out.values()]
    out["objective"] = float(sum(z * z for z in zs))
    out["matches"] = int(sum(abs(z) <= 1.0 for z in zs))
    return out


def gap_metrics(case: str, values: tuple, settings: Settings,
                seed: int | None = None) -> dict[str, float]:
    """CEGT's metrics of one case (as `case_metrics`) and EGT's on the same runs, with the paired
    one-sided Wilcoxon p of CEGT beating EGT (fewer collisions, less time below 4 s TTC, more
    reward without A_causal)."""
    from .reproduction import wilcoxon_p

    res = simulate(case, policies="cegt,egt", runs=settings.runs,
                   seed=settings.seed if seed is None else seed, duration=settings.duration,
                   overrides=overrides(values, settings.space))
    runs = res.runs
    mine = runs[runs.policy == "cegt"].set_index("run").sort_index()
    theirs = runs[runs.policy == "egt"].set_index("run").sort_index()

    def diff(column):
        return (mine[column] - theirs.loc[mine.index, column]).to_numpy(float)
    plain_c, plain_e = (float(t.total_reward_no_causal.mean()) for t in (mine, theirs))
    return {"collisions": float(mine.collisions.mean()),
            "egt_collisions": float(theirs.collisions.mean()),
            "av_speed": float(_av_speed(res, "cegt").mean()),
            "causal_bound": float(causal_bound(res, settings.runs)["samples"][0]),
            "settling": float(np.median(settling_time(res, settings.runs)["samples"])),
            "mean_speed": float(mine.mean_speed.mean()),
            "egt_mean_speed": float(theirs.mean_speed.mean()),
            "time_ttc_below_4s": float(mine.time_ttc_below_4s.mean()),
            "egt_time_ttc_below_4s": float(theirs.time_ttc_below_4s.mean()),
            "reward": float(mine.total_reward.mean()),
            "egt_reward": float(theirs.total_reward.mean()),
            "reward_no_causal": plain_c,
            "reward_gap": (plain_c - plain_e) / max(abs(plain_e), 1e-9),
            "p_collisions": wilcoxon_p(diff("collisions"), "less"),
            "p_ttc": wilcoxon_p(diff("time_ttc_below_4s"), "less"),
            "p_reward": wilcoxon_p(diff("total_reward_no_causal"), "greater"),
            "imitation": float(mine.imitation_share.mean()),
            "egt_imitation": float(theirs.imitation_share.mean())}


def gap_terms(metrics: dict[str, float]) -> dict[str, float]:
    """The gaps objective: `terms` (CEGT's eight) plus EGT's collisions per case and Case 1's
    reward gap, each a miss scaled by its tolerance; their squared sum `objective`."""
    out = {k: v for k, v in terms(metrics).items() if k not in ("objective", "matches")}
    for case in CASES:
        target = TARGET_EGT_COLLISIONS[case]
        out[f"{case}_z_egt_collisions"] = (metrics[f"{case}_egt_collisions"] - target) / max(
            0.25 * target, 0.25)
    out["case1_z_reward_gap"] = (metrics["case1_reward_gap"] - (TARGET_REWARD_RATIO - 1.0)) \
        / SCALE_REWARD_RATIO
    zs = list(out.values())
    out["objective"] = float(sum(z * z for z in zs))
    out["matches"] = int(sum(abs(z) <= 1.0 for z in zs))
    return out


def evaluate(values: tuple, settings: Settings, seed: int | None = None) -> dict:
    """Metrics of both cases and the objective at `values` (runs in a worker process)."""
    measure, score = (case_metrics, terms) if settings.objective == "cegt" \
        else (gap_metrics, gap_terms)
    metrics = {}
    for case in CASES:
        metrics.update({f"{case}_{k}": v for k, v in
                        measure(case, values, settings, seed).items()})
    return {**metrics, **score(metrics)}


def term_names(objective: str = "cegt") -> list[str]:
    if objective == "cegt":
        return [f"{c}_z_{t}" for c in CASES for t in TERMS]
    return [f"{c}_z_{t}" for t in GAP_TERMS for c in CASES if t != "egt_collisions"] \
        + [f"{c}_z_egt_collisions" for c in CASES] + ["case1_z_reward_gap"]


# ---------------------------------------------------------------- the evaluation file


def _columns(settings: Settings) -> list[str]:
    names = METRIC_NAMES if settings.objective == "cegt" else GAP_METRIC_NAMES
    metric_cols = [f"{c}_{m}" for c in CASES for m in names]
    term_cols = term_names(settings.objective)
    return ["index", "phase", *(d.key for d in settings.space), *metric_cols, *term_cols,
            "matches", "objective"]


class Store:
    """The evaluations of one search, keyed by their values, persisted after every evaluation."""

    def __init__(self, out: Path, settings: Settings, budget: int):
        self.out = out
        self.settings = settings
        self.space = settings.space
        self.path = out / EVALUATIONS_FILE
        info = json.loads(json.dumps(settings.as_dict(budget)))
        info_path = out / SETTINGS_FILE
        if info_path.is_file():
            try:
                stored = json.loads(info_path.read_text(encoding="utf-8"))
            except ValueError:
                stored = None
            if stored != info:
                diff = sorted(k for k in info if stored is None or stored.get(k) != info[k])
                raise ConfigError(f"{out}: holds a calibration with other settings "
                                  f"({', '.join(diff)}); rerun with the same ones or use "
                                  "another --out")
        self.rows: dict[tuple, dict] = {}
        choices = {d.key: d for d in self.space if isinstance(d, Choice)}
        if self.path.is_file():
            with open(self.path, newline="", encoding="utf-8") as fh:
                for row in csv.DictReader(fh):
                    parsed = {k: (v if k == "phase" else int(v) if k in ("index", "matches")
                                  else choices[k].parse(v) if k in choices else float(v))
                              for k, v in row.items()}
                    self.rows[tuple(parsed[d.key] for d in self.space)] = parsed
        out.mkdir(parents=True, exist_ok=True)
        write_text(info_path, json.dumps(info, indent=2, sort_keys=True) + "\n")

    def add(self, row: dict) -> None:
        self.rows[tuple(row[d.key] for d in self.space)] = row
        self.flush()

    def flush(self) -> None:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=_columns(self.settings), lineterminator="\n")
        writer.writeheader()
        for row in sorted(self.rows.values(), key=lambda r: r["index"]):
            writer.writerow({k: repr(v) if isinstance(v, float) else v for k, v in row.items()})
        write_text(self.path, buffer.getvalue())


# ---------------------------------------------------------------- the search


class Search:
    """Latin hypercube then compass pattern search, within a budget of distinct evaluations."""

    def __init__(self, store: Store, settings: Settings, budget: int, workers: int,
                 scheduler: str | None, log: Callable[[str], None] | None):
        self.store, self.settings, self.budget = store, settings, budget
        self.workers, self.scheduler, self.log = workers, scheduler, log
        self.space = settings.space
        self.history: dict[tuple, dict] = {}  # this search's evaluations, in order

    @property
    def remaining(self) -> int:
        return self.budget - len(self.history)

    def evaluate(self, phase: str, points: list[tuple[float, ...]]) -> list[dict | None]:
        """Rows for `points`; new points are evaluated (in parallel) while the budget lasts,
        points beyond it give None."""
        wanted: list[tuple[float, ...]] = []
        for p in points:
            if p not in self.history and p not in wanted and len(wanted) < self.remaining:
                wanted.append(p)
        todo = []
        for p in wanted:
            index = len(self.history)
            cached = self.store.rows.get(p)
            if cached is not None:
                self.history[p] = cached
            else:
                self.history[p] = {"index": index, "phase": phase}
                todo.append(p)

        def done(i, result):
            p = todo[i]
            row = {**self.history[p], **dict(zip((d.key for d in self.space), p, strict=True)),
                   **result}
            self.history[p] = row
            self.store.add(row)
        if todo and self.log is not None:
            self.log(f"  {phase}: {len(todo)} evaluation(s), {len(wanted) - len(todo)} from "
                     f"{EVALUATIONS_FILE}")
        map_tasks(evaluate, [(p, self.settings) for p in todo], self.workers, self.scheduler,
                  on_done=done)
        return [self.history.get(p) for p in points]

    def best(self) -> dict:
        return min(self.history.values(), key=lambda r: (r["objective"], r["index"]))

    def run(self) -> dict:
        d = len(self.space)
        self.evaluate("default", [default_values(self.space)])
        n_lhs = max(0, min(self.remaining, int(round(LHS_SHARE * self.budget))))
        if n_lhs:
            from scipy.stats import qmc

            sample = qmc.LatinHypercube(d=d, rng=self.settings.seed).random(n_lhs)
            self.evaluate("lhs", [self._point(u) for u in sample])
        current = self.best()
        step = INITIAL_STEP
        while self.remaining > 0 and step >= MIN_STEP:
            center = np.array([dim.unit(current[dim.key]) for dim in self.space])
            here = tuple(current[dim.key] for dim in self.space)
            poll = []
            for k in range(d):
                dim = self.space[k]
                if isinstance(dim, Choice):  # a category: each of its other options
                    moves = [dim.unit(o) for o in dim.options if o != here[k]]
                else:
                    moves = [min(max(center[k] + sign * step, 0.0), 1.0) for sign in (1.0, -1.0)]
                for target in moves:
                    u = center.copy()
                    u[k] = target
                    point = self._point(u)
                    if point != here and point not in poll:
                        poll.append(point)
            rows = [r for r in self.evaluate(f"poll {step:g}", poll) if r is not None]
            winner = min(rows, key=lambda r: (r["objective"], r["index"]), default=None)
            if winner is not None and winner["objective"] < current["objective"]:
                current = winner
            else:
                step /= 2
        return self.best()

    def _point(self, u) -> tuple:
        return tuple(dim.value(float(x)) for dim, x in zip(self.space, u, strict=True))


# ---------------------------------------------------------------- outputs


def preset_suffix(settings: Settings) -> str:
    """The presets' name: CASE-calibrated, or CASE-gaps for the gaps objective."""
    return "calibrated" if settings.objective == "cegt" else "gaps"


def preset_config(case: str, values: tuple, objective: float, budget: int,
                  settings: Settings | None = None) -> Config:
    """`case` at the calibrated values, renamed CASE-calibrated (CASE-gaps)."""
    settings = settings or Settings()
    config = resolve_config(case, overrides=overrides(values, settings.space))
    scenario = replace(
        config.scenario, name=f"{case}-{preset_suffix(settings)}",
        description=f"{config.scenario.description} at the constants found by cegt calibrate "
                    f"(budget {budget}, objective {objective:.4g})")
    return replace(config, scenario=scenario)


def preset_text(case: str, best: dict, settings: Settings, budget: int, date: str) -> str:
    space = settings.space
    values = tuple(best["values"][d.key] for d in space)
    config = preset_config(case, values, best["objective"], budget, settings)
    defaults = default_values(space)
    n_terms = len(term_names(settings.objective))
    lines = [f"# {case}-{preset_suffix(settings)}: {case} at the constants found by "
             "`cegt calibrate`.",
             f"# command: {settings.command(budget)} --out DIR",
             f"# search: default point, Latin hypercube, compass pattern search; budget {budget} "
             f"evaluations ({best['evaluations']} made)",
             f"# objective J = {best['objective']:.6g} (formula: docs/reproduction.md), "
             f"{best['matches']} of {n_terms} terms within tolerance",
             f"# date: {date}",
             "# calibrated fields (default -> calibrated):"]
    lines += [f"#   {d.key} = {_g(old)} -> {_g(new)}"
              for d, old, new in zip(space, defaults, values, strict=True)]
    return "\n".join(lines) + "\n\n" + dumps_toml(config)


def run_calibration(out: Path, settings: Settings, budget: int, workers: int = 1,
                    scheduler: str | None = None,
                    log: Callable[[str], None] | None = None) -> dict:
    """Run (or resume) the search; write the best point, the presets, a summary and figures."""
    if budget < 1:
        raise ConfigError(f"--budget {budget}: must be at least 1")
    out = Path(out)
    store = Store(out, settings, budget)
    search = Search(store, settings, budget, workers, scheduler, log)
    best = search.run()
    space = settings.space
    values = tuple(best[d.key] for d in space)
    summary = {"objective": best["objective"], "matches": best["matches"],
               "index": best["index"], "phase": best["phase"],
               "evaluations": len(search.history), "budget": budget,
               "values": {d.key: best[d.key] for d in space},
               "metrics": {k: best[k] for k in best if k.startswith(CASES)},
               "command": settings.command(budget)}
    # A held-out check: the best point on other initial states (seed + 1), not used by the search.
    best_path = out / BEST_FILE
    previous = _read_json(best_path)
    if previous and previous.get("values") == summary["values"] and "holdout" in previous:
        summary["holdout"] = previous["holdout"]
        date = previous.get("date")
    else:
        holdout = evaluate(values, settings, seed=settings.seed + 1)
        summary["holdout"] = {"seed": settings.seed + 1,
                              **{k: holdout[k] for k in holdout if k.startswith(CASES)},
                              "objective": holdout["objective"], "matches": holdout["matches"]}
        date = None
    summary["date"] = date or datetime.date.today().isoformat()
    history = sorted(search.history.values(), key=lambda r: r["index"])
    if settings.objective == "gaps":
        matched = matched_controls(out, history, settings, workers, scheduler, log)
        summary["matched"] = matched[best["index"]]
        won = [r["index"] for r in history if beats(r)]
        summary["beats_matched"] = {"beats_egt": len(won), "beats_matched": [
            i for i in won if beats_matched(matched[i])]}
    write_text(best_path, json.dumps(summary, indent=2, sort_keys=True) + "\n")
    for case in CASES:
        write_text(out / f"{case}-{preset_suffix(settings)}.toml",
                   preset_text(case, summary, settings, budget, summary["date"]))
    write_text(out / "calibration.md", summary_markdown(summary, history, settings))
    # Here, not at the top: the spawned workers import this module for `evaluate`, and matplotlib
    # (with viz) adds 1.5-2 s and 28 MB to each of them (2-core VM); only the parent draws.
    if settings.objective == "cegt":
        from ..viz.calibration import render_calibration

        fields = [(d.key, default, d.log)
                  for d, default in zip(SPACE, default_values(), strict=True)]
        render_calibration(history, summary, out / "figures", fields)
    else:
        from ..viz.readings import render_gaps_calibration

        render_gaps_calibration(history, summary, space, default_values(space), out / "figures")
    return summary


def _g(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def region(history: list[dict], threshold: float) -> list[dict]:
    return [r for r in history if r["objective"] <= threshold]


def summary_markdown(summary: dict, history: list[dict], settings: Settings) -> str:
    space = settings.space
    defaults = dict(zip((d.key for d in space), default_values(space), strict=True))
    gaps = settings.objective == "gaps"
    n_terms = len(term_names(settings.objective))
    first = history[0]
    lines = [f"# Calibration: {summary['command']}", "",
             f"{summary['evaluations']} evaluations (budget {summary['budget']}), "
             f"{settings.runs} runs per case, seed {settings.seed}. Best: evaluation "
             f"{summary['index']} ({summary['phase']}), objective J = {summary['objective']:.4g} "
             f"({summary['matches']} of {n_terms} terms within tolerance); at the defaults "
             f"J = {first['objective']:.4g}.", "",
             "| field | range searched | default | calibrated |", "|---|---|---|---|"]
    for d in space:
        searched = " / ".join(map(str, d.options)) if isinstance(d, Choice) else \
            f"{d.low:g} .. {d.high:g}{' (log)' if d.log else ''}"
        lines.append(f"| {d.key} | {searched} | {_g(defaults[d.key])} | "
                     f"{_g(summary['values'][d.key])} |")
    hold = summary["holdout"]
    lines += ["", "| metric | target | defaults | calibrated | calibrated, held-out seed "
              f"{hold['seed']} |", "|---|---|---|---|---|"]
    targets = {"collisions": lambda c: f"{TARGET_COLLISIONS[c]:g}",
               "av_speed": lambda c: f"{SPEED_RANGE[0]:g}-{SPEED_RANGE[1]:g}",
               "causal_bound": lambda c: f"<= {CAUSAL_BOUND:g}",
               "settling": lambda c: f"{SETTLING_RANGE[0]:g}-{SETTLING_RANGE[1]:g}",
               "mean_speed": lambda c: "", "time_ttc_below_4s": lambda c: ""}
    if gaps:
        targets.update({m: (lambda c: "") for m in GAP_METRIC_NAMES if m not in targets})
        targets["egt_collisions"] = lambda c: f"{TARGET_EGT_COLLISIONS[c]:g}"
        targets["reward_gap"] = lambda c: f"{TARGET_REWARD_RATIO - 1:.3g}" if c == "case1" else ""
        targets.update({m: (lambda c: "< 0.05") for m in ("p_collisions", "p_ttc", "p_reward")})
    for case in CASES:
        for m in (GAP_METRIC_NAMES if gaps else METRIC_NAMES):
            k = f"{case}_{m}"
            lines.append(f"| {k} | {targets[m](case)} | {first[k]:.4g} | "
                         f"{summary['metrics'][k]:.4g} | {hold[k]:.4g} |")
    lines.append(f"| objective J | 0 | {first['objective']:.4g} | {summary['objective']:.4g} | "
                 f"{hold['objective']:.4g} |")
    ordered = sorted(history, key=lambda r: (r["objective"], r["index"]))
    lines += ["", "Ten best evaluations:", "",
              "| # | phase | J | " + " | ".join(d.key for d in space) + " |",
              "|" + "---|" * (3 + len(space))]
    for r in ordered[:10]:
        lines.append(f"| {r['index']} | {r['phase']} | {r['objective']:.4g} | "
                     + " | ".join(_g(r[d.key]) for d in space) + " |")
    for threshold in (2.0, 8.0):
        inside = region(history, threshold)
        lines += ["", f"Evaluations with J <= {threshold:g}: {len(inside)} of {len(history)}."]
        if len(inside) >= 2:
            lines += ["", "| field | min | max |", "|---|---|---|"]
            for d in space:
                vals = [r[d.key] for r in inside]
                if isinstance(d, Choice):
                    lines.append(f"| {d.key} | " + ", ".join(
                        f"{o}: {sum(v == o for v in vals)}" for o in d.options) + " | |")
                else:
                    lines.append(f"| {d.key} | {min(vals):g} | {max(vals):g} |")
    if gaps:
        lines += ["", beats_text(history)]
        if "matched" in summary:
            lines += ["", matched_text(summary["matched"])]
            counts = summary["beats_matched"]
            survivors = counts["beats_matched"]
            lines += ["", f"Of the {counts['beats_egt']} evaluations where CEGT beats EGT, CEGT "
                      f"also beats the matched control (EGT imitating at CEGT's measured rate, "
                      f"same test) in {len(survivors)}"
                      + (f" (evaluations {', '.join(map(str, survivors))})" if survivors else "")
                      + ": where it does not, the gap came from how often each policy imitates, "
                      "not from the causal information."]
    return "\n".join(lines) + "\n"


def matched_check(values: tuple, settings: Settings) -> dict:
    """At `values`: CEGT against EGT imitating at CEGT's own measured rate (the matched control),
    per case. EGT's p_imitation is searched (R4), so a gap between CEGT and EGT may come from how
    often each imitates rather than from the causal information; this control keeps only the
    latter. Paired one-sided Wilcoxon p of CEGT beating it on collisions and reward (without
    A_causal)."""
    from .reproduction import wilcoxon_p

    out = {}
    sets = overrides(values, settings.space)
    for case in CASES:
        common = dict(runs=settings.runs, seed=settings.seed, duration=settings.duration)
        res = simulate(case, policies="cegt", overrides=sets, **common)
        rate = round_sig(float(res.runs.imitation_share.mean()))  # as readings.matched_rate
        control = simulate(case, policies="egt",
                           overrides=sets + [f"evolution.p_imitation={rate!r}"], **common)
        mine = res.runs.set_index("run").sort_index()
        theirs = control.runs.set_index("run").sort_index()

        def diff(column, mine=mine, theirs=theirs):
            return (mine[column] - theirs[column]).to_numpy(float)
        out[case] = {"p_imitation": rate, "collisions": float(mine.collisions.mean()),
                     "matched_collisions": float(theirs.collisions.mean()),
                     "p_collisions": wilcoxon_p(diff("collisions"), "less"),
                     "reward_no_causal": float(mine.total_reward_no_causal.mean()),
                     "matched_reward_no_causal": float(theirs.total_reward_no_causal.mean()),
                     "p_reward": wilcoxon_p(diff("total_reward_no_causal"), "greater")}
    return out


MATCHED_FILE = "matched.json"


def matched_controls(out: Path, history: list[dict], settings: Settings, workers: int,
                     scheduler: str | None, log) -> dict[int, dict]:
    """`matched_check` at the best point and at every evaluation where CEGT beats EGT (`beats`),
    keyed by evaluation index; kept in DIR/matched.json and computed only where missing."""
    path = out / MATCHED_FILE
    stored = {int(k): v for k, v in (_read_json(path) or {}).items()}
    best = min(history, key=lambda r: (r["objective"], r["index"]))
    wanted = [r for r in history if beats(r) or r is best]
    todo = [r for r in wanted if r["index"] not in stored]
    if todo and log is not None:
        log(f"  matched control: {len(todo)} evaluation(s), {len(wanted) - len(todo)} from "
            f"{MATCHED_FILE}")

    def done(i, result):
        stored[todo[i]["index"]] = result
        write_text(path, json.dumps({str(k): v for k, v in sorted(stored.items())}, indent=2,
                                    sort_keys=True) + "\n")
    space = settings.space
    map_tasks(matched_check, [(tuple(r[d.key] for d in space), settings) for r in todo],
              workers, scheduler, on_done=done)
    return {r["index"]: stored[r["index"]] for r in wanted}


def beats_matched(matched: dict) -> bool:
    """CEGT beats the matched control as `beats` asks of EGT: fewer collisions in both cases and
    more reward without A_causal in Case 1, each p < 0.05."""
    return all(m["p_collisions"] < 0.05 and m["collisions"] < m["matched_collisions"]
               for m in matched.values()) and matched["case1"]["p_reward"] < 0.05 \
        and matched["case1"]["reward_no_causal"] > matched["case1"]["matched_reward_no_causal"]


def matched_text(matched: dict) -> str:
    parts = [f"{case}: CEGT {m['collisions']:.2f} collisions against {m['matched_collisions']:.2f} "
             f"(p = {m['p_collisions']:.2g}), reward without A_causal {m['reward_no_causal']:.4g} "
             f"against {m['matched_reward_no_causal']:.4g} (p = {m['p_reward']:.2g})"
             for case, m in matched.items()]
    rates = ", ".join(f"{m['p_imitation']:g}" for m in matched.values())
    return ("At the best point, against EGT imitating at CEGT's measured rate (p_imitation = "
            f"{rates}; the matched control): " + "; ".join(parts) + ".")


def beats(row: dict) -> bool:
    """CEGT beats EGT at this evaluation as the paper says: fewer collisions in both cases and
    more reward (without A_causal) in Case 1, each paired one-sided Wilcoxon p < 0.05."""
    return all(row[f"{c}_p_collisions"] < 0.05 and row[f"{c}_collisions"]
               < row[f"{c}_egt_collisions"] for c in CASES) and row["case1_p_reward"] < 0.05 \
        and row["case1_reward_gap"] > 0


def beats_text(history: list[dict]) -> str:
    won = [r for r in history if beats(r)]
    text = (f"Evaluations where CEGT beats EGT (fewer collisions in both cases and more reward "
            f"without A_causal in Case 1, each p < 0.05): {len(won)} of {len(history)}.")
    if won:
        best = min(won, key=lambda r: (r["objective"], r["index"]))
        text += (f" The best of them: evaluation {best['index']}, J = {best['objective']:.4g}, "
                 f"collisions CEGT / EGT {best['case1_collisions']:.2f} / "
                 f"{best['case1_egt_collisions']:.2f} (Case 1), {best['case2_collisions']:.2f} / "
                 f"{best['case2_egt_collisions']:.2f} (Case 2), reward gap "
                 f"{best['case1_reward_gap']:+.3g}.")
    return text
