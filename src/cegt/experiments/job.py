"""`cegt paper` and `cegt report`: run the paper's experiments, then build figures, table and page.

Layout of the output folder:
  job.json             the job's parameters (run counts, seed, version) and its run time
  data/NAME/           one results folder per experiment (as `cegt simulate` writes)
  figures/NAME.png|pdf every figure of the paper
  reproduction.csv|md  the reproduction table (the .md ends with the SUMO section)
  sumo_collisions.csv  Case 1 and Case 2 collision counts of every policy inside SUMO, beside ours
                       (when the extra cegt[sumo] is installed; data/sumo_case1|2/ hold the runs)
  comparison.csv|md    with --beside OTHER: this folder's table beside OTHER's, claim by claim
  report.html          the self-contained report
  manifest.json        SHA-256 of every output above and of each data/NAME/manifest.json, written
                       last: a folder without it was interrupted while its outputs were built
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..config import ConfigError, dumps_toml
from ..results import (
    Results,
    ResultsError,
    load_results,
    remove_stale_temporaries,
    verify,
    version,
    write_manifest,
    write_text,
)
from . import paper_sumo
from .paper import paper_experiments, run_all
from .reproduction import RULES, comparison_table, reproduction_table, to_csv, to_markdown

JOB_FILE = "job.json"
MANIFEST = "manifest.json"


@dataclass(frozen=True)
class Job:
    runs_collisions: int = 100
    runs_curves: int = 10
    seed: int = 0
    quick: bool = False
    preset: str = "default"  # case presets: case1/case2, or case1-NAME/case2-NAME
    runs_sumo: int = 10  # runs per policy and case inside SUMO (at most the case's runs; 0: none)

    def experiments(self):
        return paper_experiments(self.runs_collisions, self.runs_curves, self.quick, self.preset)

    def sumo_experiments(self):
        """Case 1 and Case 2 inside SUMO (docs/sumo.md); run only where the extra is installed."""
        return paper_sumo.sumo_experiments(self.experiments(), self.runs_sumo)

    def as_dict(self) -> dict:
        params = {"runs_collisions": self.runs_collisions, "runs_curves": self.runs_curves,
                  "seed": self.seed, "quick": self.quick, "runs_sumo": self.runs_sumo}
        return params if self.preset == "default" else {**params, "preset": self.preset}


def run_paper(out: Path, job: Job, workers: int = 1, progress: bool = True,
              log: Callable[[str], None] = print, scheduler: str | None = None,
              beside: Path | None = None) -> Path:
    """Run (or resume) every experiment, then build the outputs; returns the report's path."""
    from tqdm import tqdm

    if not isinstance(job.runs_sumo, int) or isinstance(job.runs_sumo, bool) or job.runs_sumo < 0:
        raise ConfigError(f"--runs-sumo {job.runs_sumo!r}: must be an integer >= 0")
    start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    (out / MANIFEST).unlink(missing_ok=True)  # the outputs are about to change
    experiments = job.experiments()
    judged = [] if paper_sumo.skipped_note(job.runs_sumo) else job.sumo_experiments()
    total = sum(e.size for e in experiments + judged)
    with tqdm(total=total, unit=" veh-steps", unit_scale=True, desc="paper", disable=not progress
              or None, position=0) as bar:
        def on_start(e):
            bar.set_postfix_str(e.name)

        current: dict = {}  # the bar of the experiment running in this process

        def on_progress(e, n):
            if current.get("name") != e.name:
                if current.get("bar") is not None:
                    current["bar"].close()
                current.update(name=e.name, bar=tqdm(total=e.size, unit=" veh-steps",
                                                     unit_scale=True, desc=f"  {e.name}",
                                                     position=1, leave=False,
                                                     disable=not progress or None))
            current["bar"].update(n)
            bar.update(n)

        def on_done(e, skipped):
            if current.get("name") == e.name:
                current.pop("bar").close()
                current.pop("name")
            else:
                bar.update(e.size)
            if progress:
                bar.write(f"  {e.name}: {'complete, skipped' if skipped else 'done'}")
        data = run_all(experiments, job.seed, out / "data", workers, on_start, on_done,
                       scheduler, on_progress)
        # SUMO judges Case 1 and Case 2 after the engine's experiments, in local processes only.
        sumo_data = paper_sumo.run_all(judged, job.seed, out / "data", workers, on_done,
                                       on_progress) if judged else None
    simulated = time.perf_counter() - start
    write_text(out / JOB_FILE, json.dumps({**job.as_dict(), "cegt_version": version()},
                                          indent=2, sort_keys=True) + "\n")
    report = build_outputs(out, data, job, simulated_s=simulated, progress=progress,
                           beside=beside, sumo_data=sumo_data)
    log(f"cegt paper: finished in {time.perf_counter() - start:.1f} s; report: {report}")
    return report


def load_job(out: Path) -> tuple[Job, dict[str, Results]]:
    """The job parameters and every experiment's results from an output folder."""
    try:
        params = json.loads((out / JOB_FILE).read_text(encoding="utf-8"))
        job = Job(**{k: params[k] for k in ("runs_collisions", "runs_curves", "seed", "quick")},
                  preset=params.get("preset", "default"), runs_sumo=params.get("runs_sumo", 0))
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ResultsError(f"{out}: not a `cegt paper` folder ({JOB_FILE}: "
                           f"{err.__class__.__name__})") from None
    if params.get("cegt_version") != version():
        raise ResultsError(f"{out}: written by cegt {params.get('cegt_version')}, this is "
                           f"{version()}; rerun `cegt paper`")
    for key, low in (("runs_collisions", 1), ("runs_curves", 1), ("seed", 0), ("runs_sumo", 0)):
        value = getattr(job, key)
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            raise ResultsError(f"{out}: {JOB_FILE}: {key} = {value!r}: must be an integer >= {low}")
    if not isinstance(params["quick"], bool):
        raise ResultsError(f"{out}: {JOB_FILE}: quick = {params['quick']!r}: must be true or false")
    if (out / MANIFEST).is_file():  # a rebuild's inputs: the job and each experiment's manifest
        verify(out, [JOB_FILE] + [f"data/{e.name}/{MANIFEST}" for e in job.experiments()])
    data = {e.name: load_results(out / "data" / e.name) for e in job.experiments()}
    return job, data


def load_sumo(out: Path, job: Job) -> dict[str, Results] | None:
    """The SUMO section's results of a `cegt paper` folder, or None where the job has none."""
    return paper_sumo.load_all(job.sumo_experiments(), out / "data")


def build_outputs(out: Path, data: dict[str, Results], job: Job, simulated_s: float,
                  progress: bool = True, beside: Path | None = None,
                  sumo_data: dict[str, Results] | None = None) -> Path:
    """Figures, reproduction table and report from the experiments' results (no simulation).
    `sumo_data`: the SUMO section's results (`paper_sumo`), None where there are none."""
    from ..viz.figures import FIGURES, render_all
    from ..viz.report import FigureEntry, build_report, comparison_html, sumo_html

    start = time.perf_counter()
    (out / MANIFEST).unlink(missing_ok=True)
    figures_dir = out / "figures"
    figures_dir.mkdir(parents=True, exist_ok=True)
    for folder in (out, figures_dir):  # what a killed run was writing
        remove_stale_temporaries(folder)
    from tqdm import tqdm

    with tqdm(total=len(FIGURES), desc="figures", unit=" fig",
              disable=not progress or None) as bar:
        render_all(data, figures_dir, curve_runs=job.runs_curves,
                   progress=lambda name, seconds: bar.update(1))
    table = reproduction_table(data, curve_runs=job.runs_curves)
    write_text(out / "reproduction.csv", to_csv(table))
    judged = job.sumo_experiments() if sumo_data is not None else []
    if judged:
        sumo_table = paper_sumo.collision_table(judged, sumo_data, data)
        note = paper_sumo.intro(sumo_table, job.seed)
        write_text(out / "sumo_collisions.csv", paper_sumo.to_csv(sumo_table))
    else:
        sumo_table = None
        note = paper_sumo.skipped_note(job.runs_sumo) or (
            "SUMO section skipped: this folder has no SUMO results; rerun cegt paper.")
        (out / "sumo_collisions.csv").unlink(missing_ok=True)
    write_text(out / "reproduction.md", to_markdown(table) + "\n"
               + paper_sumo.to_markdown(sumo_table, note))
    entries = [FigureEntry(name, spec.caption, spec.claim, figures_dir / f"{name}.png")
               for name, spec in FIGURES.items()]
    summaries = {name: res.summary().round(3) for name, res in data.items()}
    configs = {name: dumps_toml(res.config, res.version) for name, res in data.items()}
    extra = []
    if beside is not None:
        other_job, other_table = load_table(beside)
        labels = _labels(job, out, other_job, beside)
        pair = {labels[0]: table, labels[1]: other_table}
        pair = dict(sorted(pair.items(), key=lambda kv: kv[0] != "default"))
        both = comparison_table(pair)
        write_text(out / "comparison.csv", to_csv(both))
        write_text(out / "comparison.md", comparison_markdown(both, list(pair)))
        extra.append((f"Reproduction table at the {' and the '.join(pair)} constants",
                      comparison_html(both, list(pair), beside)))
    extra.append(("Collisions judged by SUMO", sumo_html(sumo_table, note)))
    runtime = simulated_s + (time.perf_counter() - start)
    page = build_report(table, entries, configs, version(), runtime, summaries, RULES, extra)
    report = out / "report.html"
    write_text(report, page)
    # Last: the manifest marks the outputs complete and ties them to the data they came from.
    outputs = [JOB_FILE, "reproduction.csv", "reproduction.md", "report.html"]
    outputs += [n for n in ("comparison.csv", "comparison.md", "sumo_collisions.csv")
                if (out / n).is_file()]
    outputs += [f"figures/{name}.{ext}" for name in FIGURES for ext in ("png", "pdf")]
    outputs += [f"data/{name}/{MANIFEST}" for name in list(data) + [e.name for e in judged]]
    write_manifest(out, outputs)
    return report


def rebuild(out: Path, progress: bool = True, beside: Path | None = None) -> Path:
    """`cegt report DIR`: rebuild figures, table and page from DIR/data without simulating."""
    job, data = load_job(out)
    return build_outputs(out, data, job, simulated_s=0.0, progress=progress, beside=beside,
                         sumo_data=load_sumo(out, job))


def load_table(folder: Path):
    """The job and the reproduction table of another `cegt paper` folder (for --beside)."""
    import pandas as pd

    try:
        params = json.loads((folder / JOB_FILE).read_text(encoding="utf-8"))
        job = Job(**{k: params[k] for k in ("runs_collisions", "runs_curves", "seed", "quick")},
                  preset=params.get("preset", "default"))
        table = pd.read_csv(folder / "reproduction.csv")
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ResultsError(f"--beside {folder}: not a finished `cegt paper` folder "
                           f"({err.__class__.__name__})") from None
    return job, table


def _labels(job: Job, out: Path, other: Job, beside: Path) -> tuple[str, str]:
    if job.preset != other.preset:
        return job.preset, other.preset
    return str(out), str(beside)


def comparison_markdown(table, labels: list[str]) -> str:
    """The side-by-side table as markdown, with the verdict counts of each side."""
    cols = ["claim", "figure", "paper"] + [f"{w} ({lab})" for lab in labels
                                           for w in ("ours", "verdict")]

    def fmt(v):
        return "" if isinstance(v, float) and v != v else f"{v:.4g}" if isinstance(v, float) \
            else str(v)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for _, r in table.iterrows()]
    lines.append("")
    for lab in labels:
        counts = table[f"verdict ({lab})"].value_counts()
        lines.append(f"- {lab}: " + ", ".join(f"{k} {counts.get(k, 0)}" for k in
                                               ("reproduced", "not reproduced", "not comparable")))
    return "\n".join(lines) + "\n"
