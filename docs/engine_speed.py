"""CPU milliseconds of whole batches (`simulate_batch`, every step recorded, 100 steps), min of R
repetitions taken in turns, and the bare-rule ceiling `bench_limit` beside CEGT on Case 1.

    PYTHONPATH=src python docs/engine_speed.py [R]

CPU time (`time.process_time`), not wall time: on a shared VM the other tenants move wall time
by 2 x between minutes; the cases take turns so a load that comes and goes touches all alike.
"""

import sys
import time

import numpy as np

from cegt import bench_limit
from cegt.api import resolve_config
from cegt.policies import make_policy
from cegt.simulate import simulate_batch
from cegt.state import initial_state

HIGHWAY = ["vehicles.n_vehicles=1000", "road.n_lanes=3"]
CASES = [("case1", p, 1000, []) for p in ("cegt", "egt", "idm", "nash", "stackelberg")] + [
    ("highway", p, 1, HIGHWAY) for p in ("cegt", "idm")]


def main(repetitions: int) -> None:
    setups = []
    for scenario, policy, runs, overrides in CASES:
        config = resolve_config(scenario, policy, runs, 0, 10.0, overrides)
        driver = make_policy(policy, config)
        simulate_batch(config, driver, 0, np.arange(1)).release()  # compile, warm up
        setups.append((f"{scenario}/{policy}", config, driver, np.arange(runs)))
    limit_config = setups[0][1]
    state = initial_state(limit_config, 0, np.arange(1000))
    bench_limit.run(limit_config, state.x[:1], state.v[:1], 2)
    best = {}
    for _ in range(repetitions):
        for name, config, driver, runs in setups:
            start = time.process_time()
            simulate_batch(config, driver, 0, runs).release()
            best[name] = min(best.get(name, np.inf), time.process_time() - start)
        start = time.process_time()
        bench_limit.run(limit_config, state.x, state.v, limit_config.n_steps)
        best["case1/limit"] = min(best.get("case1/limit", np.inf), time.process_time() - start)
    for name, seconds in best.items():
        print(f"{name:20s} {seconds * 1e3:8.1f} ms")
    cegt = best["case1/cegt"]
    print(f"cegt / limit {best['case1/limit'] / cegt:.3f}   nash / cegt {cegt / best['case1/nash']:.3f}"
          f"   stackelberg / cegt {cegt / best['case1/stackelberg']:.3f}"
          f"   idm / cegt {cegt / best['case1/idm']:.2f} (Case 1),"
          f" {best['highway/cegt'] / best['highway/idm']:.2f} (highway)")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
