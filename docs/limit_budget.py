"""How far CEGT's batch is from `limit`, and what it would take to close the gap: CPU ms, min of R
repetitions taken in turns, on Case 1 x 1,000 runs x 100 steps.

    PYTHONPATH=src python docs/limit_budget.py [R]

Four figures:
  cegt            a CEGT batch, every step recorded (as `cegt bench` times it);
  cegt, draws     the same batch with its random numbers made once and then reused, so that they
  made once       cost nothing (a measurement only: every run then sees the first block's draws,
                  and the results are not used);
  record's bytes  writing, once, as many bytes as the batch records (the recorder's float64 and
                  int64 fields of 101 steps x 1,000 runs x 4 vehicles): the memory traffic that
                  "every step recorded" costs at least, and `limit` does not have;
  limit           the bare 41-trial speed choice (cegt.bench_limit).
"""

import sys
import time

import numpy as np

from cegt import bench_limit, fused
from cegt.api import resolve_config
from cegt.policies import make_policy
from cegt.simulate import simulate_batch
from cegt.state import initial_state


def _draws_once(draws):
    """Loop._draws that makes the draws of each block shape once and returns the same after."""
    made = {}

    def reused(loop, count):
        key = (count, loop.world.x.shape)
        if key not in made:
            made[key] = tuple(np.array(a) for a in draws(loop, count))
        return made[key]

    return reused


def main(repetitions: int) -> None:
    config = resolve_config("case1", "cegt", 1000, 0, 10.0, [])
    runs = np.arange(1000)
    driver = make_policy("cegt", config)
    simulate_batch(config, driver, 0, runs[:1]).release()  # compile, warm up
    state = initial_state(config, 0, runs)
    bench_limit.run(config, state.x[:1], state.v[:1], 2)
    steps, (b, n) = config.n_steps + 1, state.x.shape
    record = np.empty(steps * (len(fused.FLOAT_FIELDS) + len(fused.INT_FIELDS)) * b * n)
    made, reused = fused.Loop._draws, _draws_once(fused.Loop._draws)
    best = dict.fromkeys(("cegt", "cegt, draws made once", "record's bytes", "limit"), np.inf)

    def timed(name, work):
        start = time.process_time()
        work()
        best[name] = min(best[name], time.process_time() - start)

    try:
        for _ in range(repetitions):
            fused.Loop._draws = made
            timed("cegt", lambda: simulate_batch(config, driver, 0, runs).release())
            fused.Loop._draws = reused
            timed("cegt, draws made once", lambda: simulate_batch(config, driver, 0, runs).release())
            timed("record's bytes", lambda: record.fill(1.0))
            timed("limit", lambda: bench_limit.run(config, state.x, state.v, config.n_steps))
    finally:
        fused.Loop._draws = made
    for name, seconds in best.items():
        print(f"{name:24s} {seconds * 1e3:7.1f} ms")
    limit = best["limit"]
    print(f"limit / cegt {limit / best['cegt']:.3f}; with the draws made once "
          f"{limit / best['cegt, draws made once']:.3f}; 0.6 x needs cegt <= {limit / 0.6 * 1e3:.1f} ms"
          f" ({record.nbytes / 1e6:.1f} MB recorded)")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 7)
