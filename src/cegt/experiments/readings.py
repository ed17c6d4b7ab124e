"""`cegt readings`: does the causal module help under any honest reading of the paper?

The paper (arXiv 2509.07411) leaves its causal module open to several readings (docs/model.md,
"Readings of the causal module"): R1 the sigmoid's steepness beta (eq. 17) is not given; R2 each
vehicle uses its own causal influence C_i in A_causal (eq. 16) instead of the mean C_bar; R3 the
positions are correlated with the cumulative reward instead of the step reward (eq. 8-9); R4 EGT's
fixed imitation rate is not given; R5 the positions are normalised as p(k) / k (the text under
eq. 9). Each reading is a set of `--set` overrides. The study runs every reading (and the
combinations R1+R2 and R1+R2+R3) on Case 1 and Case 2 at each set of constants (the defaults, the
literal presets, the calibrated presets) and compares CEGT with EGT under the same switches.

A cell is (constants, case, reading): one simulation of CEGT and EGT on the same seed and run
indices, so run r of both starts from the same initial state (common random numbers) and the
comparison is paired. Per cell and metric:

  mean paired difference d = CEGT - EGT over runs, with its 95 % percentile bootstrap interval;
  the matched-pairs rank-biserial correlation r = (T+ - T-) / (T+ + T-) (T+-: the rank sums of
  the positive and negative non-zero differences, ranked by |d|), with its bootstrap interval;
  the one-sided Wilcoxon signed-rank p in the paper's direction (fewer collisions, less time
  below 4 s TTC, more reward); "holds" when the mean difference points that way and p < 0.05.

Metrics: collisions per run, time below 4 s TTC, and the cumulative reward in two accountings:
`total_reward` as the engine reports it (CEGT's realised reward includes A_causal, Algorithm 1;
EGT's does not), and `total_reward_no_causal`, the same minus the sum of A_causal over the run, so
that a reward gap says something about behaviour rather than bookkeeping.

Resumable like `cegt sensitivity`: each cell is saved under DIR/data/CONSTANTS/CASE/READING/ as
soon as it finishes (per-run and per-vehicle tables, trajectories at step 0 only) and a rerun
skips every complete cell. Outputs of DIR: readings.json, readings.csv|md, readings.html and
figures/readings.png|pdf.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
from scipy import stats

from ..api import simulate
from ..config import ConfigError
from ..results import Results, load_results, version, write_text
from .paper import Experiment, check_configs, pending, run_points
from .reproduction import BOOTSTRAP, bootstrap_ci, wilcoxon_p

POLICIES = ("cegt", "egt")
MATCHED = "matched"  # the control: EGT at CEGT's measured imitation rate
AGAINST = ("egt", "egt-matched")
INFO_FILE = "readings.json"
ALPHA = 0.05
QUICK_RUNS = 8
QUICK_DURATION = 2.0  # s
# The reward without A_causal, per run (the engine's runs table).
REWARD_PLAIN = "total_reward_no_causal"
METRICS = ("collisions", "time_ttc_below_4s", "total_reward", REWARD_PLAIN)
METRIC_LABELS = {"collisions": "collisions per run",
                 "time_ttc_below_4s": "time below 4 s TTC (s)",
                 "total_reward": "reward, with A_causal",
                 REWARD_PLAIN: "reward, without A_causal"}
# The direction in which the paper says CEGT beats EGT.
DIRECTION = {"collisions": "less", "time_ttc_below_4s": "less", "total_reward": "greater",
             REWARD_PLAIN: "greater"}


@dataclass(frozen=True)
class Constants:
    """A set of constants: the scenario presets of Case 1 and Case 2."""

    name: str
    cases: tuple[str, str]
    what: str


CONSTANTS = (
    Constants("default", ("case1", "case2"), "the defaults (the engine's documented choices)"),
    Constants("literal", ("case1-literal", "case2-literal"), "every equation as written"),
    Constants("calibrated", ("case1-calibrated", "case2-calibrated"),
              "the constants `cegt calibrate` found"),
    Constants("r2", ("case1-r2", "case2-r2"),
              "the region where R2 makes CEGT beat EGT (R2 already on, a small causal mask, a "
              "steep sigmoid; found by `cegt calibrate --objective gaps`)"),
)
CASE_LABELS = ("case1", "case2")


@dataclass(frozen=True)
class Reading:
    """One reading of the causal module: the overrides that switch it on, and its support."""

    name: str
    sets: tuple[str, ...]
    what: str


def _beta(b: float) -> str:
    return f"causal.beta={b:g}"


# Field names of the switches (src/cegt/config.py, docs/model.md "Readings").
R2_SET = 'causal.adjustment="own"'
R3_SET = 'causal.reward_history="cumulative"'
R5_SET = 'causal.positions="per_step"'
BETAS = (5.0, 20.0, 50.0)
P_IMITATION = (0.2, 0.8)

READINGS = (
    Reading("baseline", (), "the constants as they are (no reading switched on)"),
    *(Reading(f"R1-beta{b:g}", (_beta(b),), f"R1: sigmoid steepness beta = {b:g} (eq. 17)")
      for b in BETAS),
    Reading("R2", (R2_SET,), "R2: each vehicle's own C_i in A_causal (eq. 16) instead of C_bar"),
    Reading("R3", (R3_SET,), "R3: positions correlated with the cumulative reward (eq. 8-9)"),
    *(Reading(f"R4-p{p:g}", (f"evolution.p_imitation={p:g}",),
              f"R4: EGT's fixed imitation probability {p:g} (CEGT unchanged)")
      for p in P_IMITATION),
    Reading("R5", (R5_SET,), "R5: positions normalised as p(k) / k (text under eq. 9)"),
    *(Reading(f"R1-beta{b:g}+R2", (_beta(b), R2_SET), f"R1 (beta = {b:g}) and R2")
      for b in BETAS[1:]),
    *(Reading(f"R1-beta{b:g}+R2+R3", (_beta(b), R2_SET, R3_SET), f"R1 (beta = {b:g}), R2 and R3")
      for b in BETAS[1:]),
)


def available(reading: Reading, scenario: str) -> bool:
    """Whether this version of cegt has the switches of `reading` (and the preset)."""
    from ..api import resolve_config

    try:
        resolve_config(scenario, overrides=reading.sets)
    except ConfigError:
        return False
    return True


@dataclass(frozen=True)
class Study:
    """Readings x cases x constants, `runs` paired runs per cell."""

    readings: tuple[Reading, ...]
    constants: tuple[Constants, ...]
    runs: int = 100
    seed: int = 0
    duration: float | None = None
    missing: tuple[str, ...] = ()  # what was asked but is not in this version (named in outputs)

    def cell(self, constants: Constants, case: int, reading: Reading) -> Experiment:
        scenario = constants.cases[case]
        return Experiment(f"{constants.name}/{CASE_LABELS[case]}/{reading.name}", scenario,
                          POLICIES, self.runs, reading.sets, self.duration,
                          f"{reading.name} on {scenario}")

    def cells(self) -> list[tuple[Constants, int, Reading]]:
        return [(k, c, r) for k in self.constants for c in range(2) for r in self.readings]

    def experiments(self) -> list[Experiment]:
        return [self.cell(*cell) for cell in self.cells()]

    def as_dict(self) -> dict:
        return {"readings": {r.name: list(r.sets) for r in self.readings},
                "constants": {k.name: list(k.cases) for k in self.constants},
                "runs": self.runs, "seed": self.seed, "duration": self.duration,
                "missing": list(self.missing), "cegt_version": version()}


def _pick(names: str | None, items, what: str):
    if names is None:
        return tuple(items)
    wanted = [n.strip() for n in names.split(",") if n.strip()]
    known = {i.name: i for i in items}
    for n in wanted:
        if n not in known:
            raise ConfigError(f"--{what} {n}: unknown; allowed: {', '.join(known)}")
    if not wanted:
        raise ConfigError(f"--{what} {names!r}: name at least one")
    return tuple(known[n] for n in dict.fromkeys(wanted))


def make_study(runs: int = 100, seed: int = 0, quick: bool = False, readings: str | None = None,
               constants: str | None = None, duration: float | None = None) -> Study:
    """The study over what this version offers; readings or presets it lacks are left out and
    named in `missing` (and in every output). `quick`: QUICK_RUNS runs of QUICK_DURATION s."""
    from ..scenarios import PRESETS

    missing: list[str] = []

    def keep(items, ok, note, what):
        kept = [i for i in items if ok(i)]
        missing.extend(note(i) for i in items if not ok(i))
        if not kept:
            raise ConfigError(f"--{what}: none of the requested {what} exists in this version: "
                              + "; ".join(missing))
        return tuple(kept)
    kept_k = keep(_pick(constants, CONSTANTS, "constants"),
                  lambda k: all(c in PRESETS for c in k.cases),
                  lambda k: f"constants {k.name} (no presets {' and '.join(k.cases)})", "constants")
    kept_r = keep(_pick(readings, READINGS, "readings"),
                  lambda r: all(available(r, c) for k in kept_k for c in k.cases),
                  lambda r: f"reading {r.name} (a switch of {', '.join(r.sets)} is missing)",
                  "readings")
    if quick:
        runs, duration = min(runs, QUICK_RUNS), QUICK_DURATION if duration is None else duration
    study = Study(kept_r, kept_k, runs, seed, duration, tuple(missing))
    check_configs(study.experiments(), seed)
    return study


# ---------------------------------------------------------------- running


def _slim(res: Results) -> Results:
    """`res` with the trajectories of step 0 only (the initial states, to check the pairing)."""
    traj = res.trajectories
    return Results(config=res.config, trajectories=traj[traj.step == 0].reset_index(drop=True),
                   runs=res.runs, vehicles=res.vehicles, steps=res.steps.iloc[0:0],
                   version=res.version)


def matched_rate(res: Results) -> float:
    """CEGT's mean imitation share over the cell's runs, to 4 significant digits: the fixed rate
    at which EGT imitates as often as CEGT did (the matched control)."""
    share = res.runs[res.runs.policy == "cegt"].imitation_share.mean()
    return float(f"{share:.4g}")


def run_cell(exp: Experiment, seed: int, folder: Path) -> str:
    """Simulate one cell and save it; then EGT alone at CEGT's measured imitation rate (the
    matched control) under FOLDER/matched/. The cell's own manifest is written last, so a
    complete cell has its control (runs in a worker)."""
    res = simulate(exp.config(seed))
    control = Experiment(f"{exp.name}/{MATCHED}", exp.scenario, ("egt",), exp.runs,
                         exp.overrides + (f"evolution.p_imitation={matched_rate(res)!r}",),
                         exp.duration)
    (folder / "manifest.json").unlink(missing_ok=True)
    _slim(simulate(control.config(seed))).save(folder / MATCHED)
    _slim(res).save(folder)
    return exp.name


def _has_control(folder: Path) -> bool:
    from ..results import ResultsError, verify

    try:
        verify(folder / MATCHED)
    except ResultsError:
        return False
    return True


def run_study(study: Study, out: Path, workers: int = 1, scheduler: str | None = None,
              on_done: Callable[[Experiment, bool], None] | None = None) -> dict[str, Results]:
    """Run the cells that are not complete yet, each saved as it finishes; load every cell
    (key: the cell's name) and its matched control (key: NAME/matched)."""
    data_dir = out / "data"
    data_dir.mkdir(parents=True, exist_ok=True)
    write_text(out / INFO_FILE, json.dumps(study.as_dict(), indent=2, sort_keys=True) + "\n")
    experiments = study.experiments()
    todo = pending(experiments, study.seed, data_dir)
    todo += [e for e in experiments if e not in todo and not _has_control(data_dir / e.name)]
    if on_done is not None:
        for e in experiments:
            if e not in todo:
                on_done(e, True)
    run_points(run_cell, todo, study.seed, data_dir, workers, scheduler, on_done)
    data = {}
    for e in experiments:
        data[e.name] = load_results(data_dir / e.name)
        data[f"{e.name}/{MATCHED}"] = load_results(data_dir / e.name / MATCHED)
    return data


# ---------------------------------------------------------------- statistics


def rank_biserial(diff: np.ndarray) -> np.ndarray | float:
    """Matched-pairs rank-biserial correlation of paired differences: (T+ - T-) / (T+ + T-), the
    rank sums of the positive and negative non-zero differences ranked by |d| (ties averaged).
    +1: every non-zero difference positive; 0 when every difference is 0. A 2-D `diff` gives one
    value per row (the bootstrap's resamples at once)."""
    d = np.asarray(diff, float)
    rows = np.atleast_2d(d)
    if rows.shape[1] == 0:
        return 0.0 if d.ndim == 1 else np.zeros(rows.shape[0])
    # Zeros take the lowest ranks; less their count, the others' ranks are their ranks among the
    # non-zero differences (ties among those keep their average).
    ranks = stats.rankdata(np.abs(rows), axis=1) - (rows == 0).sum(axis=1, keepdims=True)
    plus = np.where(rows > 0, ranks, 0.0).sum(axis=1)
    minus = np.where(rows < 0, ranks, 0.0).sum(axis=1)
    total = plus + minus
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(total > 0, (plus - minus) / np.where(total > 0, total, 1.0), 0.0)
    return float(r[0]) if d.ndim == 1 else r


def rank_biserial_ci(diff: np.ndarray, seed: int, n: int = BOOTSTRAP) -> tuple[float, float]:
    """95 % percentile bootstrap interval of the rank-biserial correlation (pairs resampled)."""
    d = np.asarray(diff, float)
    if d.size <= 1:
        r = rank_biserial(d)
        return (r, r)
    rng = np.random.Generator(np.random.PCG64(seed))
    values = rank_biserial(d[rng.integers(0, d.size, size=(n, d.size))])
    return (float(np.percentile(values, 2.5)), float(np.percentile(values, 97.5)))


def compare(cegt: np.ndarray, egt: np.ndarray, direction: str, seed: int) -> dict:
    """Paired comparison of CEGT and EGT on the same runs, judged in `direction` ("less": CEGT's
    values lower is better, "greater": higher is better)."""
    diff = np.asarray(cegt, float) - np.asarray(egt, float)
    lo, hi = bootstrap_ci(diff, seed)
    r_lo, r_hi = rank_biserial_ci(diff, seed + 1)
    p = wilcoxon_p(diff, direction)
    p_worse = wilcoxon_p(diff, "greater" if direction == "less" else "less")
    mean = float(diff.mean()) if diff.size else np.nan
    better = mean < 0 if direction == "less" else mean > 0
    return {"n": int(diff.size), "cegt": float(np.mean(cegt)) if diff.size else np.nan,
            "egt": float(np.mean(egt)) if diff.size else np.nan, "mean_diff": mean,
            "diff_ci_low": lo, "diff_ci_high": hi, "rank_biserial": rank_biserial(diff),
            "rb_ci_low": r_lo, "rb_ci_high": r_hi, "p_value": p,
            "holds": bool(better and p < ALPHA),
            "worse": bool(not better and mean != 0 and p_worse < ALPHA)}


def _seed(*parts) -> int:
    return zlib.crc32("|".join(map(str, parts)).encode())


TABLE_COLUMNS = ["constants", "case", "reading", "against", "metric", "direction", "n", "cegt",
                 "egt",
                 "mean_diff", "diff_ci_low", "diff_ci_high", "rank_biserial", "rb_ci_low",
                 "rb_ci_high", "p_value", "holds", "worse", "imitation_cegt", "imitation_egt",
                 "p_imitation_egt"]


def study_table(study: Study, data: dict[str, Results]) -> pd.DataFrame:
    """One row per (constants, case, reading, against, metric): CEGT against EGT under the same
    switches (`against` = egt) and against EGT at CEGT's own imitation rate (egt-matched), over
    the paired runs; both policies' mean imitation share and EGT's fixed rate for context."""
    rows = []
    for cell in study.cells():
        exp = study.cell(*cell)
        runs = data[exp.name].runs
        mine = runs[runs.policy == "cegt"].set_index("run").sort_index()
        constants, case, reading = cell
        for against, res in zip(AGAINST, (data[exp.name], data[f"{exp.name}/{MATCHED}"]),
                                strict=True):
            theirs = res.runs[res.runs.policy == "egt"].set_index("run").sort_index()
            common = mine.index.intersection(theirs.index)
            share = {p: float(t.loc[common, "imitation_share"].mean()) for p, t in
                     (("cegt", mine), ("egt", theirs))}
            for m in METRICS:
                result = compare(mine.loc[common, m].to_numpy(float),
                                 theirs.loc[common, m].to_numpy(float), DIRECTION[m],
                                 _seed(exp.name, against, m))
                rows.append({"constants": constants.name, "case": CASE_LABELS[case],
                             "reading": reading.name, "against": against, "metric": m,
                             "direction": DIRECTION[m], **result,
                             "imitation_cegt": share["cegt"], "imitation_egt": share["egt"],
                             "p_imitation_egt": res.config.evolution.p_imitation})
    return pd.DataFrame(rows, columns=TABLE_COLUMNS)


# ---------------------------------------------------------------- outputs


def _num(value: float) -> str:
    """+-3 significant digits; sums of exact zeros that came out at 1e-18 print as 0."""
    return "+0" if abs(value) < 1e-9 else f"{value:+.3g}"


def _cell_text(row) -> str:
    if np.isnan(row.mean_diff):
        return ""
    mark = " **yes**" if row.holds else " (worse)" if row.worse else ""
    return (f"{_num(row.mean_diff)} ({_num(row.diff_ci_low)} to {_num(row.diff_ci_high)}), "
            f"r {row.rank_biserial:+.2f}, p {row.p_value:.2g}{mark}")


BEHAVIOUR = ("collisions", "time_ttc_below_4s", REWARD_PLAIN)


def overview_markdown(table: pd.DataFrame) -> list[str]:
    """A reading x constants grid: per case, one sign per behaviour metric (collisions, time below
    4 s TTC, reward without A_causal): + CEGT significantly better, - significantly worse, . no
    significant difference (one-sided Wilcoxon, p < 0.05 either way)."""
    constants = list(dict.fromkeys(table.constants))
    lines = ["| reading | " + " | ".join(f"{k}: case 1, case 2" for k in constants) + " |",
             "|" + "---|" * (1 + len(constants))]
    for reading in dict.fromkeys(table.reading):
        cells = []
        for k in constants:
            signs = []
            for case in CASE_LABELS:
                part = table[(table.reading == reading) & (table.constants == k)
                             & (table.case == case)].set_index("metric")
                signs.append("".join("+" if part.loc[m, "holds"] else "-" if part.loc[m, "worse"]
                                     else "." for m in BEHAVIOUR))
            cells.append(" ".join(f"`{s}`" for s in signs))
        lines.append(f"| {reading} | " + " | ".join(cells) + " |")
    return lines


def verdict(table: pd.DataFrame, against: str = "egt") -> dict:
    """How many cells have CEGT better than `against` (p < 0.05, paper's direction) per metric,
    in how many all three behaviour metrics hold at once (collisions, TTC, reward without
    A_causal), and per metric how many have CEGT significantly worse (`worse`)."""
    table = table[table.against == against]
    wide = table.pivot_table(index=["constants", "case", "reading"], columns="metric",
                             values="holds", aggfunc="first")
    out = {"cells": int(len(wide)), **{m: int(wide[m].sum()) for m in METRICS if m in wide}}
    behaviour = [m for m in BEHAVIOUR if m in wide]
    both = wide[behaviour].all(axis=1)
    out["all_behaviour"] = int(both.sum())
    out["all_behaviour_cells"] = [" / ".join(k) for k in wide.index[both.to_numpy()]]
    out["worse"] = {m: int(table[table.metric == m].worse.sum()) for m in METRICS}
    return out


AGAINST_TEXT = {"egt": "EGT under the same switches (its own fixed rate p_imitation)",
                "egt-matched": "EGT at CEGT's measured imitation rate (the matched control: "
                               "what is left is what the causal information adds beyond how "
                               "often CEGT imitates)"}


def _verdict_line(v: dict, against: str) -> str:
    return (f"Cells: {v['cells']}. CEGT better than {against} (p < {ALPHA}): "
            + ", ".join(f"{METRIC_LABELS[m]} in {v[m]}" for m in METRICS if m in v)
            + "; all three behaviour metrics at once (collisions, TTC, reward without "
            f"A_causal) in {v['all_behaviour']}"
            + (f" ({', '.join(v['all_behaviour_cells'])})" if v["all_behaviour_cells"] else "")
            + ". CEGT significantly worse: "
            + ", ".join(f"{METRIC_LABELS[m]} in {v['worse'][m]}" for m in METRICS) + ".")


def to_markdown(study: Study, table: pd.DataFrame) -> str:
    lines = ["# CEGT against EGT under each reading of the causal module", "",
             f"{study.runs} paired runs per cell (seed {study.seed}"
             + (f", {study.duration:g} s" if study.duration is not None else "")
             + "; CEGT and EGT start every run from the same initial state). CEGT is compared "
             "with two EGTs: " + "; ".join(f"`{k}`, {t}" for k, t in AGAINST_TEXT.items())
             + ".", "",
             "Overview: per case, one sign per behaviour metric (collisions, time below 4 s TTC, "
             "reward without A_causal): `+` CEGT significantly better, `-` significantly worse, "
             f"`.` no significant difference (one-sided Wilcoxon p < {ALPHA} either way)."]
    for against in AGAINST:
        part = table[table.against == against]
        lines += ["", f"Against `{against}`:", "", *overview_markdown(part), "",
                  _verdict_line(verdict(table, against), against)]
    lines += ["", "Every cell and metric. Each entry: mean paired difference CEGT - EGT (95 % "
              "bootstrap interval), matched-pairs rank-biserial correlation r, one-sided Wilcoxon "
              "p in the paper's direction; **yes** where CEGT is better with p < 0.05, (worse) "
              "where it is significantly worse. Fewer collisions and less time below 4 s TTC are "
              "better, more reward is better. Imitation: mean share of imitating decisions of "
              "CEGT / EGT."]
    head = ["constants", "case", "reading", "against", *(METRIC_LABELS[m] for m in METRICS),
            "imitation"]
    lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (constants, case, reading, against), part in table.groupby(
            ["constants", "case", "reading", "against"], sort=False):
        by = part.set_index("metric")
        first = part.iloc[0]
        cells = [constants, case, reading, against, *(_cell_text(by.loc[m]) for m in METRICS),
                 f"{first.imitation_cegt:.2f} / {first.imitation_egt:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Readings:", ""]
    lines += [f"- {r.name}: {r.what}" + (f" (`--set {' --set '.join(r.sets)}`)" if r.sets else "")
              for r in study.readings]
    lines += ["", "Constants:", ""]
    lines += [f"- {k.name}: {', '.join(k.cases)}, {k.what}" for k in study.constants]
    if study.missing:
        lines += ["", "Not in this version, left out:", ""] + [f"- {m}" for m in study.missing]
    return "\n".join(lines) + "\n"


def write_outputs(study: Study, data: dict[str, Results], out: Path) -> list[Path]:
    """Table, page and figure of a finished study (a rerun writes the same bytes)."""
    from ..viz.readings import readings_html, render_readings

    table = study_table(study, data)
    write_text(out / "readings.csv", table.to_csv(index=False, float_format="%.6g",
                                                  lineterminator="\n"))
    markdown = to_markdown(study, table)
    write_text(out / "readings.md", markdown)
    figures = render_readings(table, METRIC_LABELS, out / "figures")
    write_text(out / "readings.html", readings_html(table, markdown, figures[0]))
    return [out / "readings.csv", out / "readings.md", out / "readings.html", *figures]
