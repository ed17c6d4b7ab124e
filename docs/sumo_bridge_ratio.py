"""`cegt bench`'s SUMO bridge target in one process: the bridge against SUMO's own Krauss step.

    PYTHONPATH=src python docs/sumo_bridge_ratio.py [--repeat 5] [--vehicles 1000]

For each repetition (after one warm-up): SUMO's Krauss step driving the vehicles
(`sumo.bridge.krauss_seconds`, the bench's `sumo-krauss`), then the bridge with CEGT deciding on
the engine's numpy step and on its compiled phases (`run_batch` with `Options(compiled=False |
True)`; the bench's `sumo-bridge` is the compiled one). Prints ms per step (best and median), the
split of the best bridge step and the ratios of vehicle-steps/s, bridge / Krauss (docs/sumo.md,
docs/performance.md "The SUMO bridge on the compiled phases").
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from cegt.api import resolve_config
from cegt.policies import make_policy
from cegt.sumo import bridge
from cegt.sumo.bridge import Options, Timing, load_libsumo, run_batch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--vehicles", type=int, default=1000)
    args = ap.parse_args()
    config = resolve_config("highway", "cegt", 1, 0, 10.0,
                            [f"vehicles.n_vehicles={args.vehicles}", "road.n_lanes=3"])
    runs = np.arange(1)
    ls, home = load_libsumo()
    seconds = {"krauss": [], "numpy": [], "compiled": []}
    timings = {"numpy": [], "compiled": []}
    for k in range(args.repeat + 1):  # the first is a warm-up
        krauss = bridge.krauss_seconds(config, runs)
        for label, compiled in (("numpy", False), ("compiled", True)):
            timing = Timing()
            with tempfile.TemporaryDirectory() as tmp:
                run_batch(ls, home, config, "cegt", make_policy("cegt", config), runs, Path(tmp),
                          Options(ssm=False, compiled=compiled), timing)
            if k:
                seconds[label].append(timing.total)
                timings[label].append(timing)
        if k:
            seconds["krauss"].append(krauss)

    def ms(s):
        return 1e3 * s / config.n_steps

    for label, values in seconds.items():
        print(f"{label:9s} ms/step best {ms(min(values)):.3f} median {ms(np.median(values)):.3f}")
    for label, values in timings.items():
        t = values[int(np.argmin(seconds[label]))]
        print(f"  {label}: SUMO step {ms(t.sumo_step):.3f}, commands {ms(t.command):.3f}, "
              f"reads {ms(t.read):.3f}, engine {ms(t.engine):.3f}")
    for label in timings:
        best = min(seconds["krauss"]) / min(seconds[label])
        median = np.median(seconds["krauss"]) / np.median(seconds[label])
        print(f"bridge ({label}) / Krauss: {best:.3f} (best), {median:.3f} (median)")


if __name__ == "__main__":
    main()
