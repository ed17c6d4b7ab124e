"""Results: recorded batches as pandas tables, and a results folder in and out.

A folder holds `config.toml` (the fully resolved configuration and the package version),
`trajectories.parquet`, `runs.parquet`, `vehicles.parquet`, `steps.parquet` and `manifest.json`
(SHA-256 of every file). Each file is written under a temporary name and renamed into place, so an
interrupted write never leaves a file that looks complete.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np
import pandas as pd

from .config import Config, ConfigError, dumps_toml, load_toml
from .policies.base import DECISION_NAMES
from .policies.mixed import driver_categories, driver_codes
from .simulate import BatchResult, field_dtype, trajectory_fields

TABLES = ("trajectories", "runs", "vehicles", "steps")
# Columns every reader relies on (README, "Output format"); a table without one of them was not
# written by this version of cegt.
REQUIRED_COLUMNS = {
    "trajectories": ("policy", "run", "step", "t", "vehicle", "driver", "lane", "target_lane", "x",
                     "y", "v", "a", "gap", "ttc", "ttc_signed", "reward", "cum_reward", "causal_influence",
                     "p_imitation", "decision", "in_collision", "changing_lane"),
    "runs": ("policy", "run", "seed", "collisions", "contact_steps", "min_gap", "min_ttc",
             "time_ttc_below_4s", "mean_speed", "total_reward", "lane_changes", "imitation_share"),
    "vehicles": ("policy", "run", "vehicle", "driver", "mean_speed", "total_reward",
                 "collisions"),
    "steps": ("policy", "run", "step", "c_bar", "e_causal", "colliding_pairs", "collision_events"),
}


class ResultsError(ValueError):
    """A results folder is missing, unreadable or does not match its manifest."""


def version() -> str:
    from . import __version__

    return __version__


@dataclass(frozen=True)
class Results:
    """Tables of one or more policies on common runs, with the configuration that made them."""

    config: Config
    trajectories: pd.DataFrame
    runs: pd.DataFrame
    vehicles: pd.DataFrame
    steps: pd.DataFrame
    version: str

    def save(self, folder: str | Path) -> Path:
        return save(self, folder)

    def summary(self) -> pd.DataFrame:
        """Mean per policy of the headline per-run metrics."""
        cols = ["collisions", "contact_steps", "min_gap", "time_ttc_below_4s", "mean_speed",
                "total_reward", "lane_changes", "imitation_share"]
        groups = self.runs.groupby("policy", observed=True, sort=False)
        table = groups[cols].mean()
        # A run without any closing pair has min_ttc = inf: never average infinities.
        table.insert(3, "median_min_ttc", groups["min_ttc"].median())
        table.insert(0, "runs", self.runs.groupby("policy", observed=True, sort=False).size())
        return table


# ---------------------------------------------------------------- arrays -> tables


def _policy_column(name: str, size: int, policies: tuple[str, ...]) -> pd.Categorical:
    return pd.Categorical.from_codes(np.full(size, policies.index(name)), categories=list(policies))


def driver_column(config: Config, policy: str, seed: int, runs: np.ndarray,
                  policies: tuple[str, ...], steps: int = 1) -> pd.Categorical:
    """Each vehicle's driver (`policies.mixed`), rows ordered by (run, step, vehicle) over
    `steps` steps; the categories are every driver of the comparison."""
    categories = driver_categories(config, policies)
    codes = driver_codes(config, policy, seed, runs, categories)
    rows = np.broadcast_to(codes[:, None, :], (len(runs), steps, codes.shape[1])).reshape(-1)
    return pd.Categorical.from_codes(rows, categories=list(categories))


def trajectory_table(config: Config, policy: str, block: dict[str, np.ndarray],
                     kept: np.ndarray, runs: np.ndarray, policies: tuple[str, ...],
                     seed: int | None = None) -> pd.DataFrame:
    """Kept steps (kept steps, runs, vehicles) as rows ordered by (run, step, vehicle).

    `seed` (default `run.seed`) draws the drivers of a mix (the `driver` column)."""
    t1, b, n = len(kept), len(runs), config.vehicles.n_vehicles
    traj = {k: np.swapaxes(v, 0, 1).reshape(-1) for k, v in block.items()}
    stepi = np.tile(np.repeat(kept, n), b)
    kind = traj.pop("kind", np.zeros(0, np.int8)).astype(np.int64)
    seed = config.run.seed if seed is None else seed
    return pd.DataFrame({
        "policy": _policy_column(policy, stepi.size, policies), "run": np.repeat(runs, t1 * n),
        "step": stepi, "t": stepi * config.dynamics.dt,
        "vehicle": np.tile(np.arange(1, n + 1), b * t1),
        "driver": driver_column(config, policy, seed, runs, policies, t1), **traj,
        "decision": pd.Categorical.from_codes(kind, categories=list(DECISION_NAMES)),
    })


def tables(config: Config, policy: str, batch: BatchResult, seed: int,
           policies: tuple[str, ...]) -> dict[str, pd.DataFrame]:
    """The four tables of one policy's batch, rows ordered by (run, step, vehicle)."""
    t1 = config.n_steps + 1
    b, n = len(batch.runs), config.vehicles.n_vehicles
    dt = config.dynamics.dt
    block = batch.trajectories or empty_block(config)
    trajectories = trajectory_table(config, policy, block, batch.kept_steps, batch.runs, policies,
                                    seed)
    steps = pd.DataFrame({
        "policy": _policy_column(policy, b * t1, policies), "run": np.repeat(batch.runs, t1),
        "step": np.tile(np.arange(t1), b), "t": np.tile(np.arange(t1), b) * dt,
        **{k: np.swapaxes(v, 0, 1).reshape(-1) for k, v in batch.steps.items()}})
    runs = pd.DataFrame({"policy": _policy_column(policy, b, policies), "run": batch.runs,
                         "seed": np.full(b, seed), **batch.run_summary})
    vehicles = pd.DataFrame({
        "policy": _policy_column(policy, b * n, policies), "run": np.repeat(batch.runs, n),
        "vehicle": np.tile(np.arange(1, n + 1), b),
        "driver": driver_column(config, policy, seed, batch.runs, policies),
        **{k: v.reshape(-1) for k, v in batch.vehicle_summary.items()}})
    return {"trajectories": trajectories, "runs": runs, "vehicles": vehicles, "steps": steps}


def empty_block(config: Config) -> dict[str, np.ndarray]:
    """No kept step: every trajectory field with zero rows, so the table keeps its columns."""
    n = config.vehicles.n_vehicles
    return {name: np.zeros((0, 0, n), dtype=field_dtype(name))
            for name in trajectory_fields(config)}


def concat(parts: list[dict[str, pd.DataFrame]]) -> dict[str, pd.DataFrame]:
    out = {}
    for name in TABLES:
        frames = [p[name] for p in parts]
        table = pd.concat(frames, ignore_index=True)
        out[name] = table
    return out


# ---------------------------------------------------------------- folders


def atomic_write(path: Path, write) -> None:
    """Write through a temporary file in the same folder, then rename over `path`.

    `write(tmp)` writes the whole file to the temporary path `tmp` (whose suffix is `.tmp`, so a
    writer that infers the format from the name must be given it). A reader never sees a partly
    written file under `path`; a failure (a full disk) leaves the old file, if any, in place.
    """
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o644)
        _fsync(tmp)  # the content is on disk before the name is: a crash never leaves it empty
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


_atomic_write = atomic_write


def _fsync(path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def remove_stale_temporaries(folder: Path) -> None:
    """Delete temporary files a killed writer left in `folder` (`.NAME.*.tmp`)."""
    for tmp in folder.glob(".*.tmp"):
        tmp.unlink(missing_ok=True)


def write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_manifest(folder: Path, names: list[str]) -> None:
    """`folder/manifest.json`: the SHA-256 of each named file (paths relative to `folder`)."""
    manifest = {"cegt_version": version(),
                "files": {name: sha256(folder / name) for name in sorted(names)}}
    write_text(folder / "manifest.json", json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def save(results: Results, folder: str | Path) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    # The manifest marks a complete folder: drop the old one before any file changes.
    (folder / "manifest.json").unlink(missing_ok=True)
    remove_stale_temporaries(folder)
    write_text(folder / "config.toml", dumps_toml(results.config, results.version))
    for name in TABLES:
        table = getattr(results, name)
        atomic_write(folder / f"{name}.parquet",
                      lambda p, t=table: t.to_parquet(p, index=False, engine="pyarrow"))
    write_manifest(folder, ["config.toml"] + [f"{name}.parquet" for name in TABLES])
    return folder


class FolderWriter:
    """A results folder written while simulating, for runs too large to hold in memory.

    Kept trajectories are appended to trajectories.parquet in row groups of exactly
    `simulate.STREAM_BLOCK_ROWS` rows (the last one shorter), rows ordered by (policy, run, step,
    vehicle) as long as each batch hands over whole runs or is a single run (`api.simulate`
    sizes its batches so); so the file's bytes do not depend on the batching. The small tables
    and the manifest are written at `close`. Until then the trajectories are a hidden temporary
    file, so nothing looks complete; `abort` (any exception inside `with`) removes it, and the
    folder if this writer made it.
    """

    def __init__(self, folder: str | Path, config: Config):
        self.folder, self.config = Path(folder), config
        self.made = not self.folder.exists()
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / "manifest.json").unlink(missing_ok=True)
        remove_stale_temporaries(self.folder)
        fd, tmp = tempfile.mkstemp(dir=self.folder, prefix=".trajectories.parquet.", suffix=".tmp")
        os.close(fd)
        self.tmp = Path(tmp)
        self.writer = None
        self.pending: list[pd.DataFrame] = []  # rows not yet in a full row group

    def __enter__(self) -> FolderWriter:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is not None:
            self.abort()

    def sink(self, policy: str, runs: np.ndarray):
        """The Recorder sink of one batch of `policy`."""
        def write(block: dict[str, np.ndarray], kept: np.ndarray) -> None:
            self._write(trajectory_table(self.config, policy, block, kept, runs,
                                         self.config.run.policies))
        return write

    def _write(self, table: pd.DataFrame, last: bool = False) -> None:
        """Queue `table`; write every full row group (and, if `last`, the rest)."""
        from .simulate import STREAM_BLOCK_ROWS

        self.pending.append(table)
        rows = sum(len(t) for t in self.pending)
        if rows < STREAM_BLOCK_ROWS and not last:
            return
        queued = pd.concat(self.pending, ignore_index=True) if len(self.pending) > 1 else table
        full = len(queued) // STREAM_BLOCK_ROWS * STREAM_BLOCK_ROWS
        stop = len(queued) if last else full
        for start in range(0, stop, STREAM_BLOCK_ROWS):
            self._row_group(queued.iloc[start:start + STREAM_BLOCK_ROWS])
        self.pending = [] if last or full == len(queued) else [queued.iloc[full:]]

    def _row_group(self, table: pd.DataFrame) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        arrow = pa.Table.from_pandas(table, preserve_index=False)
        if self.writer is None:
            self.writer = pq.ParquetWriter(self.tmp, arrow.schema)
        self.writer.write_table(arrow, row_group_size=len(table) or None)

    def close(self, parts: list[dict[str, pd.DataFrame]], version_: str) -> Results:
        """Write the other tables, move the trajectories into place, then the manifest."""
        data = concat(parts)
        self._write(data["trajectories"], last=True)  # empty: the rest, or every column
        if self.writer is None:
            self._row_group(data["trajectories"])
        self.writer.close()
        write_text(self.folder / "config.toml", dumps_toml(self.config, version_))
        for name in TABLES[1:]:
            atomic_write(self.folder / f"{name}.parquet",
                         lambda p, t=data[name]: t.to_parquet(p, index=False, engine="pyarrow"))
        os.chmod(self.tmp, 0o644)
        _fsync(self.tmp)
        os.replace(self.tmp, self.folder / "trajectories.parquet")
        write_manifest(self.folder, ["config.toml"] + [f"{name}.parquet" for name in TABLES])
        data["trajectories"] = data["trajectories"].iloc[:0]
        return Results(config=self.config, version=version_, **data)

    def abort(self) -> None:
        if self.writer is not None:
            with contextlib.suppress(Exception):
                self.writer.close()
        self.tmp.unlink(missing_ok=True)
        if self.made:
            with contextlib.suppress(OSError):
                self.folder.rmdir()  # only if empty: never remove what someone else put there


def _is_inside_name(name) -> bool:
    """A relative path below the folder: no absolute path, no empty, `.` or `..` part, no
    backslash or NUL."""
    if not isinstance(name, str) or not name or "\\" in name or "\0" in name:
        return False
    return not PurePosixPath(name).is_absolute() and all(
        part not in ("", ".", "..") for part in name.split("/"))


def inside(folder: Path, name: str) -> Path:
    """`folder / name` for a name derived from data (an experiment, a figure), refusing any name
    that would put the file outside `folder`."""
    if not _is_inside_name(name):
        raise ResultsError(f"{name!r}: not a name for a file inside {folder}")
    return Path(folder) / name


def verify(folder: Path, names: list[str] | None = None) -> dict:
    """Check every file (or only `names`) against the manifest; ResultsError naming the first that
    does not match. A manifest that names a file outside the folder is refused."""
    manifest_path = folder / "manifest.json"
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        files = manifest["files"]
        if not isinstance(files, dict):
            raise TypeError("files is not a table")
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ResultsError(f"{folder}: not a readable results folder (manifest.json: "
                           f"{err.__class__.__name__})") from None
    for name, digest in files.items():
        if not _is_inside_name(name):
            raise ResultsError(f"{folder}: manifest.json names {name!r}, outside the folder")
        if names is not None and name not in names:
            continue
        path = folder / name
        if not path.is_file():
            raise ResultsError(f"{folder}: {name} is missing (listed in manifest.json)")
        if sha256(path) != digest:
            raise ResultsError(f"{folder}: {name} does not match its checksum in manifest.json")
    return manifest


def in_order(trajectories: pd.DataFrame) -> pd.DataFrame:
    """Rows ordered by (policy, run, step, vehicle), as in memory (a streamed file is grouped by
    blocks of steps); a table already in that order is returned as it is."""
    keys = ["policy", "run", "step", "vehicle"]
    if trajectories.empty or not set(keys) <= set(trajectories.columns):
        return trajectories
    codes = [trajectories[k].cat.codes.to_numpy() if k == "policy" else trajectories[k].to_numpy()
             for k in keys]
    order = np.lexsort(codes[::-1])
    if np.all(order[1:] > order[:-1]):
        return trajectories
    return trajectories.take(order).reset_index(drop=True)


def load_results(folder: str | Path) -> Results:
    """Read a results folder written by `cegt simulate` (checked against its manifest)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ResultsError(f"{folder}: no such results folder")
    manifest = verify(folder)
    written_by = manifest.get("cegt_version")
    if written_by != version():
        raise ResultsError(f"{folder}: written by cegt {written_by}, this is cegt {version()}; "
                           "rerun the command that made it")
    expected = {"config.toml"} | {f"{name}.parquet" for name in TABLES}
    missing = sorted(expected - set(manifest["files"]))
    if missing:
        raise ResultsError(f"{folder}: {missing[0]} is not listed in manifest.json (an incomplete "
                           "results folder)")
    try:
        config = load_toml(folder / "config.toml")
        data = {name: pd.read_parquet(folder / f"{name}.parquet") for name in TABLES}
    except ConfigError as err:
        raise ResultsError(f"{folder}: {err}") from None
    except (OSError, ValueError) as err:
        raise ResultsError(f"{folder}: unreadable table ({err.__class__.__name__}: {err})") \
            from None
    data["trajectories"] = in_order(data["trajectories"])
    for name, columns in REQUIRED_COLUMNS.items():
        lacking = [c for c in columns if c not in data[name].columns]
        if lacking:
            raise ResultsError(f"{folder}: {name}.parquet lacks column(s) {', '.join(lacking)} "
                               "(written by another version of cegt?)")
    return Results(config=config, version=manifest.get("cegt_version", "unknown"), **data)
