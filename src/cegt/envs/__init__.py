"""Gymnasium environments on cegt's world: an agent's vehicle among CEGT (or any) traffic.

Importing this module registers the ids of ENV_IDS (extra `cegt[rl]`):

    import gymnasium as gym, cegt.envs
    env = gym.make("cegt/Highway-v0", config={"traffic": "cegt"})
    envs = gym.make_vec("cegt/Highway-v0", num_envs=1024, vectorization_mode="vector_entry_point")

docs/rl.md describes the spaces, rewards, configuration keys and seeding.
"""

from __future__ import annotations

import gymnasium as gym

from .options import DEFAULTS, EnvError, Options, resolve, run_index
from .single import CEGTEnv
from .vector import CEGTVectorEnv

# Each id's defaults over options.DEFAULTS. Highway-v0 is highway-env's highway-fast-v0 in size
# (3 lanes, 20 other vehicles, 30 s, 1 Hz decisions); the paper's cases keep their presets.
ENV_IDS = {
    "cegt/Highway-v0": {"scenario": "highway", "lanes_count": 3, "vehicles_count": 20,
                        "duration": 30.0},
    "cegt/Case1-v0": {"scenario": "case1", "duration": 10.0, "ego_vehicle": 4},
    "cegt/Case2-v0": {"scenario": "case2", "duration": 10.0, "ego_vehicle": 3},
    "cegt/Ring-v0": {"scenario": "ring", "duration": 40.0},
}


def _register() -> None:
    for env_id, defaults in ENV_IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point="cegt.envs.single:CEGTEnv",
                     vector_entry_point="cegt.envs.vector:CEGTVectorEnv",
                     kwargs={"defaults": {**DEFAULTS, **defaults}}, disable_env_checker=False)


_register()

__all__ = ["CEGTEnv", "CEGTVectorEnv", "DEFAULTS", "ENV_IDS", "EnvError", "Options", "resolve",
           "run_index"]
