"""cegt's drivers inside highway-env's own environments (cegt.integrations.highway_env)."""

from __future__ import annotations

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
pytest.importorskip("highway_env")
from highway_env.vehicle.behavior import IDMVehicle  # noqa: E402

from cegt.integrations import highway_env as bridge  # noqa: E402

KINDS = {"CEGTVehicle": {"imitation", "mutation"}, "EGTVehicle": {"imitation", "mutation"},
         "NashVehicle": {"best_response"}, "StackelbergVehicle": {"leader", "follower"}}


def run(env_id: str, vehicle: str, steps: int, config: dict | None = None):
    env = gym.make(env_id, config={"other_vehicles_type": vehicle, **(config or {})})
    env.reset(seed=0)
    for _ in range(steps):
        *_, terminated, truncated, _ = env.step(1)  # IDLE
        if terminated or truncated:
            break
    return env.unwrapped


@pytest.mark.parametrize("name", sorted(KINDS))
def test_the_asked_driver_decides_every_frame_in_one_batch(name):
    env = run("highway-fast-v0", f"cegt.integrations.highway_env.{name}", 3,
              {"vehicles_count": 8})
    others = [v for v in env.road.vehicles if v is not env.vehicle]
    assert others and all(type(v) is getattr(bridge, name) for v in others)
    shadow = env.road._cegt_shadow
    frames = shadow.frame
    assert frames == 3 * env.config["simulation_frequency"] // env.config["policy_frequency"]
    assert shadow.calls == frames  # one batched decide per frame, not one per vehicle
    live = [v for v in others if not v.crashed]
    # A vehicle that fell back to IDM would have made no cegt decision or another kind.
    assert all(v.cegt_decisions == frames for v in live)
    assert {v.cegt_kind for v in live} <= KINDS[name]


def test_cegt_vehicles_drive_unlike_idm():
    cegt = run("highway-fast-v0", "cegt.integrations.highway_env.CEGTVehicle", 3,
               {"vehicles_count": 8})
    idm = run("highway-fast-v0", "highway_env.vehicle.behavior.IDMVehicle", 3,
              {"vehicles_count": 8})
    assert all(type(v) is IDMVehicle for v in idm.road.vehicles if v is not idm.vehicle)
    speeds = [np.array([v.speed for v in e.road.vehicles]) for e in (cegt, idm)]
    assert not np.allclose(*speeds)


def test_merge_env_runs_with_cegt_vehicles():
    env = run("merge-v0", "cegt.integrations.highway_env.CEGTVehicle", 2)
    others = [v for v in env.road.vehicles if isinstance(v, bridge.CEGTVehicle)]
    assert others and all(v.cegt_decisions > 0 for v in others if not v.crashed)


def test_the_observation_carries_what_the_predictive_scoring_needs():
    env = run("highway-fast-v0", "cegt.integrations.highway_env.CEGTVehicle", 2,
              {"vehicles_count": 8})
    shadow = env.road._cegt_shadow
    obs, _, _ = bridge._observe(env.road, shadow)
    vehicles = list(env.road.vehicles)
    led = np.flatnonzero(obs.leader[0] >= 0)
    assert led.size
    for i in led:
        lead = vehicles[obs.leader[0, i]]
        assert obs.a_leader[0, i] == lead.action.get("acceleration", 0.0)
        second = obs.leader[0, obs.leader[0, i]]
        assert obs.gap_of_leader[0, i] == obs.gap[0, obs.leader[0, i]]
        assert obs.v_leader_of_leader[0, i] == (vehicles[second].speed if second >= 0 else 0.0)
