"""Vehicle-steps/s of mixed and outside drivers against the pure runs, in one process, one road.

    PYTHONPATH=src:. python docs/drivers_throughput.py [--vehicles 1000] [--steps 100] [--reps 3]

The highway (3 lanes) with the given vehicles, 1 run, every step recorded in memory, as
`cegt bench` times it (simulate_batch alone; the first call compiles and is not timed; the median
of the repetitions). Cases: pure CEGT (the compiled step), pure CEGT on the numpy step (a mix of
one driver, `drivers.assign=["1-N=cegt"]`, which the mixed runs take), pure IDM/MOBIL, 30 % CEGT
among IDM, the example outside driver (examples/slow_follower.py) for every vehicle, and SUMO's
Krauss on the same road when the extra cegt[sumo] is installed.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from cegt import fused, sumo
from cegt.api import resolve_config
from cegt.policies import make_policy
from cegt.simulate import simulate_batch

EXAMPLE = "examples.slow_follower:SlowFollower"


def timed(config, policy: str, reps: int) -> dict:
    p = make_policy(policy, config)
    runs = np.arange(1)
    simulate_batch(config, p, 0, runs)  # compile and warm up
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        simulate_batch(config, p, 0, runs)
        times.append(time.perf_counter() - start)
    seconds = statistics.median(times)
    steps = config.vehicles.n_vehicles * config.n_steps
    return {"seconds": round(seconds, 4), "vehicle_steps_per_s": round(steps / seconds),
            "compiled_step": fused.supports(config, p, None)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--vehicles", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    n = args.vehicles
    base = [f"vehicles.n_vehicles={n}", "road.n_lanes=3", f"dynamics.duration={args.steps * 0.1}"]
    cases = {
        "cegt": ("cegt", []),
        "cegt numpy step": ("cegt", [f'drivers.assign=["1-{n}=cegt"]']),
        "idm": ("idm", []),
        "30% cegt among idm": ("cegt", ["drivers.share=0.3", "drivers.background=idm"]),
        "slow_follower (outside driver)": (EXAMPLE, []),
    }
    rows = {}
    for label, (policy, extra) in cases.items():
        config = resolve_config("highway", policy, 1, 0, overrides=base + extra)
        rows[label] = timed(config, policy, args.reps)
        print(json.dumps({"case": label, "vehicles": n, "steps": args.steps, **rows[label]}),
              flush=True)
    if sumo.available():
        from cegt.sumo import bridge

        config = resolve_config("highway", "cegt", 1, 0, overrides=base)
        seconds = statistics.median(bridge.krauss_seconds(config, np.arange(1))
                                    for _ in range(args.reps))
        rows["sumo-krauss"] = {"seconds": round(seconds, 4),
                               "vehicle_steps_per_s": round(n * config.n_steps / seconds)}
        print(json.dumps({"case": "sumo-krauss", "vehicles": n, "steps": args.steps,
                          **rows["sumo-krauss"]}), flush=True)
    mixed = rows["30% cegt among idm"]["vehicle_steps_per_s"]
    slower = min(rows["cegt"]["vehicle_steps_per_s"], rows["idm"]["vehicle_steps_per_s"])
    print(f"mixed / slower pure run: {mixed / slower:.2f}")
    if "sumo-krauss" in rows:
        ext = rows["slow_follower (outside driver)"]["vehicle_steps_per_s"]
        print(f"outside driver / SUMO Krauss: {ext / rows['sumo-krauss']['vehicle_steps_per_s']:.2f}")


if __name__ == "__main__":
    main()
