"""`cegt paper` and `cegt report`: run the paper's experiments, then build figures, table and page.

Layout of the output folder:
  job.json             the job's parameters (run counts, seed, version) and its run time
  data/NAME/           one results folder per experiment (as `cegt simulate` writes)
  figures/NAME.png|pdf every figure of the paper
  reproduction.csv|md  the reproduction table (the .md ends with the SUMO section)
  sumo_collisions.csv  Case 1 and Case 2 collision counts of every policy inside SUMO, beside ours
                       (when the extra cegt[sumo] is installed; data/sumo_case1|2/ hold the runs)
  comparison.csv|md    with --beside OTHER: this folder's table beside OTHER's, claim by claim
  report.html          the self-contained report, opening with a summary
  build.json           for every output above, the digest of its inputs and the SHA-256 of its
                       files: a rerun rebuilds only the outputs whose inputs or files changed
  manifest.json        SHA-256 of every output above (build.json aside: a record of how they were
                       made, which a rebuild may rewrite) and of each data/NAME/manifest.json,
                       written last: a folder without it was interrupted while its outputs were
                       built
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Callable

import pandas as pd

from ..config import ConfigError, dumps_toml
from ..results import (
    Results,
    ResultsError,
    inside,
    load_results,
    remove_stale_temporaries,
    sha256,
    verify,
    version,
    write_manifest,
    write_text,
)
from . import paper_sumo
from .executor import LocalPool, cores
from .paper import paper_experiments, run_all
from .reproduction import (
    RULES,
    comparison_table,
    headline,
    reproduction_table,
    to_csv,
    to_markdown,
    verdict_counts,
)

JOB_FILE = "job.json"
MANIFEST = "manifest.json"
BUILD = "build.json"
# The figures the report's summary shows: collisions, reward, TTC and speed of Case 1.
KEY_FIGURES = ("fig09_case1_collisions", "fig13_case1_reward", "fig10_case1_ttc_all",
               "fig14_case1_speed")
# The source files that make the outputs (read, not imported: a rerun with nothing to rebuild
# never imports the plotting code), and the libraries whose versions their bytes depend on.
_PACKAGE = Path(__file__).resolve().parent.parent
CODE = {"figures": _PACKAGE / "viz" / "figures.py", "style": _PACKAGE / "viz" / "style.py",
        "report": _PACKAGE / "viz" / "report.py", "job": Path(__file__).resolve(),
        "reproduction": _PACKAGE / "experiments" / "reproduction.py",
        "paper_sumo": _PACKAGE / "experiments" / "paper_sumo.py",
        "results": _PACKAGE / "results.py"}
LIBRARIES = ("matplotlib", "numpy", "pandas", "scipy")

Beside = Path | Sequence[Path] | None  # --beside: no folder, one, or several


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
              beside: Beside = None, draw_workers: int | None = None) -> Path:
    """Run (or resume) every experiment, then build the outputs; returns the report's path.

    `draw_workers` processes (default: one per core) draw the figures of each experiment as soon
    as it is saved, while this process simulates the next ones and SUMO's section."""
    from tqdm import tqdm

    if not isinstance(job.runs_sumo, int) or isinstance(job.runs_sumo, bool) or job.runs_sumo < 0:
        raise ConfigError(f"--runs-sumo {job.runs_sumo!r}: must be an integer >= 0")
    start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    (out / MANIFEST).unlink(missing_ok=True)  # the outputs are about to change
    experiments = job.experiments()
    judged = [] if paper_sumo.skipped_note(job.runs_sumo) else job.sumo_experiments()
    total = sum(e.size for e in experiments + judged)
    with Drawing(out, job, cores() if draw_workers is None else draw_workers,
                 [e.name for e in experiments]) as drawing:
        with tqdm(total=total, unit=" veh-steps", unit_scale=True, desc="paper",
                  disable=not progress or None, position=0) as bar:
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
                if not skipped and e.name in names:  # its figures can be drawn now
                    drawing.ready(e.name)
                if current.get("name") == e.name:
                    current.pop("bar").close()
                    current.pop("name")
                else:
                    bar.update(e.size)
                if progress:
                    bar.write(f"  {e.name}: {'complete, skipped' if skipped else 'done'}")
            names = {e.name for e in experiments}
            data = run_all(experiments, job.seed, out / "data", workers, on_start, on_done,
                           scheduler, on_progress)
            # SUMO judges Case 1 and Case 2 after the engine's experiments (in local processes
            # only) while the figures are drawn, also those of experiments found complete.
            if drawing.asked:
                drawing.ready(*names)
            sumo_data = paper_sumo.run_all(judged, job.seed, out / "data", workers, on_done,
                                           on_progress) if judged else None
        simulated = time.perf_counter() - start
        write_text(out / JOB_FILE, json.dumps({**job.as_dict(), "cegt_version": version()},
                                              indent=2, sort_keys=True) + "\n")
        report = build_outputs(out, data, job, simulated_s=simulated, progress=progress,
                               beside=beside, sumo_data=sumo_data, drawing=drawing)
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


def build_outputs(out: Path, data: Mapping[str, Results], job: Job, simulated_s: float,
                  progress: bool = True, beside: Beside = None,
                  sumo_data: Mapping[str, Results] | None = None, force: bool = False,
                  drawing: Drawing | None = None, draw_workers: int | None = None) -> Path:
    """Figures, reproduction table and report from the experiments' results (no simulation).
    `sumo_data`: the SUMO section's results (`paper_sumo`), None where there are none.
    `drawing`: the figures already being drawn (`run_paper`); else `draw_workers` processes
    (default: one per core) draw them when more than a couple are to be redrawn.

    Each output is rebuilt only when the digest of its inputs (the manifests of the data folders
    it reads, its parameters, the source of the code that makes it) or one of its files differs
    from what `build.json` recorded when it was last written (`force`: rebuild every output).
    An experiment's tables are read only when an output that draws on them is rebuilt, and when
    nothing at all has changed the plotting code is not even imported."""
    start = time.perf_counter()
    beside = besides(beside)
    (out / MANIFEST).unlink(missing_ok=True)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    for folder in (out, out / "figures"):  # what a killed run was writing
        remove_stale_temporaries(folder)
    stamps = Stamps.read(out, force)
    judged = job.sumo_experiments() if sumo_data is not None else []
    # An experiment's content: its manifest names the SHA-256 of every file of its folder.
    sources = {name: sha256(out / "data" / name / MANIFEST)
               for name in list(data) + [e.name for e in judged]}
    note = None if judged else paper_sumo.skipped_note(job.runs_sumo) or (
        "SUMO section skipped: this folder has no SUMO results; rerun cegt paper.")
    # Everything any output depends on: when it is what the last build recorded and every output
    # is as that build wrote it, there is nothing to do.
    everything = _digest("all", job.as_dict(), sources, note, _beside_inputs(beside),
                         _code(*CODE.values()) + _libraries(*LIBRARIES))
    if stamps.inputs == everything and stamps.all_fresh():
        figures = stamps.figures()
    else:
        with contextlib.nullcontext(drawing) if drawing is not None else Drawing(
                out, job, cores() if draw_workers is None else draw_workers) as drawing:
            figures = _build(out, data, job, simulated_s, start, progress, beside, sumo_data,
                             judged, sources, note, stamps, drawing)
        stamps.done(everything)
    # Last: the manifest marks the outputs complete and ties them to the data they came from.
    outputs = [JOB_FILE, "reproduction.csv", "reproduction.md", "report.html"]
    outputs += [n for n in ("comparison.csv", "comparison.md", "sumo_collisions.csv")
                if (out / n).is_file()]
    outputs += [f"figures/{name}.{ext}" for name in figures for ext in ("png", "pdf")]
    outputs += [f"data/{name}/{MANIFEST}" for name in sources]
    write_manifest(out, outputs)
    return out / "report.html"


def _build(out: Path, data: Mapping[str, Results], job: Job, simulated_s: float, start: float,
           progress: bool, beside: list[Path], sumo_data: Mapping[str, Results] | None,
           judged: list, sources: dict[str, str], note: str | None, stamps: Stamps,
           drawing: Drawing) -> list[str]:
    """Rebuild each output whose inputs or files changed; returns the names of the figures."""
    from tqdm import tqdm

    from ..viz.figures import FIGURES, write_figure
    from ..viz.report import FigureEntry, build_report, comparison_html, summary_html, sumo_html

    # Figures: each from the experiments it draws, drawn by `drawing`, written here in order.
    figures_dir = out / "figures"
    figure_inputs = {name: figure_digest(name, job, sources) for name in FIGURES}
    stale = [name for name in FIGURES
             if not stamps.fresh(f"figures/{name}", figure_inputs[name], _figure_paths(name))]
    missing = sorted({k for n in stale for k in FIGURES[n].data if k not in data})
    if missing:
        raise KeyError(f"data lacks {', '.join(map(repr, missing))} needed by the figures; "
                       f"given keys: {', '.join(map(repr, data)) or 'none'}")
    if len(stale) > IN_PLACE:
        for name in stale:
            drawing.submit(name, figure_inputs[name])
    with tqdm(total=len(stale), desc="figures", unit=" fig", disable=not progress or None) as bar:
        for name in stale:
            write_figure(drawing.files(name, figure_inputs[name], data), figures_dir, name)
            stamps.record(f"figures/{name}", figure_inputs[name], _figure_paths(name))
            bar.update(1)

    # The reproduction table and the SUMO section.
    table_files = ["reproduction.csv", "reproduction.md"] + (["sumo_collisions.csv"]
                                                             if judged else [])
    table_inputs = _digest("tables", job.runs_curves, job.seed, note, sources,
                           _code(CODE["reproduction"], CODE["paper_sumo"])
                           + _libraries("numpy", "pandas", "scipy"))
    if not stamps.fresh("tables", table_inputs, table_files):
        table = drawing.table(sources, data)
        if table is None:
            table = reproduction_table(data, curve_runs=job.runs_curves)
        write_text(out / "reproduction.csv", to_csv(table))
        if judged:
            sumo_table = paper_sumo.collision_table(judged, sumo_data, data)
            write_text(out / "sumo_collisions.csv", paper_sumo.to_csv(sumo_table))
        else:
            sumo_table = None
            (out / "sumo_collisions.csv").unlink(missing_ok=True)
        write_text(out / "reproduction.md", to_markdown(table) + "\n" + paper_sumo.to_markdown(
            sumo_table, paper_sumo.intro(sumo_table, job.seed) if judged else note))
        stamps.record("tables", table_inputs, table_files)
    # The report and the side-by-side table read the table as written, so that they are the same
    # whether the table was rebuilt just now or not.
    table = read_table(out / "reproduction.csv")
    ours = job.preset
    tables, figure_folders = {ours: table}, {ours: figures_dir}
    if beside:
        others = [load_table(folder) for folder in beside]
        labels = _labels(job, out, [other for other, _ in others], beside)
        ours = labels[0]
        found = {labels[0]: (table, figures_dir)}
        found.update({label: (other_table, folder / "figures") for label, (_, other_table), folder
                      in zip(labels[1:], others, beside, strict=True)})
        order = sorted(found, key=lambda label: label != "default")  # default first, then as given
        tables = {label: found[label][0] for label in order}
        figure_folders = {label: found[label][1] for label in order}
        comparison_files = ["comparison.csv", "comparison.md"]
        comparison_inputs = _digest("comparison", order,
                                    [_frame_digest(t) for t in tables.values()],
                                    _code(CODE["reproduction"]))
        if not stamps.fresh("comparison", comparison_inputs, comparison_files):
            both = comparison_table(tables)
            write_text(out / "comparison.csv", to_csv(both))
            write_text(out / "comparison.md", comparison_markdown(both, order))
            stamps.record("comparison", comparison_inputs, comparison_files)

    # The report: the summary, the table, every figure, the configurations.
    own = {name: figures_dir / f"{name}.png" for name in FIGURES}
    key_figures = {label: {n: folder / f"{n}.png" for n in KEY_FIGURES
                           if (folder / f"{n}.png").is_file()}
                   for label, folder in figure_folders.items()}
    report_inputs = _digest(
        "report", sources, note, [str(folder) for folder in beside],
        _code(CODE["report"], CODE["job"], CODE["results"]),
        {label: _frame_digest(t) for label, t in tables.items()},
        sha256(out / "sumo_collisions.csv") if judged else None,
        {name: sha256(path) for name, path in own.items()},
        {label: {n: sha256(p) for n, p in figs.items()} for label, figs in key_figures.items()})
    if not stamps.fresh("report", report_inputs, ["report.html"]):
        entries = [FigureEntry(name, spec.caption, spec.claim, own[name])
                   for name, spec in FIGURES.items()]
        summaries = {name: res.summary().round(3) for name, res in data.items()}
        configs = {name: dumps_toml(res.config, res.version) for name, res in data.items()}
        captions = {n: f"{FIGURES[n].paper}: {FIGURES[n].caption}" for n in KEY_FIGURES}
        summary = summary_html({label: (verdict_counts(t), _headline(t))
                                for label, t in tables.items()}, key_figures, captions,
                               own=ours)
        extra = []
        if beside:
            extra.append((f"Reproduction table at the {', the '.join(tables)} constants",
                          comparison_html(comparison_table(tables), list(tables), beside)))
        if judged:
            sumo_table = pd.read_csv(out / "sumo_collisions.csv",
                                     dtype={"our_collisions_engine_alone": "Int64"})
            extra.append(("Collisions judged by SUMO",
                          sumo_html(sumo_table, paper_sumo.intro(sumo_table, job.seed))))
        else:
            extra.append(("Collisions judged by SUMO", sumo_html(None, note)))
        runtime = simulated_s + (time.perf_counter() - start)
        page = build_report(table, entries, configs, version(), runtime, summaries, RULES, extra,
                            summary)
        write_text(out / "report.html", page)
        stamps.record("report", report_inputs, ["report.html"])
    return list(FIGURES)


# ---------------------------------------------------------------- drawing the figures


IN_PLACE = 2  # at most this many figures to redraw: drawn here (a process takes ~2 s to start)


def figure_digest(name: str, job: Job, sources: Mapping[str, str]) -> str:
    """The inputs of figure `name`: the manifests of the experiments it draws (`sources`: name ->
    SHA-256 of its manifest), the job's curve runs, the plotting code and its libraries."""
    from ..viz.figures import FIGURES

    code = _code(CODE["figures"], CODE["style"]) + _libraries("matplotlib", "numpy", "pandas")
    return _digest("figure", name, job.runs_curves, code,
                   {k: sources.get(k) for k in FIGURES[name].data})


def _figure_paths(name: str) -> list[str]:
    return [f"figures/{name}.{ext}" for ext in ("png", "pdf")]


class Drawing:
    """The figures of a build, drawn in up to `workers` local processes (`LocalPool`) while this
    process goes on, or here (`workers` <= 1). A drawing process reads the data folders of the
    figures it draws (each once) and sends back the files' bytes; this process writes them
    (`_build`), so every file goes through its atomic writes and `build.json` records it as
    before. A figure asked for with other inputs than it was submitted with is drawn again.

    `ready(*names)`: experiments just saved; the figures whose experiments are all saved and
    whose files are not up to date are submitted then, so that they are drawn while the next
    experiments (and SUMO's section) run, and once all of `experiments` are saved, the
    reproduction table of them (its bootstrap and tests, `table`)."""

    def __init__(self, out: Path, job: Job, workers: int, experiments: Sequence[str] = ()):
        self.out, self.job, self.experiments = out, job, frozenset(experiments)
        self.pool = LocalPool(workers) if workers > 1 else None
        self.futures: dict[str, tuple[str, object]] = {}  # figure -> (its inputs, its future)
        self.table_future: tuple[dict, object] | None = None  # (the manifests, the future)
        self.saved: set[str] = set()
        self.asked = False  # whether `ready` was called (the plotting code is imported then)
        self._stamps: Stamps | None = None

    def __enter__(self) -> Drawing:
        if self.pool is not None:
            self.pool.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self.pool is not None:
            self.pool.__exit__(*exc)

    def submit(self, name: str, inputs: str) -> None:
        """Draw figure `name` of these inputs in a worker (nothing without workers)."""
        if self.pool is None or self.futures.get(name, ("",))[0] == inputs:
            return
        from ..viz.figures import FIGURES, draw_files

        folders = {k: str(self.out / "data" / k) for k in FIGURES[name].data}
        self.futures[name] = (inputs, self.pool.submit(draw_files, name, folders,
                                                       self.job.runs_curves))

    def ready(self, *experiments: str) -> None:
        from ..viz.figures import FIGURES

        self.asked = True
        self.saved.update(experiments)
        if self.pool is None:
            return
        if self._stamps is None:
            self._stamps = Stamps.read(self.out)
        sources: dict[str, str] = {}
        for name, spec in FIGURES.items():
            if name in self.futures or not set(spec.data) <= self.saved:
                continue
            for k in spec.data:
                if k not in sources:
                    sources[k] = sha256(self.out / "data" / k / MANIFEST)
            inputs = figure_digest(name, self.job, sources)
            if not self._stamps.fresh(f"figures/{name}", inputs, _figure_paths(name)):
                self.submit(name, inputs)
        if self.table_future is None and self.experiments and self.experiments <= self.saved:
            manifests = {k: sha256(self.out / "data" / k / MANIFEST) for k in self.experiments}
            folders = {k: str(self.out / "data" / k) for k in self.experiments}
            self.table_future = (manifests, self.pool.submit(table_of_folders, folders,
                                                             self.job.runs_curves))

    def table(self, sources: Mapping[str, str], data: Mapping[str, Results]
              ) -> pd.DataFrame | None:
        """The reproduction table of `data` if a worker made it from the same experiments
        (`sources`: name -> SHA-256 of its manifest), else None (to be made here)."""
        if self.table_future is None or set(data) != set(self.experiments):
            return None
        manifests, future = self.table_future
        if manifests != {k: sources.get(k) for k in self.experiments}:
            return None
        return LocalPool.result(future)

    def files(self, name: str, inputs: str, data: Mapping[str, Results]) -> tuple[bytes, bytes]:
        """The (PNG, PDF) bytes of figure `name` of these inputs: from its worker if it was
        submitted with them, else drawn here from `data`."""
        from ..viz.figures import FIGURES
        from ..viz.figures import figure_files as draw_here

        submitted = self.futures.pop(name, None)
        if submitted is not None and submitted[0] == inputs:
            return LocalPool.result(submitted[1])
        return draw_here(FIGURES[name].render(data, self.job.runs_curves))


def table_of_folders(folders: Mapping[str, str], curve_runs: int) -> pd.DataFrame:
    """The reproduction table of the results folders `folders` (name -> path): a worker's task."""
    return reproduction_table({k: load_results(Path(f)) for k, f in folders.items()},
                              curve_runs=curve_runs)


def besides(beside: Beside) -> list[Path]:
    """The --beside folders as a list (none, one or several)."""
    if beside is None:
        return []
    return [Path(beside)] if isinstance(beside, (str, Path)) else [Path(f) for f in beside]


def _beside_inputs(beside: list[Path]) -> list[dict] | None:
    """What the outputs read from the --beside folders: their jobs, tables and key figures."""
    if not beside:
        return None
    files = [JOB_FILE, "reproduction.csv"] + [f"figures/{n}.png" for n in KEY_FIGURES]
    return [{"folder": str(folder), "files": {f: sha256(folder / f) if (folder / f).is_file()
                                              else None for f in files}} for folder in beside]


# ---------------------------------------------------------------- what is up to date


class Stamps:
    """`build.json`: for each output, the digest of its inputs and the SHA-256 of every file it
    wrote, rewritten (through a temporary name) after each output is written. An output is fresh
    when both still match; an unreadable or edited `build.json` makes every output stale."""

    def __init__(self, out: Path, entries: dict, inputs: str | None = None):
        self.out, self.entries, self.inputs = out, entries, inputs
        self.asked: set[str] = set()  # the outputs this build made or found fresh

    @classmethod
    def read(cls, out: Path, force: bool = False) -> Stamps:
        """The stamps of `out` (none with `force`, so that every output is rebuilt)."""
        if force:
            return cls(out, {})
        try:
            stored = json.loads((out / BUILD).read_text(encoding="utf-8"))
            entries, inputs = stored["outputs"], stored.get("inputs")
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return cls(out, {})
        return cls(out, entries, inputs) if isinstance(entries, dict) else cls(out, {})

    def fresh(self, name: str, inputs: str, files: list[str] | None = None) -> bool:
        """Output `name` was last built from `inputs` and its files (`files`, if given, must be
        the ones recorded) are unchanged."""
        self.asked.add(name)
        entry = self.entries.get(name)
        if not isinstance(entry, dict) or entry.get("inputs") != inputs:
            return False
        recorded = entry.get("files")
        if not isinstance(recorded, dict) or (files is not None
                                              and sorted(recorded) != sorted(files)):
            return False
        try:
            return all(sha256(inside(self.out, f)) == digest for f, digest in recorded.items())
        except (OSError, ResultsError):
            return False

    def all_fresh(self) -> bool:
        """Every recorded output's files are as recorded (the whole build is up to date)."""
        return bool(self.entries) and all(
            isinstance(e, dict) and self.fresh(name, e.get("inputs"))
            for name, e in self.entries.items())

    def figures(self) -> list[str]:
        return [name.split("/", 1)[1] for name in self.entries if name.startswith("figures/")]

    def record(self, name: str, inputs: str, files: list[str]) -> None:
        self.asked.add(name)
        self.entries[name] = {"inputs": inputs, "files": {f: sha256(self.out / f) for f in files}}
        self.inputs = None  # the whole is up to date only once `done` says so
        self._write()

    def done(self, inputs: str) -> None:
        """Every output is now built from `inputs` (the digest of everything they depend on);
        outputs this build did not make (a comparison of an earlier --beside) are forgotten."""
        self.entries = {k: v for k, v in self.entries.items() if k in self.asked}
        self.inputs = inputs
        self._write()

    def _write(self) -> None:
        write_text(self.out / BUILD, json.dumps(
            {"cegt_version": version(), "inputs": self.inputs, "outputs": self.entries},
            indent=1, sort_keys=True) + "\n")


def _digest(*parts) -> str:
    """SHA-256 of JSON-serialisable parts (the inputs of one output)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode("utf-8")).hexdigest()


def _code(*paths: Path) -> list[str]:
    """The package version and the SHA-256 of each source file: editing the code that makes an
    output makes it stale."""
    return [version()] + [sha256(p) for p in paths]


def _libraries(*names: str) -> list[str]:
    """Versions of the libraries an output's bytes depend on (read without importing them)."""
    return [f"{n}=={metadata.version(n)}" for n in names]


def _frame_digest(table: pd.DataFrame) -> str:
    return _digest(to_csv(table))


def read_table(path: Path) -> pd.DataFrame:
    """A reproduction table as written to reproduction.csv."""
    return pd.read_csv(path, dtype={"paper": str})


def _headline(table: pd.DataFrame) -> pd.DataFrame | None:
    """The headline rows of a reproduction table; None for a table of another version's claims."""
    try:
        return headline(table)
    except ValueError:
        return None


def rebuild(out: Path, progress: bool = True, beside: Beside = None,
            draw_workers: int | None = None) -> Path:
    """`cegt report DIR`: rebuild every figure, table and the page from DIR/data without
    simulating (whether or not they are up to date), the figures in `draw_workers` processes."""
    job, data = load_job(out)
    return build_outputs(out, data, job, simulated_s=0.0, progress=progress, beside=beside,
                         sumo_data=load_sumo(out, job), force=True, draw_workers=draw_workers)


def load_table(folder: Path):
    """The job and the reproduction table of another `cegt paper` folder (for --beside)."""
    try:
        params = json.loads((folder / JOB_FILE).read_text(encoding="utf-8"))
        job = Job(**{k: params[k] for k in ("runs_collisions", "runs_curves", "seed", "quick")},
                  preset=params.get("preset", "default"))
        table = read_table(folder / "reproduction.csv")
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ResultsError(f"--beside {folder}: not a finished `cegt paper` folder "
                           f"({err.__class__.__name__})") from None
    return job, table


def _labels(job: Job, out: Path, others: list[Job], beside: list[Path]) -> list[str]:
    """This folder's label, then each --beside folder's: the presets, or, where two folders
    share a preset, the folders' paths."""
    presets = [job.preset] + [other.preset for other in others]
    if len(set(presets)) == len(presets):
        return presets
    return [str(out)] + [str(folder) for folder in beside]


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
