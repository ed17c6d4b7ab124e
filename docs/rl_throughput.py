"""Env steps/s of cegt/Highway-v0 (vector env) against highway-env's highway-fast-v0, one run.

    PYTHONPATH=src python docs/rl_throughput.py [--envs 1024] [--steps 20] [--traffic cegt,idm]

Matched configuration (highway-fast-v0's): 3 lanes, 20 other vehicles, simulation frequency 5 Hz,
policy frequency 1 Hz, 30 s episodes, Kinematics observation (5 x 5), DiscreteMetaAction, random
actions. cegt: the vector env at --envs envs and at 1 env, for each traffic driver; highway-env:
highway-fast-v0 (its IDM/MOBIL traffic) in one process, episodes reset when they end. Every case
first warms up (numba compiles), then times --steps env steps (x envs). Also the engine alone:
vehicle-steps/s of `simulate.step` on the same batch (numpy step, the same Mixed), to show the env
layer's overhead. One JSON line per case, then a summary.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

MATCHED = {"lanes_count": 3, "vehicles_count": 20, "simulation_frequency": 5,
           "policy_frequency": 1, "duration": 30.0}


def cegt_rate(traffic: str, envs: int, steps: int) -> dict:
    import gymnasium as gym

    import cegt.envs  # noqa: F401

    env = gym.make_vec("cegt/Highway-v0", num_envs=envs, vectorization_mode="vector_entry_point",
                       config={**MATCHED, "traffic": traffic})
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(2):
        env.step(rng.integers(0, 5, envs))
    start = time.perf_counter()
    for _ in range(steps):
        env.step(rng.integers(0, 5, envs))
    seconds = time.perf_counter() - start
    core = env.unwrapped.core
    vehicles = core.world.config.vehicles.n_vehicles
    rate = steps * envs / seconds
    # The engine alone on the same batch: simulate.step with the same policy, no env layer.
    from cegt.simulate import step as engine_step

    world = core.world
    state = world.state
    start = time.perf_counter()
    frames = steps * core.options.frames
    for _ in range(frames):
        state, _ = engine_step(world.config, world.policy, state, world.seed, world.runs,
                               world.style)
    engine = frames * envs * vehicles / (time.perf_counter() - start)
    return {"case": f"cegt/Highway-v0 {traffic}", "envs": envs, "env_steps_per_s": round(rate, 1),
            "vehicle_steps_per_s": round(rate * vehicles * core.options.frames),
            "engine_vehicle_steps_per_s": round(engine)}


def highway_env_rate(steps: int) -> dict | None:
    try:
        import gymnasium as gym
        import highway_env  # noqa: F401
    except ImportError:
        return None
    env = gym.make("highway-fast-v0")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    env.step(int(rng.integers(0, 5)))
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(0, 5)))
        if terminated or truncated:
            env.reset()
    seconds = time.perf_counter() - start
    c = env.unwrapped.config
    return {"case": "highway-fast-v0", "envs": 1, "env_steps_per_s": round(steps / seconds, 1),
            "lanes": c["lanes_count"], "vehicles": c["vehicles_count"],
            "simulation_frequency": c["simulation_frequency"],
            "policy_frequency": c["policy_frequency"], "duration": c["duration"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--envs", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--traffic", default="cegt,idm")
    ap.add_argument("--highway-steps", type=int, default=60)
    args = ap.parse_args()
    rows = []
    reference = highway_env_rate(args.highway_steps)
    if reference:
        rows.append(reference)
        print(json.dumps(reference), flush=True)
    for traffic in args.traffic.split(","):
        for envs in (args.envs, 1):
            row = cegt_rate(traffic, envs, args.steps if envs > 1 else 5 * args.steps)
            if reference:
                row["x_highway_env"] = round(row["env_steps_per_s"]
                                             / reference["env_steps_per_s"], 1)
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(f"# {platform.node()} {platform.processor() or platform.machine()} "
          f"python {platform.python_version()}")


if __name__ == "__main__":
    main()
