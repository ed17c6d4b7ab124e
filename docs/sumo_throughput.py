"""Where the SUMO bridge's time goes per step, at 1,000 vehicles on the highway preset (docs/sumo.md).

    python docs/sumo_throughput.py [--vehicles 1000] [--steps 100] [--repeat 3]

For each policy it runs the bridge (no SSM) after one warm-up, best of `--repeat`, and splits the
step loop into: SUMO's simulationStep, the bridge's commands (setSpeed / moveToXY), its reads
(getPosition, collisions, conversion to arrays), the policy's decide() and the rest of the
engine's step (collisions, rewards, causal module, recording). The engine's built-in drivers
decide inside its compiled phases (cegt.fused), so their decide() is part of the engine's step
(shown as 0); with --numpy the bridge takes the numpy step and decide() is timed apart.
Then SUMO alone: simulationStep with the same vehicles driven by Krauss and nothing read back,
and the raw cost of the libsumo calls.
Vehicle-steps/s = vehicles x steps / wall seconds of the step loop, engine decisions included.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from cegt.api import resolve_config
from cegt.policies import make_policy
from cegt.sumo import bridge
from cegt.sumo.bridge import Options, Timing, load_libsumo, run_batch

VAR_POSITION = 0x42  # traci.constants.VAR_POSITION


class Timed:
    """A policy whose decide() time is summed (the engine's decision, separate from its step)."""

    def __init__(self, policy):
        self.policy, self.seconds = policy, 0.0
        self.name = getattr(policy, "name", "policy")

    def decide(self, obs, draws):
        t0 = time.perf_counter()
        out = self.policy.decide(obs, draws)
        self.seconds += time.perf_counter() - t0
        return out


def bridge_profile(ls, home, config, name, folder, repeat, compiled=True):
    best = None
    options = Options(ssm=False, compiled=compiled)
    for k in range(repeat + 1):  # the first is a warm-up (numba compilation, caches)
        timing = Timing()
        policy = None if name in bridge.DRIVERS else make_policy(name, config)
        if policy is not None and not compiled:
            policy = Timed(policy)
        decide = 0.0
        if policy is None:  # SUMO's driver: time its decide through the class
            original = bridge.SumoDriver.decide
            spent = [0.0]

            def timed(self, obs, draws, original=original, spent=spent):
                t0 = time.perf_counter()
                out = original(self, obs, draws)
                spent[0] += time.perf_counter() - t0
                return out
            bridge.SumoDriver.decide = timed
            try:
                run_batch(ls, home, config, name, None, np.arange(1), folder / f"{name}{k}",
                          options, timing)
            finally:
                bridge.SumoDriver.decide = original
            decide = spent[0]
        else:
            run_batch(ls, home, config, name, policy, np.arange(1), folder / f"{name}{k}",
                      options, timing)
            decide = getattr(policy, "seconds", 0.0)
        if k and (best is None or timing.total < best[0].total):
            best = (timing, decide)
    timing, decide = best
    steps = config.n_steps
    ms = {key: 1e3 * value / steps for key, value in (
        ("loop", timing.total), ("sumo_step", timing.sumo_step), ("commands", timing.command),
        ("reads", timing.read), ("decide", decide), ("engine_rest", timing.engine - decide))}
    return timing.vehicle_steps / timing.total, ms


def sumo_alone(ls, home, config, folder, repeat):
    """simulationStep per step with Krauss driving, nothing commanded or read (best of repeat)."""
    from cegt.state import initial_state
    from cegt.sumo.network import build_network, layout, vehicle_ids, write_routes

    s0 = initial_state(config, config.run.seed, np.arange(1))
    lay = layout(config, s0.x)
    ids = vehicle_ids(1, s0.shape[1])
    folder.mkdir(parents=True, exist_ok=True)
    net = build_network(config, lay, folder, home)
    routes = write_routes(config, lay, ids, s0.x, s0.v, s0.lane, "sumo-krauss", folder)
    cmd = bridge.sumo_command(home, net, routes, folder, config, Options(ssm=False))
    best = np.inf
    for _ in range(repeat):
        ls.start(cmd)
        ls.simulationStep()
        t0 = time.perf_counter()
        for _ in range(config.n_steps):
            ls.simulationStep()
        best = min(best, time.perf_counter() - t0)
        ls.close()
    return 1e3 * best / config.n_steps


def call_costs(ls, home, config, folder):
    """Raw cost (ms per step, 1,000 calls or one batched call) of the libsumo calls the bridge can
    use, on commanded vehicles."""
    from cegt.state import initial_state
    from cegt.sumo.network import build_network, layout, vehicle_ids, write_routes

    s0 = initial_state(config, config.run.seed, np.arange(1))
    lay = layout(config, s0.x)
    ids = vehicle_ids(1, s0.shape[1])
    folder.mkdir(parents=True, exist_ok=True)
    net = build_network(config, lay, folder, home)
    routes = write_routes(config, lay, ids, s0.x, s0.v, s0.lane, "cegt", folder)
    ls.start(bridge.sumo_command(home, net, routes, folder, config, Options(ssm=False)))
    ls.simulationStep()
    for vid in ids:
        ls.vehicle.setSpeedMode(vid, bridge.SPEED_MODE_OFF)
        ls.vehicle.subscribe(vid, [VAR_POSITION])
    ls.simulationStep()
    v = s0.v.reshape(-1).tolist()
    out = {}

    def cost(label, fn, reps=20):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        out[label] = 1e3 * (time.perf_counter() - t0) / reps

    cost("setSpeed x N", lambda: [ls.vehicle.setSpeed(i, s) for i, s in zip(ids, v, strict=True)])
    cost("getAllSubscriptionResults", ls.vehicle.getAllSubscriptionResults)
    res = ls.vehicle.getAllSubscriptionResults()
    cost("  dict of dicts -> array", lambda: np.array([d[VAR_POSITION] for d in res.values()]))
    cost("getPosition x N", lambda: [ls.vehicle.getPosition(i) for i in ids])
    raw = ls._libsumo  # the compiled functions behind libsumo's Python wrappers
    cost("_libsumo getPosition x N", lambda: list(map(raw.vehicle_getPosition, ids)))
    cost("_libsumo setSpeed x N", lambda: list(map(raw.vehicle_setSpeed, ids, v)))
    cost("getCollisions", ls.simulation.getCollisions)
    ls.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--policy", default="cegt,idm,sumo-krauss")
    ap.add_argument("--numpy", action="store_true", help="the engine's numpy step (as before)")
    args = ap.parse_args()
    config = resolve_config("highway", runs=1, duration=args.steps * 0.1,
                            overrides=[f"vehicles.n_vehicles={args.vehicles}"])
    ls, home = load_libsumo()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        print(f"{args.vehicles} vehicles, {config.road.n_lanes} lanes, {config.n_steps} steps; "
              "ms per step (best of the repeats after a warm-up)")
        cols = ("loop", "sumo_step", "commands", "reads", "decide", "engine_rest")
        print(f"{'policy':12s} {'veh-steps/s':>12s} " + " ".join(f"{c:>11s}" for c in cols))
        for name in args.policy.split(","):
            rate, ms = bridge_profile(ls, home, config, name, folder, args.repeat,
                                      not args.numpy)
            print(f"{name:12s} {rate:12,.0f} " + " ".join(f"{ms[c]:11.2f}" for c in cols))
        alone = sumo_alone(ls, home, config, folder / "alone", args.repeat)
        print(f"SUMO alone (Krauss, nothing read): {alone:.2f} ms per step = "
              f"{args.vehicles / alone * 1e3:,.0f} vehicle-steps/s")
        for label, value in call_costs(ls, home, config, folder / "calls").items():
            print(f"  {label:28s} {value:6.2f} ms")


if __name__ == "__main__":
    main()
