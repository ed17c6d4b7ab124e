"""The batched world behind every environment: B episodes, one engine run each, stepped together.

Row b of the batch is env b. Its episode k is engine run `options.run_index(b, k)` of one engine
seed, so an episode is a pure function of (seed, env index, episode), whatever the number of envs.
The state is the engine's `State` with a clock per row (`step` (B,), `moments.n` (B, 1)), so
one row can restart (`reset_rows`) while the others drive on, and each row sees the random numbers
it would see alone (simulate.step). The agent's vehicle is driven by `Agent`, an outside driver
placed in a `policies.mixed.Mixed` beside the traffic's drivers. Where `fused.supports` says so the
batch lives in a `fused.Loop` with a clock per row: an engine step is its compiled phases around
one `Agent.decide` call (the engine's outside-driver path), and what the env reads (the state,
collisions, reward terms) comes from the loop's arrays and the step's recorded fields (`_Frame`);
otherwise one `simulate.step` call per engine step, with the same bits (tests/test_envs.py).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .. import fused
from ..causal import Moments
from ..config import mixes
from ..fused import FLOAT_FIELDS, INT_FIELDS
from ..lanechange import lateral_offset
from ..metrics import Totals
from ..policies import registry
from ..policies.base import Decision, DecisionKind, Observation
from ..policies.mixed import Mixed, assignment, drivers_of
from ..random import Draws
from ..simulate import Recorder, start, step
from ..state import State, run_style
from .options import Options, run_index


class Agent:
    """The outside driver of the agents' vehicles: the speeds and lane changes the env set.

    `decide` fills the agents' columns `egos` (the Mixed takes only those from it); `target` is a
    target speed (m/s) per (row, agent), or with `relative` an acceleration a, the target then
    v + a dt. Its only state is the action of the current env step, set before stepping.
    """

    name = "agent"

    def __init__(self, egos: np.ndarray, rows: int, dt: float):
        self.egos, self.dt = egos, dt
        self.target = np.zeros((rows, len(egos)))
        self.relative = False
        self.change = np.zeros((rows, len(egos)), bool)
        self._fields: tuple[np.ndarray, ...] | None = None  # kind, a_causal, p_imitation

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        target = np.array(obs.v, dtype=float, copy=True)
        own = obs.v[:, self.egos] + self.target * self.dt if self.relative else self.target
        target[:, self.egos] = own
        change = np.zeros(obs.shape, bool)
        change[:, self.egos] = self.change
        if self._fields is None or self._fields[0].shape != obs.shape:
            # Whole arrays (never written), so policies.base.complete has nothing to broadcast.
            self._fields = (np.full(obs.shape, DecisionKind.EXTERNAL, np.int8),
                            np.zeros(obs.shape), np.full(obs.shape, np.nan))
        kind, a_causal, p_imitation = self._fields
        return Decision(target_speed=target, kind=kind, a_causal=a_causal,
                        p_imitation=p_imitation, lane_change=change)


# The recorded field of each paper reward term (observe.reward, options.PAPER_TERMS).
TERM_FIELDS = {"safety": fused.F_SAFETY, "efficiency": fused.F_EFFICIENCY,
               "cooperation": fused.F_COOPERATION, "causal": fused.F_A_CAUSAL,
               "collision": fused.F_COLLISION}


class _Frame:
    """What fused.Loop records one engine step into (simulate.Recorder's interface): one slot of
    the step's fields, read by the World before the next step; no kept steps, no per-step rows.
    The totals are accumulated (the compiled step adds to them) but never summarised."""

    positions = Recorder.positions
    scratch_slot = 0  # every step goes to the scratch slot: none is kept

    def __init__(self, config, shape: tuple[int, int]):
        self.floats = np.zeros((1, len(FLOAT_FIELDS), *shape))
        self.ints = np.zeros((1, len(INT_FIELDS), *shape), dtype=np.int64)
        self.totals = Totals(shape, config.metrics.ttc_threshold, config.metrics.collision_count)

    def reserve(self, steps: np.ndarray) -> np.ndarray:
        return np.zeros(len(steps), dtype=np.int64)

    def commit(self, steps, slots, rows) -> None:
        pass


@dataclass
class Frames:
    """What the engine steps of one env step produced for the agents, (rows, agents)."""

    crashed: np.ndarray  # bool: in collision at any of them
    paper: np.ndarray  # the reward terms (options.reward paper_terms) summed over them


class World:
    """B envs on one engine batch (module docstring)."""

    def __init__(self, options: Options, rows: int):
        self.options, self.rows = options, rows
        config = options.config
        self.config = config
        self.egos = np.asarray(options.agents, dtype=np.int64)
        self.agent = Agent(self.egos, rows, config.dynamics.dt)
        self.released = np.zeros(len(self.egos), bool)  # agents handed to the traffic
        names = drivers_of(config, options.traffic) if mixes(config) else (options.traffic,)
        if options.ego_driver is not None and options.ego_driver not in names:
            names = names + (options.ego_driver,)
        self.drivers = ("agent",) + names
        self.policy = Mixed(name="agent", config=config, drivers=self.drivers,
                            policies=(self.agent,) + tuple(registry.build(nm, config)
                                                          for nm in names))
        self.seed = 0
        self.env_index = np.arange(rows, dtype=np.int64)
        self.episode = np.zeros(rows, dtype=np.int64)
        self.runs = run_index(self.env_index, self.episode)
        self.codes = np.zeros((rows, config.vehicles.n_vehicles), dtype=np.int64)
        self.style = np.zeros(rows)
        self._state: State | None = None  # the numpy path's state
        self.compiled = fused.supports(config, self.policy, None)
        self.loop: fused.Loop | None = None  # the compiled path's batch
        self.frame = _Frame(config, (rows, config.vehicles.n_vehicles)) if self.compiled \
            else None
        self._a = np.zeros((rows, config.vehicles.n_vehicles))  # m/s^2, the compiled path's a
        self._view: State | None = None

    @property
    def state(self) -> State | None:
        """The batch state now (None before the first reset); on the compiled path its arrays
        are views of the loop's, valid until the next engine step or reset."""
        if self.loop is None:
            return self._state
        if self._view is None:
            loop, w = self.loop, self.loop.world
            m = w.moments
            moments = Moments(loop.clock[:, None], m[0], m[1], m[2], m[3], m[4], shift_p=m[5],
                              shift_r=m[6])
            self._view = State(
                step=loop.clock, x=w.x, v=w.v, a=self._a, lane=w.lane, target_lane=w.target,
                desired_lane=w.desired, lc_elapsed=w.elapsed, lane_changes=w.lane_changes,
                reward=w.reward, cum_reward=w.cum_reward, leader=w.leader, moments=moments,
                c_bar=w.c_bar, c_low=w.c_low, c_high=w.c_high, contact_keys=loop.keys,
                total_reward_sum=w.total_sum)
        return self._view

    # ------------------------------------------------------------ episodes

    def reset_rows(self, mask: np.ndarray, seed: int | None = None) -> None:
        """Start the next episode of the rows in `mask` (episode 0 of every row with `seed`)."""
        mask = np.asarray(mask, bool)
        if seed is not None:
            self.seed = int(seed)
            self.episode[:] = 0
            mask = np.ones(self.rows, bool)
        elif self.state is not None:
            self.episode[mask] += 1
        first = seed is not None or self.state is None
        self.runs = run_index(self.env_index, self.episode)
        runs = self.runs[mask]
        config = self.config
        fresh, _ = start(config, self.seed, runs)
        if mixes(config):
            codes = assignment(config, self.options.traffic, self.seed, runs) + 1
        else:
            codes = np.ones((len(runs), config.vehicles.n_vehicles), dtype=np.int64)
        ego_code = 0 if self.options.ego_driver is None else \
            self.drivers.index(self.options.ego_driver)
        codes[:, self.egos] = ego_code  # the agent (or ego_driver: actions unused)
        codes[:, self.egos[self.released]] = 1
        self.codes[mask] = codes
        self.style[mask] = run_style(config, self.seed, runs)
        self._bind(rebind=False)  # (the loop is rebound by restart, or built anew)
        self._view = None
        if not self.compiled:
            self._state = self._scatter(fresh, mask)
        elif first:  # a new batch: every row at its step 0, a clock per row
            if self.loop is not None:
                self.loop.release()
            self.loop = fused.Loop(config, self.policy, self.seed, self.runs,
                                   replace(fresh, step=np.zeros(self.rows, np.int64)))
            self._a[:] = 0.0
        else:
            self.loop.restart(mask, fresh, self.runs, self.policy)
            self._a[mask] = 0.0

    def release(self, agents: np.ndarray) -> None:
        """Hand the vehicles of `agents` (bool per agent) to the traffic's driver from now on
        (a multi-agent env's agent that has ended; its vehicle stays on the road)."""
        self.released |= agents
        self.codes[:, self.egos[agents]] = 1
        self._bind()

    def _bind(self, rebind: bool = True) -> None:
        self.policy = replace(self.policy, masks=tuple(self.codes == j
                                                       for j in range(len(self.drivers))))
        if rebind and self.loop is not None:
            self.loop.rebind(self.policy)

    def _scatter(self, fresh: State, mask: np.ndarray) -> State:
        """The batch state with the rows of `mask` replaced by `fresh` (their step 0)."""
        b, n = self.rows, self.config.vehicles.n_vehicles
        old = self._state
        if old is None:  # the first reset: every row, and a clock per row
            z = np.zeros((b, n))
            moments = Moments(np.zeros((b, 1), np.int64), z, z, z, z, z, shift_p=z, shift_r=z)
            return replace(fresh, step=np.zeros(b, np.int64), moments=moments)
        out = {}
        for name in ("x", "v", "a", "lane", "target_lane", "desired_lane", "lc_elapsed",
                     "lane_changes", "reward", "cum_reward", "leader", "c_bar", "c_low",
                     "c_high", "total_reward_sum"):
            value = np.array(getattr(old, name), copy=True)
            value[mask] = getattr(fresh, name)
            out[name] = value
        step_ = np.array(old.step, copy=True)
        step_[mask] = 0
        m = old.moments
        moments = replace(m, n=np.where(mask[:, None], 0, m.n),
                          **{k: np.where(mask[:, None], 0.0, getattr(m, k))
                             for k in ("mean_p", "mean_r", "m2_p", "m2_r", "c_pr")})
        keys = old.contact_keys  # (row * n + lo) * n + hi: drop the restarted rows' contacts
        keys = keys[~mask[keys // (n * n)]] if keys.size else keys
        return replace(old, step=step_, moments=moments, contact_keys=keys, **out)

    # ------------------------------------------------------------ stepping

    def advance(self, target: np.ndarray, relative: bool, change: np.ndarray) -> Frames:
        """One env step: `options.frames` engine steps with the agents' actions held.

        `target`, `change` are (rows, agents); `change` is -1 (toward lane 0, the right), 0 or
        +1 (left): a lane change toward it starts at the first engine step if the vehicle is not
        changing lanes already and the lane exists (docs/rl.md, actions)."""
        state, egos, n_lanes = self.state, self.egos, self.config.road.n_lanes
        lane, target_lane = state.lane[:, egos], state.target_lane[:, egos]
        wanted = np.clip(lane + change, 0, n_lanes - 1)
        starts = (change != 0) & (target_lane == lane) & (wanted != lane)
        ego_desired = np.where(starts, wanted, target_lane)
        self.agent.target, self.agent.relative = np.asarray(target, float), relative
        # The paper's terms are summed only where the reward is theirs (observe.reward).
        terms = self.options.reward["paper_terms"] if self.options.reward["type"] == "paper" \
            else ()
        crashed = np.zeros(starts.shape, bool)
        paper = np.zeros(starts.shape)
        if self.loop is not None:
            self.loop.world.desired[:, egos] = ego_desired
            floats, ints = self.frame.floats[0], self.frame.ints[0]
            self._view = None
            for frame in range(self.options.frames):
                self.agent.change = starts if frame == 0 else np.zeros(starts.shape, bool)
                self.loop.advance(self.frame, 1)
                crashed |= ints[fused.I_IN_COLLISION][:, egos] != 0
                for name in terms:
                    paper += floats[TERM_FIELDS[name]][:, egos]
            self._a[:] = floats[fused.F_A]
            return Frames(crashed=crashed, paper=paper)
        desired = np.array(state.desired_lane, copy=True)
        desired[:, egos] = ego_desired
        state = replace(state, desired_lane=desired)
        for frame in range(self.options.frames):
            self.agent.change = starts if frame == 0 else np.zeros(starts.shape, bool)
            state, rec = step(self.config, self.policy, state, self.seed, self.runs, self.style)
            crashed |= rec.in_collision[:, egos]
            for name in terms:
                paper += np.broadcast_to(rec.terms[name], state.shape)[:, egos]
        self._state = state
        return Frames(crashed=crashed, paper=paper)

    def lateral(self):
        """(y, vy) of every vehicle in the current state (eq. 28): simulate.lateral's, computed
        for the vehicles changing lanes only (the others are at lane * lane_width, vy 0)."""
        s, width = self.state, self.config.road.lane_width
        y, vy = s.lane * width, np.zeros(s.shape)
        moving = ~np.isnan(s.lc_elapsed)
        if moving.any():
            offset, vy[moving], _ = lateral_offset(s.lc_elapsed[moving],
                                                   self.config.lane_change.duration,
                                                   (s.target_lane - s.lane)[moving] * width)
            y[moving] = y[moving] + offset
        return y, vy
