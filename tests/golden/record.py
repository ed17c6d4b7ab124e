"""Rewrite hashes.json from the engine as it is now (do this only for a change meant to move
results, and say why in the commit)."""

from __future__ import annotations

import json

from .hashes import FILE, cases, simulate, table_hashes

if __name__ == "__main__":
    data = {f"{s}/{p}": table_hashes(simulate(s, p)) for s, p in cases()}
    FILE.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    print(f"{len(data)} cases written to {FILE}")
