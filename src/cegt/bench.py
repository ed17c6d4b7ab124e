"""`cegt bench`: vehicle-steps per second and peak memory of the engine, beside its references.

Each case runs in a fresh subprocess, so its peak resident memory is its own; the time is the
median over repetitions of the simulation alone (start-up, compilation and tables excluded; each
repetition's time is listed too: the first of a process pays for fresh memory, later ones reuse
the storage a released batch leaves, as a long study does, cegt.storage). The
references, measured in the same invocation: the literal per-vehicle implementation of the tests
(`tests/reference.py`, when the source tree is present), SUMO's own Krauss model driving the
same road and vehicle count through libsumo (when the extra `cegt[sumo]` is installed), and
`limit`, the bare 41-trial speed choice in one compiled loop (`cegt.bench_limit`): the ceiling of
the rule on this machine. Beside the built-in drivers: `mixed` (30 % CEGT among IDM, the
`[drivers]` section) and `external`, the example outside driver `examples/slow_follower.py` (when
the source tree is present); `sumo-bridge`, CEGT deciding while SUMO moves the vehicles. The `rl`
cases (`cegt.bench_rl`) time the vector env cegt/Highway-v0 at 1,024 envs and at 1 env beside
highway-env's highway-fast-v0 on its matched configuration (the RL extras installed).

After the cases, `ratios` computes the targets of the engine issue from the rows of the same
invocation (absolute figures drift with the host's load; ratios measured together much less), one
JSON line each with its target and whether it is met. `cegt bench --scenes` (`scenes`) measures
instead the highway scenes of `cegt stress` at 1,000 vehicles against the plain highway, per
driver, in one process (docs/stress.md).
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

from . import bench_rl, kernels, sumo
from .api import resolve_config, simulate
from .policies import make_policy
from .results import write_text
from .simulate import simulate_batch

POLICIES = ("cegt", "egt", "nash", "stackelberg", "idm")
EXTERNAL = "examples.slow_follower:SlowFollower"  # the example outside driver of the source tree
MIXED = ("drivers.share=0.3", "drivers.background=idm")  # 30 % CEGT among IDM


@dataclass(frozen=True)
class Case:
    case: str  # case1 | highway
    policy: str  # a policy, "reference", "sumo-krauss", "sumo-bridge", "limit", "mixed", "external"
    vehicles: int
    runs: int
    steps: int
    repetitions: int
    recording: str = "memory"  # memory: every step kept in memory; streamed: to Parquet on disk

    def overrides(self) -> list[str]:
        mix = list(MIXED) if self.policy == "mixed" else []
        if self.case == "highway":
            return [f"vehicles.n_vehicles={self.vehicles}", "road.n_lanes=3", *mix]
        return mix


def cases(quick: bool = False) -> list[Case]:
    # Five: the first of a process pays for fresh memory, and on a shared host any one can be
    # slowed by other tenants; the median of five stands both.
    reps = 1 if quick else 5
    runs = 200 if quick else 1000
    sizes = (100, 1000) if quick else (100, 1000, 10000)
    out = [Case("case1", p, 4, runs, 100, reps) for p in (*POLICIES, "limit")]
    out.append(Case("case1", "reference", 4, 2 if quick else 5, 100, 1))
    for n in sizes:
        for p in POLICIES:
            out.append(Case("highway", p, n, 1, 100, reps))
        if n == 1000:  # the mix and the outside driver beside the pure runs of the same road
            out += [Case("highway", "mixed", n, 1, 100, reps),
                    Case("highway", "external", n, 1, 100, reps)]
        out.append(Case("highway", "sumo-krauss", n, 1, 100, reps))
        if n == 1000:  # CEGT deciding, SUMO moving the same vehicles (the bridge)
            out.append(Case("highway", "sumo-bridge", n, 1, 100, reps))
    # The RL targets: the vector env at 1,024 envs and at 1 env beside highway-env (bench_rl).
    vehicles, steps = bench_rl.VEHICLES, 10 if quick else 30
    out += [Case("rl", "highway-env", vehicles, 1, steps, reps),
            Case("rl", "cegt", vehicles, 1024, 4 if quick else 20, reps),
            Case("rl", "engine", vehicles, 1024, 4 if quick else 20, reps),
            Case("rl", "cegt", vehicles, 1, 5 * steps, reps)]
    # A recorded scene (extra cegt[commonroad]): 25 vehicles, 100 steps, beside the highway of 25.
    out += [Case("realtraffic", "cegt", 25, 1, 100, reps), Case("highway", "cegt", 25, 1, 100, reps)]
    # The memory target: 10,000 vehicles for 1,000 steps, every step streamed to Parquet.
    out.append(Case("highway", "cegt", 10000, 1, 100 if quick else 1000, 1, "streamed"))
    return out


def _source_file(relative: str) -> Path | None:
    """`relative` in the source tree this module was loaded from, or None (an installed copy)."""
    for parent in Path(__file__).resolve().parents:
        if (parent / relative).is_file():
            return parent / relative
    return None


def _reference_module():
    candidate = _source_file("tests/reference.py")
    if candidate is not None:
        spec = importlib.util.spec_from_file_location("cegt_reference", candidate)
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # its dataclasses look their module up
        spec.loader.exec_module(module)
        return module
    return None


def _external_driver() -> str | None:
    """The example outside driver's name, with the source tree on sys.path; None without it."""
    example = _source_file("examples/slow_follower.py")
    if example is None:
        return None
    root = str(example.parent.parent)
    if root not in sys.path:
        sys.path.insert(0, root)
    return EXTERNAL


def measure(case: Case) -> dict:
    """Run one case in this process; a dict for one JSON line (None values when unavailable)."""
    def missing(note: str) -> dict:
        return {**asdict(case), "vehicle_steps_per_s": None, "peak_rss_mb": None, "note": note}

    if case.case == "rl":
        return _measure_rl(case)
    policy = case.policy if case.policy in POLICIES else "cegt"
    note = ""
    if case.policy == "external":
        policy = _external_driver()
        if policy is None:
            return missing("examples/slow_follower.py not found (installed without the source "
                           "tree)")
        note = f"outside driver {policy} (numpy, one call per step), every vehicle"
    elif case.policy == "mixed":
        note = "30 % cegt among idm (" + ", ".join(MIXED) + ")"
    if case.case == "realtraffic":
        return _measure_scene(case)
    config = resolve_config(case.case, policy, case.runs, 0, case.steps * 0.1, case.overrides())
    runs = np.arange(case.runs)
    times = []
    if case.policy == "limit":
        from . import bench_limit
        from .state import initial_state

        if not bench_limit.available():
            return missing("numba not installed")
        state = initial_state(config, 0, runs)
        bench_limit.run(config, state.x[:1], state.v[:1], 2)  # compile and warm up
        for _ in range(case.repetitions):
            start = time.perf_counter()
            bench_limit.run(config, state.x, state.v, config.n_steps)
            times.append(time.perf_counter() - start)
        note = ("bare 41-trial choice, eq. 11-12 terms only, no recording (cegt.bench_limit)")
    elif case.policy == "reference":
        ref = _reference_module()
        if ref is None:
            return missing("tests/reference.py not found (installed without the source tree)")
        start = time.perf_counter()
        for r in runs:
            ref.simulate_run(config, "cegt", 0, int(r))
        times.append(time.perf_counter() - start)
    elif case.policy == "sumo-krauss":
        if not sumo.available():
            return missing("SUMO extra not installed: pip install 'cegt[sumo]'")
        krauss = sumo.bridge.krauss_seconds
        times = [krauss(config, runs) for _ in range(case.repetitions)]
        note = "SUMO Krauss through libsumo, same road and vehicles"
    elif case.policy == "sumo-bridge":
        if not sumo.available():
            return missing("SUMO extra not installed: pip install 'cegt[sumo]'")
        bridge = sumo.bridge.bridge_seconds
        times = [bridge(config, runs, make_policy("cegt", config))
                 for _ in range(case.repetitions)]
        note = "CEGT deciding through the SUMO bridge (SUMO moves), same road and vehicles"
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
    return _row(case, times, case.vehicles * case.runs * config.n_steps, note)


def _row(case: Case, times: list[float], vehicle_steps: int, note: str, **extra) -> dict:
    seconds = statistics.median(times)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {**asdict(case), "seconds": round(seconds, 9),  # ns: the throughput below is exact to it
            "repetition_seconds": [round(t, 6) for t in times],  # in order: the first pays faults
            "vehicle_steps_per_s": round(vehicle_steps / seconds, 1),
            "peak_rss_mb": round(peak, 1), "kernels": "numba" if kernels.enabled() else "numpy",
            **extra, **({"note": note} if note else {})}


def _measure_rl(case: Case) -> dict:
    """An RL case (bench_rl): `runs` is the number of envs, `steps` env steps per repetition."""
    ok, why = (bench_rl.highway_env_available() if case.policy == "highway-env"
               else bench_rl.available())
    if not ok:
        return {**asdict(case), "vehicle_steps_per_s": None, "peak_rss_mb": None, "note": why}
    if case.policy == "highway-env":
        times = [bench_rl.highway_env_seconds(case.steps) for _ in range(case.repetitions)]
        note = "highway-env highway-fast-v0, one env, its IDM/MOBIL traffic, random actions"
    elif case.policy == "engine":
        times = [bench_rl.engine_seconds(case.runs, case.steps) for _ in range(case.repetitions)]
        note = "the engine's step alone on the vector env's batch (no env layer)"
    else:
        times = [bench_rl.cegt_seconds(case.runs, case.steps) for _ in range(case.repetitions)]
        note = f"cegt/Highway-v0 vector env, {case.runs} envs, CEGT traffic, random actions"
    env_steps = case.runs * case.steps
    return _row(case, times, env_steps * case.vehicles * bench_rl.FRAMES, note,
                env_steps_per_s=round(env_steps / statistics.median(times), 4))


def _measure_scene(case: Case) -> dict:
    """A synthetic CommonRoad scene of `case.vehicles` vehicles over `case.steps` steps, written
    with commonroad-io: the import (reading the XML and mapping it) and the simulation with every
    vehicle driven by the policy (cegt.realtraffic: the compiled step following the scene). The
    speed is the simulation's, as the highway cases time it (simulate_batch, no tables);
    `scene_seconds` is the whole simulate_scene (its configuration and the four tables too)."""
    from .realtraffic import extra

    if not extra.available():
        return {**asdict(case), "vehicle_steps_per_s": None, "peak_rss_mb": None,
                "note": "extra cegt[commonroad] not installed"}
    from .realtraffic.load import load_scene
    from .realtraffic.replay import (
        controlled_mask,
        driver_names,
        scene_batch,
        scene_config,
        scene_policy,
        simulate_scene,
    )
    from .realtraffic.synthetic import build, traffic

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scene.xml"
        build(traffic(case.vehicles, case.steps), path)
        load_scene(path)  # imports commonroad-io once
        imports, times = [], []
        for _ in range(case.repetitions):
            start = time.perf_counter()
            scene = load_scene(path)
            imports.append(time.perf_counter() - start)
        simulate_scene(scene, [case.policy], controlled="all")  # compile and warm up
        config = scene_config(scene)
        names = driver_names(scene, case.policy, controlled_mask("all", scene), "replay")
        policy = scene_policy(config, case.policy, names, scene.tracks)
        wholes = []
        for _ in range(case.repetitions):
            start = time.perf_counter()
            batch, _ = scene_batch(config, scene, policy, names)
            times.append(time.perf_counter() - start)
            batch.release()
            start = time.perf_counter()
            simulate_scene(scene, [case.policy], controlled="all")
            wholes.append(time.perf_counter() - start)
    seconds = statistics.median(times)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {**asdict(case), "seconds": round(seconds, 9),
            "repetition_seconds": [round(t, 6) for t in times],
            "vehicle_steps_per_s": round(case.vehicles * case.steps / seconds, 1),
            "import_seconds": round(statistics.median(imports), 6),
            "scene_seconds": round(statistics.median(wholes), 6),
            "peak_rss_mb": round(peak, 1), "kernels": "numba" if kernels.enabled() else "numpy",
            "note": "synthetic scene written by commonroad-io; the simulation as the highway "
                    "cases time it; scene_seconds: simulate_scene with its tables"}


# The scene target (issue 18, docs/stress.md): each highway scene at 1,000 vehicles runs at >= 1/2
# of the plain highway of as many vehicles, same driver.
SCENES = ("braking", "stopgo", "lanedrop")
SCENE_DRIVERS = ("cegt", "egt", "idm", "human", "nash", "stackelberg")
SCENE_TARGET = 0.5


def scenes(vehicles: int = 1000, repetitions: int = 3, drivers=SCENE_DRIVERS,
           scene_names=SCENES, json_path: str | None = None, echo=print) -> list[dict]:
    """Vehicle-steps/s of every scene and of the plain highway (`highway`, 3 lanes) at `vehicles`
    vehicles, per driver, and each scene's ratio to the highway: one dict (a JSON line, echoed
    as it is measured, and written to `json_path`) per driver.

    2 runs of 3 s (Nash and Stackelberg: 1 run of 1 s); the best of `repetitions`, the
    highway and the scenes taking turns in this one process, so that a load that comes and goes
    falls on all of them alike (the ratios are what to read)."""
    out = []
    for driver in drivers:
        runs, duration = (1, 1.0) if driver in ("nash", "stackelberg") else (2, 3.0)
        ids = np.arange(runs)
        setups = {}
        for name in ("highway", *scene_names):
            config = resolve_config(name, driver, runs, 0, duration,
                                    [f"vehicles.n_vehicles={vehicles}"])
            policy = make_policy(driver, config)
            simulate_batch(config, policy, 0, ids[:1]).release()  # compile and warm up
            setups[name] = (config, policy, np.inf)
        for _ in range(repetitions):
            for name, (config, policy, best) in setups.items():
                start = time.perf_counter()
                batch = simulate_batch(config, policy, 0, ids)
                setups[name] = (config, policy, min(best, time.perf_counter() - start))
                batch.release()
        speed = {name: vehicles * runs * config.n_steps / best
                 for name, (config, _, best) in setups.items()}
        ratio = {f"{name}/highway": round(speed[name] / speed["highway"], 4)
                 for name in scene_names}
        out.append({"driver": driver, "vehicles": vehicles, "runs": runs,
                    "steps": setups["highway"][0].n_steps, "repetitions": repetitions,
                    **{name: round(v, 1) for name, v in speed.items()}, **ratio,
                    "target": f">= {SCENE_TARGET:.3g}",
                    "met": all(r >= SCENE_TARGET for r in ratio.values())})
        echo(json.dumps(out[-1]))
    if json_path:
        write_text(Path(json_path), "".join(json.dumps(r) + "\n" for r in out))
    return out


# The targets of the engine issue as (name, numerator, denominators, target): each side a
# (case, policy, vehicles) of the rows; with several denominators the slowest is taken (the mix
# against the slower of its two pure runs). The ratio must be >= the target.
TARGETS = (
    ("nash/cegt", ("case1", "nash", 4), (("case1", "cegt", 4),), 1 / 5),
    ("stackelberg/cegt", ("case1", "stackelberg", 4), (("case1", "cegt", 4),), 1 / 5),
    ("idm/cegt", ("case1", "idm", 4), (("case1", "cegt", 4),), 1.0),
    ("idm/cegt", ("highway", "idm", 1000), (("highway", "cegt", 1000),), 1.0),
    ("idm/sumo-krauss", ("highway", "idm", 1000), (("highway", "sumo-krauss", 1000),), 10.0),
    ("stackelberg/sumo-krauss", ("highway", "stackelberg", 10000),
     (("highway", "sumo-krauss", 10000),), 1.0),
    ("external/sumo-krauss", ("highway", "external", 1000), (("highway", "sumo-krauss", 1000),),
     2.0),
    ("sumo-bridge/sumo-krauss", ("highway", "sumo-bridge", 1000),
     (("highway", "sumo-krauss", 1000),), 0.9),
    ("mixed/slower pure", ("highway", "mixed", 1000),
     (("highway", "cegt", 1000), ("highway", "idm", 1000)), 1 / 1.5),
    ("cegt/limit", ("case1", "cegt", 4), (("case1", "limit", 4),), 0.6),
    # RL (issue 16): a fourth element is the number of envs.
    ("rl 1024 envs/highway-env", ("rl", "cegt", 21, 1024), (("rl", "highway-env", 21, 1),),
     1000.0),
    ("rl 1 env/highway-env", ("rl", "cegt", 21, 1), (("rl", "highway-env", 21, 1),), 10.0),
    ("rl env layer/engine", ("rl", "cegt", 21, 1024), (("rl", "engine", 21, 1024),), 0.5),
    ("realtraffic/highway", ("realtraffic", "cegt", 25), (("highway", "cegt", 25),), 1.0),
)


def ratios(rows: list[dict]) -> list[dict]:
    """The issue's ratios of vehicle-steps/s from the rows of one invocation (TARGETS), one dict
    each: value None (and met None) when a row is missing or was not measured."""
    speed = {}
    for r in rows:
        if r.get("recording", "memory") == "memory" and "case" in r:
            key = (r["case"], r["policy"], r["vehicles"])
            speed[key] = r.get("vehicle_steps_per_s")
            speed[key + (r.get("runs"),)] = r.get("vehicle_steps_per_s")
    out = []
    for name, top, bottoms, target in TARGETS:
        where = f"{top[0]}, {top[2]} vehicles" + (f", {top[3]} envs" if len(top) > 3 else "")
        mine, theirs = speed.get(top), [speed.get(b) for b in bottoms]
        row = {"ratio": name, "where": where, "value": None, "target": f">= {target:.3g}",
               "met": None}
        if mine is not None and all(t is not None for t in theirs):
            slowest = min(theirs)
            row.update(value=round(mine / slowest, 4), met=mine / slowest >= target)
            if len(bottoms) > 1:
                row["slower"] = bottoms[theirs.index(slowest)][1]
        out.append(row)
    return out


def run(quick: bool = False, json_path: str | None = None, echo=print) -> list[dict]:
    """Every case in its own subprocess; one JSON line per case, echoed as it finishes, then one
    line per ratio of the issue's targets (`ratios`), also appended to the JSON file."""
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
    summary = ratios(lines)
    for ratio in summary:
        echo(json.dumps(ratio))
    lines += summary
    if json_path:
        write_text(Path(json_path), "".join(json.dumps(r) + "\n" for r in lines))
    return lines
