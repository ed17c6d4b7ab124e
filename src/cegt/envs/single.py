"""The single-agent Gymnasium environment: one ego vehicle among cegt traffic (docs/rl.md)."""

from __future__ import annotations

from typing import Any, Mapping

import gymnasium as gym
import numpy as np

from . import observe as ob
from .core import Core
from .options import DEFAULTS, EnvError, resolve

RENDER_MODES = ("rgb_array",)
MAX_SEED = 2**63 - 1  # the engine's seeds are 0..2**63 - 1


def check_render_mode(render_mode: str | None) -> None:
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise EnvError(f"render_mode = {render_mode!r}: allowed: None, "
                       f"{', '.join(RENDER_MODES)}")


def engine_seed(seed: Any) -> int:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) \
            or not 0 <= seed <= MAX_SEED:
        raise EnvError(f"seed = {seed!r}: must be None or an integer in 0..2**63 - 1")
    return int(seed)


class CEGTEnv(gym.Env):
    """One ego vehicle driven by the agent; the traffic is cegt's drivers (`config['traffic']`).

    `config` is a dict of the keys of docs/rl.md (highway-env's names where the concept is the
    same) over the id's defaults. Episode k after `reset(seed=s)` is engine run k * 2**24 of seed
    s (env index 0), so it equals env 0 of a vector env seeded s.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 1}

    def __init__(self, config: Mapping[str, Any] | None = None, render_mode: str | None = None,
                 defaults: Mapping[str, Any] = DEFAULTS):
        check_render_mode(render_mode)
        self.options = resolve(config, defaults)
        self.render_mode = render_mode
        self.core = Core(self.options, 1)
        self.observation_space = self.core.observation_space
        self.action_space = self.core.action_space
        self.metadata = {**self.metadata, "render_fps": self.options.policy_frequency}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None and not self.core.ready:
            seed = int(self.np_random.integers(0, MAX_SEED))
        obs, info = self.core.reset(np.ones(1, bool),
                                    None if seed is None else engine_seed(seed))
        return obs[0, 0], {k: v[0, 0].item() for k, v in info.items()}

    def step(self, action):
        if not self.core.ready:
            raise EnvError("step called before reset: call reset() first")
        actions = ob.check_actions(self.options, action, 1, batched=False)
        out = self.core.first(self.core.step(actions[:, None]))  # (1, 1[, components])
        return (out.obs[0], float(out.reward[0]), bool(out.terminated[0]),
                bool(out.truncated[0]), _row(out.info, 0))

    def render(self):
        frames = render_rows(self.render_mode, self.core, 1)
        return None if frames is None else frames[0]


def render_rows(render_mode: str | None, core: Core, rows: int) -> tuple | None:
    """The frames of rows 0..rows-1 (None, with a warning, without a render mode)."""
    if render_mode is None:
        gym.logger.warn("render() without render_mode: make the env with "
                        "render_mode='rgb_array'")
        return None
    if not core.ready:
        raise EnvError("render called before reset: call reset() first")
    return tuple(core.render(i) for i in range(rows))


def _row(info: dict[str, np.ndarray], row: int) -> dict[str, Any]:
    return {k: v[row].item() for k, v in info.items()}
