"""Column-wise SHA-256 of the result tables, and the recorded values to compare them with."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pandas as pd

import cegt
from cegt import scenarios
from cegt.config import POLICY_NAMES

FILE = Path(__file__).with_name("hashes.json")
SEED, RUNS = 0, 10
TABLES = ("trajectories", "runs", "vehicles", "steps")


def column_hash(values: pd.Series) -> str:
    """SHA-256 of a column's values as a contiguous array (categories as their labels)."""
    if isinstance(values.dtype, pd.CategoricalDtype):
        values = values.astype(str)
    array = values.to_numpy()
    if array.dtype == object:
        data = "\x1f".join(map(str, array)).encode()
    else:
        data = np.ascontiguousarray(array).tobytes()
    return hashlib.sha256(data).hexdigest()[:16]


def table_hashes(results: cegt.Results) -> dict[str, dict[str, str]]:
    """{table: {column: hash}} of the tables of one simulation."""
    return {name: {col: column_hash(getattr(results, name)[col])
                   for col in getattr(results, name).columns} for name in TABLES}


def simulate(scenario: str, policy: str) -> cegt.Results:
    return cegt.simulate(scenario, policies=policy, runs=RUNS, seed=SEED)


def cases() -> list[tuple[str, str]]:
    return [(s, p) for s in scenarios.PRESETS for p in POLICY_NAMES]


def recorded() -> dict[str, dict[str, dict[str, str]]]:
    return json.loads(FILE.read_text())
