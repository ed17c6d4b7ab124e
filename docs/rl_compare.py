"""One driver in cegt's world and in highway-env's: collisions, mean speed, time with TTC < 4 s.

    PYTHONPATH=src python docs/rl_compare.py [--driver cegt] [--episodes 5]

Matched settings (highway-fast-v0's road): 3 lanes, 21 vehicles, 30 s. cegt's world:
`cegt.simulate("highway", ...)` with every vehicle driven by the driver, 20 veh/km/lane, 0.1 s
steps; highway-env: highway-fast-v0 (5 Hz simulation) with other_vehicles_type the driver's
vehicle class (cegt.integrations.highway_env), the ego idling at its initial target speed. Per
vehicle: share of vehicles that collided at least once, mean speed, and seconds with a
time-to-collision to its leader below 4 s (TTC = gap / closing speed while closing).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

CLASSES = {"cegt": "CEGTVehicle", "egt": "EGTVehicle", "nash": "NashVehicle",
           "stackelberg": "StackelbergVehicle"}


def in_cegt(driver: str, runs: int) -> dict:
    import cegt

    res = cegt.simulate("highway", policies=driver, runs=runs, seed=0, duration=30.0,
                        overrides=["vehicles.n_vehicles=21", "road.n_lanes=3",
                                   "run.record_every=0"])
    veh = res.vehicles
    return {"world": "cegt", "driver": driver, "runs": runs,
            "collided_share": float((veh.collisions > 0).mean()),
            "mean_speed": float(veh.mean_speed.mean()),
            "ttc_below_4s_s": float(veh.time_ttc_below_4s.mean())}


def in_highway_env(driver: str, episodes: int) -> dict:
    import gymnasium as gym
    import highway_env  # noqa: F401

    path = f"cegt.integrations.highway_env.{CLASSES[driver]}"
    crashed, speeds, below = [], [], []
    for episode in range(episodes):
        env = gym.make("highway-fast-v0", config={"other_vehicles_type": path})
        env.reset(seed=episode)
        e = env.unwrapped
        dt = 1.0 / e.config["policy_frequency"]
        others = [v for v in e.road.vehicles if v is not e.vehicle]
        time_below = np.zeros(len(others))
        speed_sum = np.zeros(len(others))
        steps = 0
        for _ in range(int(e.config["duration"] * e.config["policy_frequency"])):
            *_, terminated, truncated, _ = env.step(1)
            steps += 1
            for k, v in enumerate(others):
                speed_sum[k] += v.speed
                front, _ = e.road.neighbour_vehicles(v, v.lane_index)
                if front is not None:
                    gap = v.lane_distance_to(front) - 0.5 * (v.LENGTH + front.LENGTH)
                    closing = v.speed - front.speed
                    if closing > 0 and gap / closing < 4.0:
                        time_below[k] += dt
            if truncated:  # (a crash of the ego ends highway-env's episode; traffic goes on)
                break
        crashed.extend(bool(v.crashed) for v in others)
        speeds.extend(speed_sum / max(steps, 1))
        below.extend(time_below)
    return {"world": "highway-env", "driver": driver, "episodes": episodes,
            "collided_share": float(np.mean(crashed)), "mean_speed": float(np.mean(speeds)),
            "ttc_below_4s_s": float(np.mean(below))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--driver", default="cegt", choices=sorted(CLASSES))
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--runs", type=int, default=50)
    args = ap.parse_args()
    print(json.dumps(in_cegt(args.driver, args.runs)), flush=True)
    print(json.dumps(in_highway_env(args.driver, args.episodes)), flush=True)


if __name__ == "__main__":
    main()
