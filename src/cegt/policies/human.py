"""The `human` driver: IDM with per-vehicle parameters and Krauss's dawdling, MOBIL lane changes.

Not a driver of the paper: the human traffic that AVs share the road with in `cegt stress`
(penetration rates) and wherever `drivers.background = "human"`. Why this model, and its
literature, are in docs/stress.md. In short:

- **Car following** is the Intelligent Driver Model (Treiber, Hennecke and Helbing 2000), the
  same compiled `idm._acceleration` as the `idm` driver, but each vehicle has its own desired
  speed v0, time headway T, minimum gap s0, acceleration a and comfortable braking b: the `[idm]`
  value times exp(spread * N(0, 1)), one normal per (seed, run, vehicle, parameter) at step 0
  (Purpose.HUMAN_*). Inter-driver heterogeneity of this kind is what calibrations of IDM to
  trajectory data find (Treiber and Kesting, "Traffic Flow Dynamics", 2013, ch. 16; Kesting and
  Treiber 2008, Transp. Res. Rec. 2088).
- **Imperfection** is Krauss's dawdling (Krauss 1998, "Microscopic modeling of traffic flow:
  investigation of collision free vehicle dynamics", DLR report 98-08; SUMO's default model): each
  step the target speed v + a dt drops by sigma * a_i * dt * U(0, 1) (`human.dawdle` = sigma,
  SUMO's default 0.5; U drawn per (seed, run, step, vehicle), Purpose.HUMAN_DAWDLE).
- **Lane changes** are MOBIL (Kesting, Treiber and Helbing 2007) through `idm.mobil`, with the
  vehicle's own IDM acceleration now and the `[idm]` means for the accelerations after a change
  (a driver judges others by the typical driver, not by their hidden parameters).
- **No reaction time.** A delay needs the observations of t - tau, and the driver interface is
  stateless (a decision is a pure function of the observation and the draws); the engine keeps no
  history of observations. The one-step delay of the engine (decided at t, applied at t + dt,
  0.1 s) is the only lag. Treiber, Kesting and Helbing (2006, Physica A 360, 71) show that IDM
  drivers with reaction times up to about the time headway stay collision free when they
  anticipate, so dawdling and heterogeneity carry the human imperfection here.

Every draw is keyed by (seed, run, step, vehicle, purpose), so a run is reproducible from
(configuration, seed, run) alone and a vehicle's parameters do not depend on the batching.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import kernels
from ..config import Config
from ..random import Draws, Purpose
from .base import Decision, DecisionKind, Observation
from .idm import IDMConstants, _acceleration, idm_constants, mobil

PARAMETERS = (("desired_speed", Purpose.HUMAN_V0), ("time_headway", Purpose.HUMAN_T),
              ("min_gap", Purpose.HUMAN_S0), ("max_acceleration", Purpose.HUMAN_A),
              ("comfortable_braking", Purpose.HUMAN_B))


def vehicle_parameters(config: Config, seed: int, runs: np.ndarray, n: int) -> dict:
    """Each vehicle's IDM parameters, name -> (runs, vehicles): the `[idm]` value times
    exp(spread * N(0, 1)), the normal of (seed, run, step 0, vehicle, Purpose.HUMAN_*)."""
    at_start = Draws(seed, runs, n, 0)
    spread = config.human.spread
    return {name: getattr(config.idm, name) * np.exp(spread * at_start.normal(purpose))
            for name, purpose in PARAMETERS}


def _accelerations_py(v, gap, v_leader, v0, headway, s0, a_max, b, delta, delta_int, out):
    """IDM acceleration of every vehicle with its own parameters (`idm._acceleration`)."""
    b_runs, n = v.shape
    for r in range(b_runs):
        for i in range(n):
            c = IDMConstants(v0[r, i], delta, delta_int, headway[r, i], s0[r, i], a_max[r, i],
                             2.0 * np.sqrt(a_max[r, i] * b[r, i]))
            out[r, i] = _acceleration(v[r, i], gap[r, i], v_leader[r, i], c)


_accelerations = kernels._jit(_accelerations_py, _nrt=False)


def accelerations(obs: Observation, config: Config, params: dict) -> np.ndarray:
    """(runs, vehicles) IDM accelerations in m/s^2 at each vehicle's own parameters."""
    c = idm_constants(config.idm)
    out = np.empty(obs.shape)
    f = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    _accelerations(f(obs.v), f(obs.gap), f(obs.v_leader), *(f(params[name]) for name, _ in
                                                            PARAMETERS),
                   c.delta, c.delta_int, out)
    return out


@dataclass(frozen=True)
class Human:
    config: Config
    name: str = "human"

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        params = vehicle_parameters(self.config, draws.seed, draws.runs, obs.shape[1])
        a = accelerations(obs, self.config, params)
        dt = self.config.dynamics.dt
        dawdle = self.config.human.dawdle * params["max_acceleration"] * dt * \
            draws.uniform(Purpose.HUMAN_DAWDLE)
        target = obs.v + a * dt - dawdle
        change = mobil(obs, self.config, a).change
        return Decision(target_speed=target,
                        kind=np.full(obs.shape, DecisionKind.IDM, dtype=np.int8),
                        a_causal=np.zeros(obs.shape), p_imitation=np.full(obs.shape, np.nan),
                        lane_change=change)
