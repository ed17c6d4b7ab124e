"""The paper's experiments as data (Section IV of the paper), and a resumable runner over local processes.

Each experiment is a (scenario, policies, runs, overrides) spec; its results go to
`DIR/data/NAME/`, a results folder like `cegt simulate` writes. A folder counts as finished when its
manifest verifies and its configuration equals the one asked for; a rerun skips it. Files are
written through temporary names and the manifest last, so a run killed at any moment loses no
finished experiment and never leaves one that looks finished but is not.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..api import resolve_config, simulate
from ..config import PAPER_POLICIES, Config, ConfigError, dumps_toml
from ..results import Results, ResultsError, inside, load_results, version
from .executor import map_tasks

ALL_POLICIES = PAPER_POLICIES  # the paper's five; the extensions (scripted, human) are not compared
PENALTIES = (-100, -200, -300)


@dataclass(frozen=True)
class Experiment:
    name: str
    scenario: str
    policies: tuple[str, ...]
    runs: int
    overrides: tuple[str, ...] = ()
    duration: float | None = None
    what: str = ""

    def config(self, seed: int) -> Config:
        return resolve_config(self.scenario, self.policies, self.runs, seed, self.duration,
                              self.overrides)

    @property
    def size(self) -> int:
        """Vehicle-steps to simulate (for progress bars)."""
        c = self.config(0)
        return len(self.policies) * c.run.runs * c.n_steps * c.vehicles.n_vehicles


def preset_cases(preset: str = "default") -> tuple[str, str]:
    """The scenario presets of Case 1 and Case 2 for a `cegt paper --preset` name: `default` is
    case1, case2; any other NAME is case1-NAME, case2-NAME (e.g. `calibrated`, `paper`)."""
    from ..config import ConfigError
    from ..scenarios import PRESETS

    if preset == "default":
        return "case1", "case2"
    cases = (f"case1-{preset}", f"case2-{preset}")
    if not all(c in PRESETS for c in cases):
        names = sorted({n.split("-", 1)[1] for n in PRESETS if n.startswith("case1-")
                        and "case2-" + n.split("-", 1)[1] in PRESETS})
        raise ConfigError(f"--preset {preset}: no presets {cases[0]} and {cases[1]}; allowed: "
                          f"default, {', '.join(names)}")
    return cases


def paper_experiments(runs_collisions: int = 100, runs_curves: int = 10,
                      quick: bool = False, preset: str = "default") -> list[Experiment]:
    """Every experiment of the paper's Section IV. Curves use the first `runs_curves` runs of the
    same simulations whose collisions are counted (runs are prefix-invariant). `preset` picks the
    scenario presets of both cases (`preset_cases`); the penalty sweep is applied on top."""
    runs = max(runs_collisions, runs_curves)
    duration = 4.0 if quick else None
    case1, case2 = preset_cases(preset)
    experiments = [
        Experiment("lane_change", case2, ("cegt",), 1,
                   ("lane_change.duration=8.14", "lane_change.probability=1.0"),
                   None if not quick else 9.0,
                   "Fig. 5: one quintic lane change of AV 3 over 8.14 s"),
        Experiment("case1", case1, ALL_POLICIES, runs, (), duration,
                   "Case 1, Fig. 6-14: one lane, four AVs"),
    ]
    for p in PENALTIES:
        experiments.append(Experiment(
            f"case2_p{-p}", case2, ALL_POLICIES, runs, (f"rewards.collision_penalty={p}",),
            duration, f"Case 2 at collision penalty {p}, Fig. 15-21"))
    return experiments


class Folders(Mapping):
    """Each experiment's Results by name, read from its folder the first time it is asked for.

    A rerun whose outputs are all up to date reads no table at all: the figures and tables that
    are rebuilt ask only for the experiments they draw on. The folders were checked (complete,
    verified) when the mapping was made; reading one verifies it again (`load_results`).
    """

    def __init__(self, folders: dict[str, Path]):
        self._folders = dict(folders)
        self._loaded: dict[str, Results] = {}

    def __getitem__(self, name: str) -> Results:
        if name not in self._loaded:
            self._loaded[name] = load_results(self._folders[name])
        return self._loaded[name]

    def __contains__(self, name) -> bool:  # without reading the folder
        return name in self._folders

    def __iter__(self) -> Iterator[str]:
        return iter(self._folders)

    def __len__(self) -> int:
        return len(self._folders)

    def folder(self, name: str) -> Path:
        return self._folders[name]


# ---------------------------------------------------------------- one experiment


def is_complete(folder: Path, config: Config) -> bool:
    """The folder holds a verified result of exactly this configuration."""
    try:
        stored = (folder / "config.toml").read_text(encoding="utf-8")
        load_manifest_ok = (folder / "manifest.json").is_file()
    except OSError:
        return False
    if not load_manifest_ok or stored != dumps_toml(config, version()):
        return False
    from ..results import verify

    try:
        verify(folder)
    except ResultsError:
        return False
    return True


def run_experiment(exp: Experiment, seed: int, folder: Path,
                   progress: Callable[[int], None] | None = None) -> str:
    """Simulate one experiment and save it; returns its name (runs in a worker process).
    `progress(n)` is called as vehicle-steps are done (in-process runs only)."""
    results = simulate(exp.config(seed), progress=progress)
    results.save(folder)
    return exp.name


def check_configs(experiments: list[Experiment], seed: int) -> None:
    """Resolve every experiment's configuration up front, so bad input fails before any run,
    with the experiment named in the message."""
    for exp in experiments:
        try:
            exp.config(seed)
        except ConfigError as err:
            raise ConfigError(f"{exp.what}: {err}") from None


def pending(experiments: list[Experiment], seed: int, data_dir: Path,
            on_done: Callable[[Experiment, bool], None] | None = None) -> list[Experiment]:
    """The experiments whose folder under `data_dir` is not complete; `on_done(e, True)` for the
    others (complete, skipped)."""
    todo = [e for e in experiments if not is_complete(data_dir / e.name, e.config(seed))]
    if on_done is not None:
        for e in experiments:
            if e not in todo:
                on_done(e, True)
    return todo


def run_points(run: Callable[[Experiment, int, Path], str], todo: list[Experiment], seed: int,
               data_dir: Path, workers: int = 1, scheduler: str | None = None,
               on_done: Callable[[Experiment, bool], None] | None = None) -> None:
    """`run(e, seed, data_dir / e.name)` for each experiment, where asked; each saves itself."""
    map_tasks(run, [(e, seed, data_dir / e.name) for e in todo], workers, scheduler,
              on_done=None if on_done is None else lambda i, _: on_done(todo[i], False))


def run_all(experiments: list[Experiment], seed: int, data_dir: Path, workers: int = 1,
            on_start: Callable[[Experiment], None] | None = None,
            on_done: Callable[[Experiment, bool], None] | None = None,
            scheduler: str | None = None,
            on_progress: Callable[[Experiment, int], None] | None = None) -> Folders:
    """Run what is not complete yet (in `workers` processes or on a Dask scheduler); returns every
    experiment's Results, each read when first used. Each experiment is saved by the worker as
    soon as it finishes."""
    for e in experiments:
        inside(data_dir, e.name)  # an experiment's folder never lands outside data_dir
    data_dir.mkdir(parents=True, exist_ok=True)
    todo = pending(experiments, seed, data_dir, on_done)
    # Largest first, so the long experiments do not end up last on one worker.
    todo = sorted(todo, key=lambda e: -e.size) if workers > 1 or scheduler else todo
    if on_start is not None and todo:
        on_start(todo[0])
    in_process = (workers <= 1 or len(todo) <= 1) and not scheduler
    tasks = [(e, seed, data_dir / e.name) + ((lambda n, e=e: on_progress(e, n)),)
             if in_process and on_progress is not None else (e, seed, data_dir / e.name)
             for e in todo]
    map_tasks(run_experiment, tasks, workers, scheduler,
              on_done=None if on_done is None else lambda i, _: on_done(todo[i], False))
    return Folders({e.name: data_dir / e.name for e in experiments})
