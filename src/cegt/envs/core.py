"""One env step for every row of a World: actions in; observations, rewards, ends out.

Shared by the single-agent env (one row) and the vector env (num_envs rows), so the two compute
the same thing: env 0 of a vector env seeded s is the single env seeded s, step for step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import observe as ob
from .options import Options
from .render import Renderer
from .world import World


@dataclass
class Outcome:
    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    info: dict[str, np.ndarray]


class Core:
    """The rows' World plus what the env layer keeps: target-speed index per (row, agent), step
    count per row. Arrays of its outcomes are (rows, agents, ...)."""

    def __init__(self, options: Options, rows: int):
        self.options, self.rows = options, rows
        self.world = World(options, rows)
        self.agents = len(options.agents)
        self.speed_index = np.zeros((rows, self.agents), np.int64)
        self.steps = np.zeros(rows, np.int64)
        self.observation_space = ob.observation_space(options)
        self.action_space = ob.action_space(options)
        self._renderer: Renderer | None = None

    @property
    def ready(self) -> bool:
        return self.world.state is not None

    def reset(self, mask: np.ndarray, seed: int | None = None) -> tuple[np.ndarray, dict]:
        self.world.reset_rows(mask, seed)
        if seed is not None:
            mask = np.ones(self.rows, bool)
        v = self.world.state.v[:, self.world.egos]
        self.speed_index[mask] = ob.initial_speed_index(self.options, v[mask])
        self.steps[mask] = 0
        return ob.observe(self.world, self.speed_index), \
            self.info(np.zeros((self.rows, self.agents), bool))

    def step(self, actions: np.ndarray) -> Outcome:
        """`actions` checked (observe.check_actions), (rows, agents[, components])."""
        target, relative, change, index, asked = ob.decode(self.options, actions,
                                                           self.speed_index)
        if self.options.ego_driver is not None:  # a baseline driver drives: no lane request
            change, asked = np.zeros_like(change), np.zeros_like(asked)
        continuous = self.options.action["type"] == "ContinuousAction"
        off = ob.offroad(self.world, change) if continuous else np.zeros(change.shape, bool)
        frames = self.world.advance(target, relative, np.where(off, 0, change))
        self.speed_index = np.asarray(index, np.int64)
        self.steps += 1
        reward, terms = ob.reward(self.world, frames, asked, off)
        terminated = frames.crashed | (off & self.options.reward["offroad_terminal"])
        truncated = np.broadcast_to((self.steps >= self.options.max_steps)[:, None],
                                    terminated.shape)
        info = self.info(frames.crashed)
        info.update({f"rewards_{k}": v for k, v in terms.items()})
        return Outcome(ob.observe(self.world, self.speed_index), np.asarray(reward, float),
                       terminated, truncated, info)

    def info(self, crashed: np.ndarray) -> dict[str, np.ndarray]:
        s, egos = self.world.state, self.world.egos
        k = len(egos)
        return {"speed": s.v[:, egos], "crashed": np.asarray(crashed, bool),
                "lane": s.lane[:, egos],
                "episode": np.repeat(self.world.episode[:, None], k, 1),
                "run": np.repeat(self.world.runs[:, None], k, 1)}

    def first(self, out: Outcome) -> Outcome:
        """The outcome of agent 0 (the single-agent envs): arrays (rows, ...)."""
        return Outcome(out.obs[:, 0], out.reward[:, 0], out.terminated[:, 0],
                       out.truncated[:, 0], {k: v[:, 0] for k, v in out.info.items()})

    def render(self, row: int) -> np.ndarray:
        if self._renderer is None:
            self._renderer = Renderer(self.options)
        return self._renderer.frame(self.world, row)
