"""Results must not move: every preset x policy of main before the engine refactor, hash for hash.

tests/golden/hashes.json holds column-wise SHA-256 of the four tables (seed 0, 10 runs). A change
meant to move results rewrites it (`python -m tests.golden.record`) and says why in its commit.
"""

from __future__ import annotations

import pytest

from .golden.hashes import recorded, simulate, table_hashes

CASES = sorted(recorded())


@pytest.mark.parametrize("case", CASES)
def test_tables_hash_as_recorded(case):
    scenario, policy = case.split("/")
    want = recorded()[case]
    got = table_hashes(simulate(scenario, policy))
    moved = {f"{table}.{col}" for table in want for col in want[table]
             if got.get(table, {}).get(col) != want[table][col]}
    assert not moved, f"{case}: columns moved: {sorted(moved)}"
