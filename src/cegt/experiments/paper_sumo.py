"""The SUMO section of `cegt paper`: Case 1 and Case 2 collision counts of every policy, judged by SUMO.

Each case is the paper's Case 1 or Case 2 experiment (Case 2 at its default collision penalty,
-100) run again inside SUMO (`cegt.sumo`, docs/sumo.md) for its first runs: the engine's policies
drive through the bridge, and SUMO's own drivers (`sumo-krauss`, `sumo-idm`) drive the same
inserted vehicles. For every policy the table puts three counts of collision events side by side:
SUMO's (its collision output), ours on the same trajectories (eq. 32), and, for the engine's
policies, ours in the engine-only runs of the same seed and run indices (the reproduction's data).

The results are folders `DIR/data/sumo_<case>/` like every experiment's, resumable the same way.
SUMO's own files (network, routes, collision output, log) name absolute paths and SUMO's
timestamps, so they go to a working folder `DIR/data/.sumo_<case>.sumo/` that is removed when the
case ends (or, after a kill, when it is run again): the job's outputs stay the same bytes on every
run.
Importing this module never imports SUMO.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pandas as pd

from .. import sumo
from ..api import resolve_config
from ..config import Config
from ..results import Results, ResultsError, inside, load_results
from ..sumo.network import DRIVERS
from .executor import ExecutorError, map_tasks
from .paper import ALL_POLICIES, Experiment, Folders, pending

POLICIES = ALL_POLICIES + DRIVERS
MIRRORS = {"case1": "Case 1", "case2_p100": "Case 2"}  # engine experiment -> case label
COLUMNS = ["case", "policy", "driven_by", "runs", "sumo_collisions", "our_collisions",
           "our_collisions_engine_alone"]


@dataclass(frozen=True)
class SumoExperiment:
    """One case inside SUMO: the engine experiment `mirror`, its first `runs` runs, every policy."""

    name: str
    label: str
    mirror: str
    scenario: str
    runs: int
    overrides: tuple[str, ...] = ()
    duration: float | None = None

    @property
    def policies(self) -> tuple[str, ...]:
        return POLICIES

    @property
    def what(self) -> str:
        return f"{self.label} inside SUMO"

    def config(self, seed: int) -> Config:
        """The engine's configuration (SUMO's drivers are not engine policies)."""
        return resolve_config(self.scenario, ALL_POLICIES, self.runs, seed, self.duration,
                              self.overrides)

    @property
    def size(self) -> int:
        """Vehicle-steps to simulate (for progress bars)."""
        c = self.config(0)
        return len(self.policies) * c.run.runs * c.n_steps * c.vehicles.n_vehicles


def sumo_experiments(experiments: list[Experiment], runs_sumo: int) -> list[SumoExperiment]:
    """Case 1 and Case 2 of the paper's `experiments` inside SUMO, for their first `runs_sumo`
    runs (at most the experiment's own runs, so that the engine-only count covers the same runs);
    none when `runs_sumo` is 0."""
    if runs_sumo <= 0:
        return []
    by_name = {e.name: e for e in experiments}
    return [SumoExperiment(f"sumo_{label.lower().replace(' ', '')}", label, name,
                           by_name[name].scenario, min(runs_sumo, by_name[name].runs),
                           by_name[name].overrides, by_name[name].duration)
            for name, label in MIRRORS.items() if name in by_name]


def skipped_note(runs_sumo: int) -> str | None:
    """Why the SUMO section is left out (one line), or None when it can run."""
    if runs_sumo <= 0:
        return "SUMO section skipped: --runs-sumo 0."
    if not sumo.available():
        return (f"SUMO section skipped: the SUMO extra is not installed; install it with "
                f"{sumo.INSTALL_HINT} and rerun cegt paper.")
    return None


# ---------------------------------------------------------------- running


def work_folder(folder: Path) -> Path:
    """Where SUMO's own files of the case saved in `folder` go while it runs (removed after)."""
    return folder.parent / f".{folder.name}.sumo"


def run_sumo_experiment(exp: SumoExperiment, seed: int, folder: Path,
                        progress: Callable[[int], None] | None = None) -> str:
    """Run one case inside SUMO and save its results folder; returns its name (may run in a worker
    process). SUMO's failure is one ExecutorError naming the case."""
    from ..sumo.bridge import Options, simulate_sumo

    files = work_folder(folder)
    shutil.rmtree(files, ignore_errors=True)  # what a killed run left
    try:
        simulate_sumo(exp.config(seed), exp.policies, folder, Options(ssm=False), progress,
                      files=files)
    except sumo.SumoError as err:
        raise ExecutorError(f"{exp.what}: {err}") from None
    finally:
        shutil.rmtree(files, ignore_errors=True)
    return exp.name


def run_all(experiments: list[SumoExperiment], seed: int, data_dir: Path, workers: int = 1,
            on_done: Callable[[SumoExperiment, bool], None] | None = None,
            on_progress: Callable[[SumoExperiment, int], None] | None = None
            ) -> Folders:
    """Run the cases not complete yet (local processes only: a Dask cluster's workers may lack
    SUMO); returns every case's Results, each read when first used."""
    for e in experiments:
        inside(data_dir, e.name)
        # A job killed after a case's manifest but before its clean-up leaves the working folder.
        shutil.rmtree(work_folder(data_dir / e.name), ignore_errors=True)
    data_dir.mkdir(parents=True, exist_ok=True)
    todo = pending(experiments, seed, data_dir, on_done)
    in_process = workers <= 1 or len(todo) <= 1
    tasks = [(e, seed, data_dir / e.name) + ((lambda n, e=e: on_progress(e, n)),)
             if in_process and on_progress is not None else (e, seed, data_dir / e.name)
             for e in todo]
    map_tasks(run_sumo_experiment, tasks, workers,
              on_done=None if on_done is None else lambda i, _: on_done(todo[i], False))
    return Folders({e.name: data_dir / e.name for e in experiments})


def load_all(experiments: list[SumoExperiment], data_dir: Path) -> dict[str, Results] | None:
    """Every case's results from `data_dir`, or None if any is missing (for `cegt report`)."""
    try:
        return {e.name: load_results(data_dir / e.name) for e in experiments} or None
    except ResultsError:
        return None


# ---------------------------------------------------------------- the table


def collision_table(experiments: list[SumoExperiment], judged: dict[str, Results],
                    engine: dict[str, Results]) -> pd.DataFrame:
    """One row per case and policy: collision events summed over the case's runs, as SUMO counts
    them, as we count them on the same trajectories, and as we count them engine-only."""
    rows = []
    for exp in experiments:
        runs = judged[exp.name].runs
        alone = engine[exp.mirror].runs if exp.mirror in engine else None
        for policy in exp.policies:
            mine = runs[runs.policy.astype(str) == policy]
            row = {"case": exp.label, "policy": policy,
                   "driven_by": "SUMO" if policy in DRIVERS else "engine", "runs": len(mine),
                   "sumo_collisions": int(mine.sumo_collisions.sum()),
                   "our_collisions": int(mine.collisions.sum()),
                   "our_collisions_engine_alone": pd.NA}
            if alone is not None and policy not in DRIVERS:
                same = alone[(alone.policy.astype(str) == policy) & alone.run.isin(mine.run)]
                if len(same) == len(mine):
                    row["our_collisions_engine_alone"] = int(same.collisions.sum())
            rows.append(row)
    table = pd.DataFrame(rows, columns=COLUMNS)
    table["our_collisions_engine_alone"] = table["our_collisions_engine_alone"].astype("Int64")
    return table


def intro(table: pd.DataFrame, seed: int) -> str:
    """The sentence above the table (plain text, shared by the markdown and the report)."""
    runs = ", ".join(f"{case} {n} runs" for case, n in
                     table.groupby("case", sort=False)["runs"].max().items())
    return (f"Every policy inside SUMO ({runs}, seed {seed}; Case 2 at collision penalty -100): "
            "collision events summed over the runs, as SUMO's collision output counts them "
            "(physical contact on a lane), as our eq. 32 counts them on the same trajectories, "
            "and as eq. 32 counts them in the engine-only runs of the same seed and run indices. "
            "sumo-krauss and sumo-idm are SUMO's own car-following models driving the same "
            "inserted vehicles; see docs/sumo.md.")


def to_csv(table: pd.DataFrame) -> str:
    return table.to_csv(index=False, lineterminator="\n")


def to_markdown(table: pd.DataFrame | None, note: str) -> str:
    """The section of reproduction.md: a heading, then the table (or the line saying why not)."""
    lines = ["## Collisions judged by SUMO", ""]
    if table is None:
        return "\n".join(lines + [note]) + "\n"
    lines += [note, "", "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for _, r in table.iterrows():
        lines.append("| " + " | ".join("" if pd.isna(r[c]) else str(r[c]) for c in COLUMNS) + " |")
    return "\n".join(lines) + "\n"
