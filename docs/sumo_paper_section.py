"""The SUMO section of `cegt paper` alone, as the job runs it (`paper_sumo.run_all` in-process).

    PYTHONPATH=src python docs/sumo_paper_section.py [--runs-sumo 10]

The default job's two cases (Case 1, Case 2 at penalty -100), every policy, into a temporary
folder; prints the wall seconds and a digest of the results' Parquet tables and of the
collision table, so that two versions of the code can be compared for time and identity
(docs/performance.md, "The SUMO bridge on the compiled phases").
"""

from __future__ import annotations

import argparse
import hashlib
import json
import tempfile
import time
from pathlib import Path

from cegt.experiments import paper_sumo
from cegt.experiments.paper import paper_experiments
from cegt.results import load_results

TABLES = ("runs", "steps", "vehicles", "trajectories")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs-sumo", type=int, default=10)
    args = ap.parse_args()
    experiments = paper_sumo.sumo_experiments(paper_experiments(), args.runs_sumo)
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp)
        start = time.perf_counter()
        paper_sumo.run_all(experiments, 0, data)
        seconds = time.perf_counter() - start
        tables = hashlib.sha256(b"".join((data / e.name / f"{t}.parquet").read_bytes()
                                         for e in experiments for t in TABLES))
        judged = {e.name: load_results(data / e.name) for e in experiments}
        csv = paper_sumo.to_csv(paper_sumo.collision_table(experiments, judged, {}))
    print(json.dumps({"seconds": round(seconds, 2), "tables": tables.hexdigest()[:12],
                      "collision_table": hashlib.sha256(csv.encode()).hexdigest()[:12]}))


if __name__ == "__main__":
    main()
