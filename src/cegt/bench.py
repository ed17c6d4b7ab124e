"""`cegt bench`: vehicle-steps per second and peak memory of the engine, with two references.

Each case runs in a fresh subprocess, so its peak resident memory is its own; the time is the
median over repetitions of the simulation alone (start-up, compilation and tables excluded; each
repetition's time is listed too: the first of a process pays for fresh memory, later ones reuse
the storage a released batch leaves, as a long study does, cegt.storage). The
references, measured in the same invocation: the literal per-vehicle implementation of the tests
(`tests/reference.py`, when the source tree is present) and SUMO's own Krauss model driving the
same road and vehicle count through libsumo (when the extra `cegt[sumo]` is installed).
"""

from __future__ import annotations

import importlib.util
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from . import kernels, sumo
from .api import resolve_config, simulate
from .policies import make_policy
from .results import write_text
from .simulate import simulate_batch

POLICIES = ("cegt", "egt", "nash", "stackelberg", "idm")


@dataclass(frozen=True)
class Case:
    case: str  # case1 | highway
    policy: str  # a policy, "reference" or "sumo-krauss"
    vehicles: int
    runs: int
    steps: int
    repetitions: int
    recording: str = "memory"  # memory: every step kept in memory; streamed: to Parquet on disk

    def overrides(self) -> list[str]:
        if self.case == "highway":
            return [f"vehicles.n_vehicles={self.vehicles}", "road.n_lanes=3"]
        return []


def cases(quick: bool = False) -> list[Case]:
    # Five: the first of a process pays for fresh memory, and on a shared host any one can be
    # slowed by other tenants; the median of five stands both.
    reps = 1 if quick else 5
    runs = 200 if quick else 1000
    sizes = (100, 1000) if quick else (100, 1000, 10000)
    out = [Case("case1", p, 4, runs, 100, reps) for p in POLICIES]
    out.append(Case("case1", "reference", 4, 2 if quick else 5, 100, 1))
    for n in sizes:
        for p in POLICIES:
            out.append(Case("highway", p, n, 1, 100, reps))
        out.append(Case("highway", "sumo-krauss", n, 1, 100, reps))
    # The memory target: 10,000 vehicles for 1,000 steps, every step streamed to Parquet.
    out.append(Case("highway", "cegt", 10000, 1, 100 if quick else 1000, 1, "streamed"))
    return out


def _reference_module():
    here = Path(__file__).resolve()
    for parent in here.parents:
        candidate = parent / "tests" / "reference.py"
        if candidate.is_file():
            spec = importlib.util.spec_from_file_location("cegt_reference", candidate)
            module = importlib.util.module_from_spec(spec)
            sys.modules[spec.name] = module  # its dataclasses look their module up
            spec.loader.exec_module(module)
            return module
    return None


def measure(case: Case) -> dict:
    """Run one case in this process; a dict for one JSON line (None values when unavailable)."""
    policy = case.policy if case.policy in POLICIES else "cegt"
    config = resolve_config(case.case, policy, case.runs, 0, case.steps * 0.1, case.overrides())
    runs = np.arange(case.runs)
    times = []
    note = ""
    if case.policy == "reference":
        ref = _reference_module()
        if ref is None:
            return {**asdict(case), "vehicle_steps_per_s": None, "peak_rss_mb": None,
                    "note": "tests/reference.py not found (installed without the source tree)"}
        start = time.perf_counter()
        for r in runs:
            ref.simulate_run(config, "cegt", 0, int(r))
        times.append(time.perf_counter() - start)
    elif case.policy == "sumo-krauss":
        if not sumo.available():
            return {**asdict(case), "vehicle_steps_per_s": None, "peak_rss_mb": None,
                    "note": "SUMO extra not installed: pip install 'cegt[sumo]'"}
        krauss = sumo.bridge.krauss_seconds
        times = [krauss(config, runs) for _ in range(case.repetitions)]
        note = "SUMO Krauss through libsumo, same road and vehicles"
    elif case.recording == "streamed":
        simulate(config, duration=0.1)  # compile and warm up
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            simulate(config, out=Path(tmp) / "results")
            times.append(time.perf_counter() - start)
        note = "simulation and writing trajectories.parquet (every step), streamed in row groups"
    else:
        p = make_policy(policy, config)
        simulate_batch(config, p, 0, runs[:1])  # compile and warm up
        for _ in range(case.repetitions):
            start = time.perf_counter()
            batch = simulate_batch(config, p, 0, runs)
            times.append(time.perf_counter() - start)
            batch.release()  # as api.simulate does once its tables are made
    seconds = statistics.median(times)
    vehicle_steps = case.vehicles * case.runs * config.n_steps
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {**asdict(case), "seconds": round(seconds, 9),  # ns: the throughput below is exact to it
            "repetition_seconds": [round(t, 6) for t in times],  # in order: the first pays faults
            "vehicle_steps_per_s": round(vehicle_steps / seconds, 1),
            "peak_rss_mb": round(peak, 1), "kernels": "numba" if kernels.enabled() else "numpy",
            **({"note": note} if note else {})}


def run(quick: bool = False, json_path: str | None = None, echo=print) -> list[dict]:
    """Every case in its own subprocess; one JSON line per case, echoed as it finishes."""
    lines = []
    for case in cases(quick):
        code = ("import json,sys; from cegt.bench import Case, measure; "
                f"print(json.dumps(measure(Case(**{asdict(case)!r}))))")
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        if proc.returncode != 0:
            row = {**asdict(case), "vehicle_steps_per_s": None, "peak_rss_mb": None,
                   "error": proc.stderr.strip().splitlines()[-1] if proc.stderr else "failed"}
        else:
            row = json.loads(proc.stdout.strip().splitlines()[-1])
        lines.append(row)
        echo(json.dumps(row))
    if json_path:
        write_text(Path(json_path), "".join(json.dumps(r) + "\n" for r in lines))
    return lines
