"""The RL cases of `cegt bench`: env steps/s of cegt/Highway-v0 beside highway-env's highway-fast-v0.

Matched configuration (highway-fast-v0's): 3 lanes, 20 other vehicles, simulation frequency 5 Hz,
policy frequency 1 Hz, 30 s episodes, Kinematics observation (5 x 5), DiscreteMetaAction, random
actions from a seeded generator. `cegt` is the vector env (`vector_entry_point`) at a number of
envs; `engine` is the engine's step alone on that env's batch and policy (no env layer), which
shows what the env layer costs; `highway-env` is highway-fast-v0 in this process, reset when an
episode ends. Each warms up first (numba compiles), then times `steps` env steps.

A row's `vehicle_steps_per_s` is env steps/s x vehicles x simulation steps per env step (the
same 21 x 5 on both sides), so the ratio of two rows is the ratio of their env steps/s.
"""

from __future__ import annotations

import time

import numpy as np

MATCHED = {"lanes_count": 3, "vehicles_count": 20, "simulation_frequency": 5,
           "policy_frequency": 1, "duration": 30.0}
VEHICLES = MATCHED["vehicles_count"] + 1  # and the agent's
FRAMES = MATCHED["simulation_frequency"] // MATCHED["policy_frequency"]


def available() -> tuple[bool, str]:
    """Whether the RL extras are installed, and what to install when not."""
    try:
        import gymnasium  # noqa: F401
    except ImportError:
        return False, "RL extra not installed: pip install 'cegt[rl]'"
    return True, ""


def highway_env_available() -> tuple[bool, str]:
    try:
        import highway_env  # noqa: F401
    except ImportError:
        return False, "highway-env extra not installed: pip install 'cegt[highway-env]'"
    return True, ""


def _vector(envs: int, traffic: str):
    import gymnasium as gym

    import cegt.envs  # noqa: F401  (registers the ids)

    env = gym.make_vec("cegt/Highway-v0", num_envs=envs, vectorization_mode="vector_entry_point",
                       config={**MATCHED, "traffic": traffic})
    env.reset(seed=0)
    return env


def cegt_seconds(envs: int, steps: int, traffic: str = "cegt") -> float:
    """Seconds of `steps` env steps of the vector env at `envs` envs (after two warm-up steps)."""
    env = _vector(envs, traffic)
    rng = np.random.default_rng(0)
    for _ in range(2):
        env.step(rng.integers(0, 5, envs))
    start = time.perf_counter()
    for _ in range(steps):
        env.step(rng.integers(0, 5, envs))
    return time.perf_counter() - start


def engine_seconds(envs: int, steps: int, traffic: str = "cegt") -> float:
    """Seconds of the engine steps of `steps` env steps on the vector env's batch, no env layer:
    the World's compiled loop (fused.Loop, the agent an outside driver), or the numpy step where
    the World runs on it."""
    from .simulate import step

    env = _vector(envs, traffic)
    rng = np.random.default_rng(0)
    env.step(rng.integers(0, 5, envs))
    world = env.unwrapped.core.world
    if world.loop is not None:
        world.loop.advance(world.frame, 1)
        start = time.perf_counter()
        for _ in range(steps * FRAMES):
            world.loop.advance(world.frame, 1)
        return time.perf_counter() - start
    state = world.state
    state, _ = step(world.config, world.policy, state, world.seed, world.runs, world.style)
    start = time.perf_counter()
    for _ in range(steps * FRAMES):
        state, _ = step(world.config, world.policy, state, world.seed, world.runs, world.style)
    return time.perf_counter() - start


def highway_env_seconds(steps: int) -> float:
    """Seconds of `steps` env steps of highway-fast-v0 (one env, random actions)."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the ids)

    env = gym.make("highway-fast-v0", config=dict(MATCHED))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    env.step(int(rng.integers(0, 5)))
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(0, 5)))
        if terminated or truncated:
            env.reset()
    return time.perf_counter() - start
