"""EGT: Algorithm 1 without the causal module: A_causal = 0, P_imitation fixed (docs/model.md D12)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..random import Draws, Purpose
from .base import Decision, Observation, register
from .cegt import evolve


@register("egt")
@dataclass(frozen=True)
class EGT:
    config: Config
    name: str = "egt"

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        a_causal = np.zeros(obs.shape)
        p_imitation = np.full(obs.shape, self.config.evolution.p_imitation)
        imitating = draws.uniform(Purpose.STRATEGY) < p_imitation
        return evolve(obs, draws, self.config, a_causal, p_imitation, imitating)
