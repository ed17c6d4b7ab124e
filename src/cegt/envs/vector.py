"""The native vector environment: num_envs episodes on one engine batch, stepped together.

`gym.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")` builds it: every engine
step of every env is one `simulate.step` call on the (N, vehicles) batch. Env i's episode k is
engine run k * 2**24 + i of the one seed `reset(seed=s)` sets, so it does not depend on N (and env
0 is the single env seeded s). Autoreset follows Gymnasium's modes (autoreset_mode):
NEXT_STEP (default: the step after an env ends resets it, with reward 0 and its action ignored),
SAME_STEP (reset within the ending step; the final observation and info in info["final_obs"],
info["final_info"]) and DISABLED (reset by hand: reset(options={"reset_mask": mask})).
"""

from __future__ import annotations

from typing import Any, Mapping

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import observe as ob
from .core import Core
from .options import DEFAULTS, RUN_BITS, EnvError, resolve
from .single import MAX_SEED, RENDER_MODES, check_render_mode, engine_seed, render_rows


class CEGTVectorEnv(VectorEnv):
    """num_envs CEGT environments in one engine batch (module docstring)."""

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 1,
                "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, config: Mapping[str, Any] | None = None,
                 render_mode: str | None = None,
                 autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
                 defaults: Mapping[str, Any] = DEFAULTS, max_episode_steps: int | None = None):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) \
                or not 1 <= num_envs <= 2**RUN_BITS:
            raise EnvError(f"num_envs = {num_envs!r}: must be an integer in 1..{2**RUN_BITS}")
        check_render_mode(render_mode)
        mode = autoreset(autoreset_mode)
        if max_episode_steps is not None:  # gym.make_vec's name for the truncation length
            config = {**(config or {}), "duration": max_episode_steps
                      / float((config or {}).get("policy_frequency",
                                                 defaults.get("policy_frequency", 1.0)))}
        self.options = resolve(config, defaults)
        self.num_envs = int(num_envs)
        self.render_mode = render_mode
        self.autoreset_mode = mode
        self.metadata = {**self.metadata, "autoreset_mode": mode,
                         "render_fps": self.options.policy_frequency}
        self.core = Core(self.options, self.num_envs)
        self.single_observation_space = self.core.observation_space
        self.single_action_space = self.core.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._ended = np.zeros(self.num_envs, bool)  # ended at the last step (NEXT_STEP)
        self._obs: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if options:
            raise EnvError(f"reset options {sorted(options)}: unknown; allowed: reset_mask")
        if seed is not None and not isinstance(seed, (int, np.integer)):
            raise EnvError(f"seed = {seed!r}: must be None or one integer (env i's episodes "
                           "are runs of that seed, keyed by i)")
        if mask is None:
            mask = np.ones(self.num_envs, bool)
        else:
            mask = np.asarray(mask)
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
                raise EnvError(f"reset_mask = {mask!r}: must be a bool array of shape "
                               f"({self.num_envs},) with at least one True")
            if not self.core.ready and not mask.all():
                raise EnvError("reset_mask before the first reset: the first reset must "
                               "reset every env (no mask)")
            if seed is not None and not mask.all():
                raise EnvError(f"seed = {seed!r} with a partial reset_mask: the envs share one "
                               "seed; reseed by resetting every env")
        if seed is not None:
            self._np_random, _ = gym.utils.seeding.np_random(int(seed))
        if seed is None and not self.core.ready:
            seed = int(self.np_random.integers(0, MAX_SEED))
        obs, info = self._reset(mask, None if seed is None else engine_seed(seed))
        self._ended[mask] = False
        self._obs = obs if self._obs is None else np.where(_rows(mask, obs), obs, self._obs)
        return self._obs.copy(), _masked(info, mask)

    def step(self, actions):
        if not self.core.ready:
            raise EnvError("step called before reset: call reset() first")
        actions = ob.check_actions(self.options, actions, self.num_envs, batched=True)
        restart = self._ended.copy() if self.autoreset_mode == AutoresetMode.NEXT_STEP \
            else np.zeros(self.num_envs, bool)
        out = self.core.first(self.core.step(actions[:, None]))
        obs, reward = out.obs, out.reward
        terminated, truncated = out.terminated, out.truncated
        info = _masked(out.info, ~restart)
        if restart.any():  # their step was spent on the reset: reward 0, not ended
            reset_obs, reset_info = self._reset(restart)
            obs = np.where(_rows(restart, obs), reset_obs, obs)
            reward = np.where(restart, 0.0, reward)
            terminated, truncated = terminated & ~restart, truncated & ~restart
            info = _merge(info, _masked(reset_info, restart))
        ended = terminated | truncated
        if self.autoreset_mode == AutoresetMode.SAME_STEP and ended.any():
            final = {"final_obs": np.where(_rows(ended, obs), obs, 0), "_final_obs": ended,
                     "final_info": _masked(info, ended), "_final_info": ended}
            reset_obs, reset_info = self._reset(ended)
            obs = np.where(_rows(ended, obs), reset_obs, obs)
            info = _merge(_merge(info, _masked(reset_info, ended)), {})
            info.update(final)
        self._ended = ended
        self._obs = obs
        return obs.copy(), reward.astype(np.float64), terminated.copy(), truncated.copy(), info

    def _reset(self, mask: np.ndarray, seed: int | None = None):
        obs, info = self.core.reset(mask, seed)
        return obs[:, 0], {k: v[:, 0] for k, v in info.items()}

    def render(self):
        return render_rows(self.render_mode, self.core, self.num_envs)


def autoreset(mode: str | AutoresetMode) -> AutoresetMode:
    """The AutoresetMode a value or name means (NextStep, NEXT_STEP, next_step, ...)."""
    if isinstance(mode, AutoresetMode):
        return mode
    for m in AutoresetMode:
        names = (m.value.lower(), m.name.replace("_", "").lower())
        if isinstance(mode, str) and mode.replace("_", "").lower() in names:
            return m
    raise EnvError(f"autoreset_mode = {mode!r}: allowed: "
                   f"{', '.join(m.value for m in AutoresetMode)} (or their names, NEXT_STEP ...)")


def _rows(mask: np.ndarray, like: np.ndarray) -> np.ndarray:
    return mask.reshape((-1,) + (1,) * (like.ndim - 1))


def _masked(info: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """Gymnasium's vector info: each key's array and `_key`, where it is defined."""
    out = {}
    for key, value in info.items():
        value = np.asarray(value)
        out[key] = np.where(_rows(mask, value), value, np.zeros_like(value))
        out[f"_{key}"] = mask.copy()
    return out


def _merge(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Info a with b's defined entries laid over it."""
    out = dict(a)
    for key, value in b.items():
        if key.startswith("_"):
            continue
        mask = b[f"_{key}"]
        if key in out:
            out[key] = np.where(_rows(mask, value), value, out[key])
            out[f"_{key}"] = out[f"_{key}"] | mask
        else:
            out[key], out[f"_{key}"] = value, mask.copy()
    return out
