"""A PettingZoo ParallelEnv: several vehicles of one road are agents, the rest cegt traffic.

    from cegt.envs.multi import parallel_env
    env = parallel_env("cegt/Highway-v0", agents="all", config={"vehicles_count": 9})
    observations, infos = env.reset(seed=0)
    observations, rewards, terminations, truncations, infos = env.step(
        {agent: env.action_space(agent).sample() for agent in env.agents})

Agent "av_k" drives AV k (1-based, AV 1 the front-most at t = 0). Every agent has the single-agent
env's observation, action and reward (its own view of the same world; the same config keys). An
agent that collides (or, with offroad_terminal, leaves the road) is terminated and removed from
`agents` after that step, as the API requires; its vehicle stays on the road, driven by the
traffic's driver from then on. All agents are truncated together at `duration`. The world is one
engine run (run 0 of the seed's episode: episode k is run k * 2**24, as the single env).
"""

from __future__ import annotations

import functools
from typing import Any, Mapping

import numpy as np
from pettingzoo import ParallelEnv

from . import observe as ob
from .core import Core
from .options import DEFAULTS, EnvError, resolve
from .single import MAX_SEED, RENDER_MODES, check_render_mode, engine_seed


def parallel_env(env_id: str = "cegt/Highway-v0", **kwargs) -> CEGTParallelEnv:
    """The multi-agent env on the road and defaults of a registered single-agent id."""
    from . import ENV_IDS

    if env_id not in ENV_IDS:
        raise EnvError(f"env_id = {env_id!r}: unknown; allowed: {', '.join(ENV_IDS)}")
    return CEGTParallelEnv(defaults={**DEFAULTS, **ENV_IDS[env_id]}, **kwargs)


class CEGTParallelEnv(ParallelEnv):
    metadata = {"name": "cegt_parallel_v0", "render_modes": list(RENDER_MODES), "render_fps": 1,
                "is_parallelizable": True}

    def __init__(self, agents: Any = "all", config: Mapping[str, Any] | None = None,
                 render_mode: str | None = None, defaults: Mapping[str, Any] = DEFAULTS):
        check_render_mode(render_mode)
        self.options = resolve(config, defaults, agents=agents)
        self.render_mode = render_mode
        self.core = Core(self.options, 1)
        self.possible_agents = [f"av_{k + 1}" for k in self.options.agents]
        self._index = {name: j for j, name in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        self._rng = np.random.default_rng()

    # One space object per agent, as PettingZoo asks (the env lives as long as its spaces).
    @functools.lru_cache(maxsize=None)  # noqa: B019
    def observation_space(self, agent: str):
        self._known(agent)
        return self.core.observation_space

    @functools.lru_cache(maxsize=None)  # noqa: B019
    def action_space(self, agent: str):
        self._known(agent)
        return self.core.action_space

    def _known(self, agent: str) -> None:
        if agent not in self._index:
            raise EnvError(f"agent {agent!r}: unknown; allowed: {', '.join(self.possible_agents)}")

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            seed = engine_seed(seed)
            self._rng = np.random.default_rng(seed)
        elif not self.core.ready:
            seed = int(self._rng.integers(0, MAX_SEED))
        self.core.world.released[:] = False
        obs, info = self.core.reset(np.ones(1, bool), seed)
        self.agents = list(self.possible_agents)
        return ({a: obs[0, j] for a, j in self._index.items()},
                {a: _info(info, j) for a, j in self._index.items()})

    def step(self, actions: Mapping[str, Any]):
        if not self.core.ready or not self.agents:
            raise EnvError("step called before reset or after every agent ended: call reset()")
        if not isinstance(actions, Mapping):
            raise EnvError(f"actions = {actions!r}: must be a dict agent -> action")
        for name in actions:
            self._known(name)
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise EnvError(f"actions: no action for {', '.join(missing)}; every agent in "
                           "env.agents needs one")
        k = len(self.possible_agents)
        discrete = self.options.action["type"] == "DiscreteMetaAction"
        idle = ob.meta_actions(self.options).index("IDLE") if discrete else None
        batch = np.full((1, k), idle) if discrete else \
            np.zeros((1, k, self.core.action_space.shape[0]))
        for name in self.agents:
            batch[0, self._index[name]] = ob.check_actions(self.options, actions[name], 1,
                                                           batched=False)[0]
        out = self.core.step(batch)
        live = [self._index[a] for a in self.agents]
        observations = {self.possible_agents[j]: out.obs[0, j] for j in live}
        rewards = {self.possible_agents[j]: float(out.reward[0, j]) for j in live}
        terminations = {self.possible_agents[j]: bool(out.terminated[0, j]) for j in live}
        truncations = {self.possible_agents[j]: bool(out.truncated[0, j]) for j in live}
        infos = {self.possible_agents[j]: _info(out.info, j) for j in live}
        ended = np.zeros(k, bool)
        ended[[j for j in live if out.terminated[0, j]]] = True
        if ended.any():
            self.core.world.release(ended)
        self.agents = [a for a in self.agents if not (terminations[a] or truncations[a])]
        return observations, rewards, terminations, truncations, infos

    def render(self):
        if self.render_mode is None or not self.core.ready:
            return None
        return self.core.render(0)

    def close(self):
        pass


def _info(info: dict[str, np.ndarray], j: int) -> dict[str, Any]:
    return {k: v[0, j].item() for k, v in info.items()}
