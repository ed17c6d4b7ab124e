"""Hashes of every preset x every policy (seed 0, 10 runs) recorded on main before the engine
refactor: the results that must not move. `python -m tests.golden.record` rewrites the file."""
