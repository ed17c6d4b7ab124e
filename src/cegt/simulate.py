"""The step loop of Algorithm 2, vectorised over runs and vehicles, and nothing else.

One step, from state t to t+1:
  1. positions move with the current speeds (eq. 1); lane changes advance along their quintic path;
  2. neighbours are found by one sort; the policy decides target speeds (Algorithm 1);
  3. speeds follow the decision within the acceleration and speed bounds (eq. 2);
  4. collisions are detected (eq. 31-32) and handled: penalty to both, both slowed (Algorithm 2);
  5. the step reward is scored (eq. 10-15), the causal module updated (eq. 3-9);
  6. lane changers start a change when the policy (or the gap-acceptance rule) allows it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from . import causal, dynamics, fused, lanechange, metrics, rewards
from .config import Config
from .policies.base import Decision, Observation, Policy, complete
from .policies.mixed import Mixed
from .random import Draws, Purpose
from .road import Neighbours, gather, lane_neighbours, neighbours, period_of, spacing, wrap
from .state import State, initial_state, run_style
from .storage import POOL

# ---------------------------------------------------------------- lane changes (eq. 27-28, docs/model.md D14)


def advance_lane_changes(state: State, dt: float, duration: float):
    """(lane, target_lane, lc_elapsed) after dt more seconds; finished changes land in the target."""
    return advance_lanes(state.lane, state.target_lane, state.lc_elapsed, dt, duration)


def advance_lanes(lane: np.ndarray, target: np.ndarray, lc_elapsed: np.ndarray, dt: float,
                  duration: float):
    """`advance_lane_changes` on the lane arrays themselves (an outside integrator has no State)."""
    changing = target != lane
    elapsed = lc_elapsed + dt
    done = changing & (elapsed >= duration - 1e-9)
    return np.where(done, target, lane), target, np.where(done | ~changing, np.nan, elapsed)


def lateral(config: Config, lane: np.ndarray, target: np.ndarray, elapsed: np.ndarray):
    """(y, lateral speed, lateral acceleration) of every vehicle (eq. 28)."""
    w = config.road.lane_width
    offset, vy, ay = lanechange.lateral_offset(elapsed, config.lane_change.duration,
                                               (target - lane) * w)
    return lane * w + offset, vy, ay


def gap_acceptance(config: Config, x: np.ndarray, v: np.ndarray, lane: np.ndarray,
                   target: np.ndarray, desired: np.ndarray, u: np.ndarray) -> np.ndarray:
    """docs/model.md, step 8: a lane changer starts with probability R_lane if both new gaps are big enough.

    Needed gap to the new leader and the new follower: max(d_safe, lc_time_gap * own speed).
    """
    lc = config.lane_change
    wants = (desired != lane) & (target == lane) & (u < lc.probability)
    if not wants.any():
        return wants
    step = np.sign(desired - lane)
    b, n = x.shape
    me = np.broadcast_to(np.arange(n), (b, n))
    period = period_of(config.road)
    ahead, behind = lane_neighbours(x, lane, target, lane + step, x, me, period)
    length = config.vehicles.length
    gap_ahead = np.where(ahead >= 0, spacing(x, gather(x, ahead, 0.0), period) - length, np.inf)
    gap_behind = np.where(behind >= 0, spacing(gather(x, behind, 0.0), x, period) - length,
                          np.inf)
    need = np.maximum(config.collision.d_safe, lc.time_gap * v)
    return wants & (gap_ahead >= need) & (gap_behind >= need)


# ---------------------------------------------------------------- one step


Advance = Callable[[State], State]  # an external integrator: state at t -> state moved to t+1
Move = fused.Move  # the same integrator on the compiled step's arrays (see fused.Move)


@dataclass(frozen=True)
class StepRecord:
    """What one step produced, beyond the new state: reward terms, decision and collisions."""

    decision: Decision
    terms: dict[str, np.ndarray]
    nb: Neighbours
    y: np.ndarray
    vy: np.ndarray
    ay: np.ndarray
    in_collision: np.ndarray
    events: dynamics.Pairs
    pairs: dynamics.Pairs
    influence: np.ndarray
    e_causal: np.ndarray


def observe(config: Config, state: State, x: np.ndarray, lane, target, nb: Neighbours,
            cooperation: np.ndarray, style: np.ndarray, y: np.ndarray) -> Observation:
    v_leader = np.where(nb.leader >= 0, gather(state.v, nb.leader), 0.0)
    own = causal.influence(state.moments, config.causal.w_c) \
        if config.causal.adjustment == "own" else None  # C_i(t-1), as computed at the last step
    second = gather(nb.leader, nb.leader, -1)  # the leader's leader, -1 for none
    return Observation(x=x, v=state.v, y=y, lane=lane, target_lane=target,
                       desired_lane=state.desired_lane, leader=nb.leader, follower=nb.follower,
                       gap=nb.gap, gap_behind=nb.gap_behind, v_leader=v_leader,
                       previous_reward=state.reward, c_bar=state.c_bar, cooperation=cooperation,
                       style=style, influence=own,
                       a_leader=np.where(nb.leader >= 0, gather(state.a, nb.leader), 0.0),
                       gap_of_leader=gather(nb.gap, nb.leader, np.inf),
                       v_leader_of_leader=np.where(second >= 0, gather(state.v, second), 0.0))


def step(config: Config, policy: Policy, state: State, seed: int, runs: np.ndarray,
         style: np.ndarray, advance: Advance | None = None) -> tuple[State, StepRecord]:
    """Advance every run of the batch by one time step (Algorithm 2).

    `advance`, if given, is an external integrator (the SUMO bridge): it moves the vehicles from t
    to t+1 in place of eq. 1 and returns the state with x(t+1) (and, if it drives lane changes
    itself, the lane fields and lane-change count it observed); without it the step is unchanged.
    `state.step` (and `state.moments.n`) may be (runs,) arrays (resp. (runs, 1)): each run then
    keeps its own clock, as the RL environments need when one episode restarts (cegt.envs).
    """
    dyn, veh = config.dynamics, config.vehicles
    b, n = state.shape
    draws = Draws(seed, runs, n, state.step + 1)
    period = period_of(config.road)  # None on an open road; x stays unwrapped on a ring

    # 1. Kinematics (eq. 1) and lateral motion.
    moved = state if advance is None else advance(state)
    x = dynamics.integrate_position(state.x, state.v, dyn.dt) if advance is None else moved.x
    x = dynamics.prevent_pass_through(x, state.leader, config.collision.min_spacing, period,
                                      state.x)
    lane, target, elapsed = advance_lane_changes(moved, dyn.dt, config.lane_change.duration)
    y, vy, ay = lateral(config, lane, target, elapsed)

    # 2. Decision (Algorithm 1 or a baseline).
    nb = neighbours(x, lane, target, veh.length, period)
    r = config.rewards
    coop = rewards.cooperation(n, r.gamma, r.lam, state.c_low[:, None], state.c_high[:, None],
                               draws.uniform(Purpose.COOPERATION))
    obs = observe(config, state, x, lane, target, nb, coop, style, y)
    decision = complete(policy.decide(obs, draws), (b, n))

    # 3. Speeds (eq. 2), 4. collisions and their handling (Algorithm 2, eq. 31-32).
    v, _ = dynamics.integrate_speed(state.v, decision.target_speed, dyn.dt, dyn.a_min, dyn.a_max,
                                    dyn.v_min, dyn.v_max)
    col = config.collision
    pairs = dynamics.detect_collisions(x, y, dynamics.contact_distance(col.d_safe, veh.length,
                                                                       col.distance),
                                       col.lateral_threshold, period)
    if col.pairs == "consecutive":
        pairs = dynamics.consecutive_only(pairs, nb.leader, nb.follower)
    # The slowdown must not take a speed below v_min, the lowest speed the bounds allow.
    v = np.maximum(dynamics.collision_slowdown(v, pairs, config.collision.slowdown), dyn.v_min)
    events, keys = dynamics.new_events(pairs, state.contact_keys, n)
    in_pairs = pairs.per_vehicle((b, n))

    # 5. The realised step reward (eq. 10-15) at the speeds actually applied.
    v_leader = np.where(nb.leader >= 0, gather(v, nb.leader), 0.0)
    gap_ahead = rewards.predicted_gap(nb.gap, v_leader, v, rewards.look_ahead(config))
    terms = {
        "safety": rewards.safety(gap_ahead, r.safety_base),
        "efficiency": rewards.efficiency(v, v.mean(axis=1, keepdims=True), r.efficiency_base),
        "cooperation": coop,
        "causal": decision.a_causal,
        "collision": rewards.collision_term(r.collision_penalty, in_pairs),
    }
    reward = rewards.step_reward(terms["safety"], terms["efficiency"], terms["cooperation"],
                                 terms["causal"], terms["collision"])
    cz = config.causal
    moments = causal.update(state.moments, *causal.sample(x, reward, state.cum_reward + reward,
                                                          state.step + 1, cz.positions,
                                                          cz.reward_history), state.step)
    influence = causal.influence(moments, config.causal.w_c)
    c_bar = influence.mean(axis=1)
    total = reward.sum(axis=1)
    mean_before = causal.mean_total_before(state.total_reward_sum, state.step)
    e_causal = causal.effectiveness(reward, config.causal.cm, c_bar, mean_before)
    colliding = pairs.per_run(b).astype(float)
    first = state.step == 0

    # 6. Lane-change starts: the policy's own where it has them (MOBIL for IDM; in a mix only
    # its vehicles, `lane_change_own`), the gap-acceptance rule elsewhere.
    start = None
    if decision.lane_change is not None:
        start = decision.lane_change & (state.desired_lane != lane) & (target == lane)
    if start is None or decision.lane_change_own is not None:
        accepted = gap_acceptance(config, x, v, lane, target, state.desired_lane,
                                  draws.uniform(Purpose.LANE_CHANGE))
        start = accepted if start is None else np.where(decision.lane_change_own, start, accepted)
    step_dir = np.sign(state.desired_lane - lane)
    target = np.where(start, lane + step_dir, target)
    elapsed = np.where(start, 0.0, elapsed)

    new = replace(
        state, step=state.step + 1, x=x, v=v, a=(v - state.v) / dyn.dt, lane=lane,
        target_lane=target, lc_elapsed=elapsed, lane_changes=moved.lane_changes + start,
        reward=reward, cum_reward=state.cum_reward + reward, leader=nb.leader, moments=moments,
        c_bar=c_bar, c_low=np.where(first, colliding, np.minimum(state.c_low, colliding)),
        c_high=np.where(first, colliding, np.maximum(state.c_high, colliding)), contact_keys=keys,
        total_reward_sum=state.total_reward_sum + total)
    record = StepRecord(decision=decision, terms=terms, nb=nb, y=y, vy=vy, ay=ay,
                        in_collision=in_pairs > 0, events=events, pairs=pairs, influence=influence,
                        e_causal=e_causal)
    return new, record


# ---------------------------------------------------------------- a batch of runs


TRAJECTORY_FIELDS = ("lane", "target_lane", "x", "y", "v", "a", "vy", "ay", "steering", "gap",
                     "ttc", "ttc_signed", "reward", "reward_safety", "reward_efficiency",
                     "reward_cooperation", "reward_collision", "a_causal", "cum_reward",
                     "causal_influence", "p_imitation", "kind", "in_collision", "changing_lane",
                     "lane_changes")
RING_FIELDS = ("x_road",)  # recorded on a ring road only: x mod road.length (x is the odometer)


def _snapshot(state: State, nb: Neighbours, y, vy, ay, rec: StepRecord | None):
    """The recorded fields of one step (but those complete_block derives), arrays (runs,
    vehicles)."""
    v_leader = np.where(nb.leader >= 0, gather(state.v, nb.leader), np.nan)
    gap = np.where(np.isfinite(nb.gap), nb.gap, np.nan)
    zeros = np.zeros(state.shape)
    terms = rec.terms if rec is not None else {}
    return {
        "lane": state.lane, "target_lane": state.target_lane, "x": state.x, "y": y, "v": state.v,
        "a": state.a, "vy": vy, "ay": ay, "gap": gap,
        "ttc": metrics.ttc(gap, state.v, np.nan_to_num(v_leader)),
        "ttc_signed": metrics.ttc_signed(nb.gap, state.v, np.nan_to_num(v_leader)),
        "reward": state.reward if rec is not None else zeros,
        "reward_safety": terms.get("safety", zeros),
        "reward_efficiency": terms.get("efficiency", zeros),
        "reward_cooperation": terms.get("cooperation", zeros),
        "reward_collision": terms.get("collision", zeros),
        "a_causal": rec.decision.a_causal if rec is not None else zeros,
        "cum_reward": state.cum_reward,
        "causal_influence": rec.influence if rec is not None else zeros,
        "p_imitation": rec.decision.p_imitation if rec is not None else np.full(state.shape, np.nan),
        "kind": rec.decision.kind if rec is not None else np.zeros(state.shape, np.int8),
        "in_collision": rec.in_collision if rec is not None else np.zeros(state.shape, bool),
        "changing_lane": state.changing,
        "lane_changes": state.lane_changes,
    }


def _step_row(state: State, rec: StepRecord) -> dict[str, np.ndarray]:
    b = state.shape[0]
    row = {"c_bar": state.c_bar, "e_causal": rec.e_causal,
           "colliding_pairs": rec.pairs.per_run(b), "collision_events": rec.events.per_run(b)}
    row.update(rec.decision.diagnostics)
    return row


def kept_steps(config: Config) -> np.ndarray:
    """The steps whose trajectories are kept: every `run.record_every`-th from 0 (none if 0)."""
    every = config.run.record_every
    return np.arange(0, config.n_steps + 1, every) if every else np.zeros(0, dtype=np.int64)


def trajectory_fields(config: Config) -> tuple[str, ...]:
    """The trajectory columns of this road: TRAJECTORY_FIELDS, and RING_FIELDS on a ring."""
    return TRAJECTORY_FIELDS + (RING_FIELDS if config.road.periodic else ())


def complete_block(config: Config, block: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Kept steps (steps, runs, vehicles) with the derived fields added, in TRAJECTORY_FIELDS
    order: steering from the path (eq. 27-28) and, on a ring, x_road."""
    out = {}
    for name in trajectory_fields(config):
        if name == "steering":
            out[name] = lanechange.steering_angle(block["v"], block["a"], block["vy"], block["ay"],
                                                  config.lane_change.wheelbase)
        elif name == "x_road":
            out[name] = wrap(block["x"], config.road.length)
        else:
            out[name] = block[name]
    return out


Sink = Callable[[dict[str, np.ndarray], np.ndarray], None]  # (kept block, its step indices)
STREAM_BLOCK_ROWS = 1 << 18  # rows (vehicle-steps) a sink receives at a time: ~60 MB of fields

# The fields of a step as the recorder holds them (fused.FLOAT_FIELDS, fused.INT_FIELDS: floats,
# then integers, kind and flags too; "events" feeds the totals and is not a trajectory field).
FLOAT_FIELDS, INT_FIELDS = fused.FLOAT_FIELDS, fused.INT_FIELDS
_NARROW = {"kind": np.int8, "in_collision": bool, "changing_lane": bool}
_NARROW_AT = {name: k for k, name in enumerate(_NARROW)}
ROW_FIELDS = fused.ROW_FIELDS


def field_dtype(name: str):
    """The dtype of trajectory field `name` in the tables."""
    return _NARROW.get(name, np.int64) if name in INT_FIELDS else np.float64


_FLOAT_AT = {name: k for k, name in enumerate(FLOAT_FIELDS)}
_INT_AT = {name: k for k, name in enumerate(INT_FIELDS)}


class Recorder:
    """The kept steps' fields (`kept_steps`) in preallocated blocks, and the summaries' totals.

    Storage is (slots, fields, runs, vehicles) for floats and for ints; the last slot is scratch
    for steps that are not kept. It, the narrow casts of the tables (`narrow`) and the per-step
    fields every step has (`step_fields`) come from storage.POOL: fresh memory costs page faults.
    The numpy step hands a frame dict to `add`; the compiled step writes straight into the slots
    of `reserve` and hands its rows to `commit`.
    With a `sink`, kept steps are handed over in blocks of about `block_rows` rows (vehicle-steps)
    and dropped, so a long run of many vehicles never holds its whole trajectory.
    """

    field_index = _FLOAT_AT
    positions = np.array([_FLOAT_AT["v"], _FLOAT_AT["ttc"], _FLOAT_AT["gap"], _INT_AT["kind"],
                          _INT_AT["events"]])  # what metrics.Totals reads, for the compiled step

    def __init__(self, config: Config, shape: tuple[int, int], sink: Sink | None = None,
                 block_rows: int | None = None):
        self.config, self.sink = config, sink
        kept = kept_steps(config)
        self.kept = set(kept.tolist())
        rows = STREAM_BLOCK_ROWS if block_rows is None else block_rows
        size = max(1, rows // max(shape[0] * shape[1], 1)) if sink else max(kept.size, 1)
        self.scratch_slot = min(size, max(kept.size, 1))
        # Owned by this recorder, then by its result (storage.POOL: who gives them back, when).
        self.floats = POOL.take((self.scratch_slot + 1, len(FLOAT_FIELDS), *shape))
        self.ints = POOL.take((self.scratch_slot + 1, len(INT_FIELDS), *shape), np.int64)
        # kind and the flags as the tables hold them (int8, bool), made from `ints` by `_block`
        self.narrow = POOL.take((self.scratch_slot, len(_NARROW), *shape), np.int8)
        self.held: list[int] = []  # steps in the block, in order
        # The per-step fields every step has (fused.ROW_FIELDS), (steps + 1, runs), filled as the
        # steps come (no block of them kept, cast or joined), owned as `floats`; `filled` rows.
        self.step_fields = {name: POOL.take((config.n_steps + 1, shape[0]), _step_dtype(name))
                            for name in ROW_FIELDS}
        self.filled = 0
        self.rows: list[tuple[int, dict[str, np.ndarray]]] = []  # the others: (first row, block)
        self.totals = metrics.Totals(shape, config.metrics.ttc_threshold,
                                     config.metrics.collision_count)

    def slot(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Where step t's fields are to be written (by `add`)."""
        k = len(self.held) if t in self.kept else self.scratch_slot
        return self.floats[k], self.ints[k]

    def room(self, first: int, most: int) -> int:
        """How many steps from `first` (at most `most`) fit before the block must be handed over."""
        free = self.scratch_slot - len(self.held)
        for count in range(most):
            if first + count in self.kept:
                if free == 0:
                    return max(count, 1)  # (a full block is handed over before this is asked)
                free -= 1
        return most

    def reserve(self, steps: np.ndarray) -> np.ndarray:
        """The slots of `steps` (to be written by the compiled step, then `commit`ted)."""
        slots = np.full(len(steps), self.scratch_slot, dtype=np.int64)
        k = len(self.held)
        for j, t in enumerate(steps.tolist()):
            if t in self.kept:
                slots[j] = k
                k += 1
        return slots

    def commit(self, steps: np.ndarray, slots: np.ndarray,
               rows: dict[str, np.ndarray]) -> None:
        """Steps written to `slots` by the compiled step (which also added them to the totals),
        with their per-step fields `rows`, arrays shaped (steps, runs)."""
        rows = self._keep_rows(rows)
        self.totals.close_steps(rows, self.floats[slots[-1], _FLOAT_AT["cum_reward"]],
                                self.ints[slots[-1], _INT_AT["lane_changes"]])
        self._held(steps.tolist())

    def _keep_rows(self, rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """A block of per-step fields kept: those of every step copied into `step_fields` (the
        counts cast to integers), the others held as they are; returns the block as kept."""
        count, first = len(rows["collision_events"]), self.filled
        kept = {}
        for name, field in self.step_fields.items():
            kept[name] = field[first:first + count]
            np.copyto(kept[name], rows[name], casting="unsafe")
        others = {name: value for name, value in rows.items() if name not in kept}
        if others:
            self.rows.append((first, others))
        self.filled += count
        return kept

    def add(self, t: int, row: dict[str, np.ndarray], frame: dict[str, np.ndarray],
            events: np.ndarray | None = None) -> None:
        """Step t from the numpy step: its per-run row, its fields and new events per vehicle."""
        floats, ints = self.slot(t)
        for k, name in enumerate(FLOAT_FIELDS):
            floats[k] = frame[name]
        for k, name in enumerate(INT_FIELDS[:-1]):
            ints[k] = frame[name]
        ints[-1] = 0 if events is None else events
        rows = self._keep_rows({k: np.asarray(value)[None] for k, value in row.items()})
        if t > 0:
            f, i = _FLOAT_AT, _INT_AT
            self.totals.add(floats[f["v"]], floats[f["ttc"]], floats[f["gap"]], ints[i["kind"]],
                            ints[i["events"]], floats[f["cum_reward"]], ints[i["lane_changes"]],
                            rows)
            self.totals.add_causal(floats[f["a_causal"]])
        self._held([t])

    def _held(self, steps: list[int]) -> None:
        """Steps now written: the kept ones join the block, handed over once it is full."""
        self.held.extend(t for t in steps if t in self.kept)
        if self.sink is not None and len(self.held) == self.scratch_slot:
            self._flush()

    def _block(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        k = len(self.held)
        block = {name: self.floats[:k, j] for j, name in enumerate(FLOAT_FIELDS)}
        for j, name in enumerate(INT_FIELDS[:-1]):
            if name in _NARROW:  # cast into the pooled `narrow` (no fresh memory: page faults)
                block[name] = self.narrow[:k, _NARROW_AT[name]].view(_NARROW[name])
                np.copyto(block[name], self.ints[:k, j], casting="unsafe")
            else:
                block[name] = self.ints[:k, j]  # int64 as stored
        steps = np.asarray(self.held, dtype=np.int64)
        self.held = []
        return complete_block(self.config, block), steps

    def _flush(self) -> None:
        if self.held:
            self.sink(*self._block())

    def result(self, runs: np.ndarray) -> BatchResult:
        """The batch's result. With a sink the storage goes back to the pool now (a sink keeps
        nothing of a block: the next block overwrites it); without, the result's trajectories are
        views of it, and it goes back when the result's owner calls `BatchResult.release`, as the
        storage of its per-step fields always does."""
        if self.sink is not None:
            self._flush()
            POOL.give(self.floats, self.ints, self.narrow)
            trajectories, kept, storage = {}, np.zeros(0, dtype=np.int64), []
        else:
            trajectories, kept = self._block()
            storage = [self.floats, self.ints, self.narrow]
        storage += self.step_fields.values()
        self.floats = self.ints = self.narrow = None  # given back, or the result's from here on
        dt = self.config.dynamics.dt
        return BatchResult(runs=runs, kept_steps=kept, trajectories=trajectories,
                           steps=self._steps(len(runs)), run_summary=self.totals.run_summary(dt),
                           vehicle_summary=self.totals.vehicle_summary(dt),
                           storage=storage)

    def _steps(self, b: int) -> dict[str, np.ndarray]:
        """The per-step fields, (steps + 1, runs) each, by name: NaN in the steps of a field
        not every step has (a driver's diagnostics), where its block had none."""
        steps = {name: field[:self.filled] for name, field in self.step_fields.items()}
        for name in {name for _, rows in self.rows for name in rows}:
            steps[name] = np.full((self.filled, b), np.nan)
            for first, rows in self.rows:
                if name in rows:
                    steps[name][first:first + len(rows[name])] = rows[name]
        return {name: steps[name] for name in sorted(steps)}


def _step_dtype(name: str):
    """The dtype of per-step field `name` in the tables: integer counts, else float."""
    return np.int64 if name in metrics.ROW_COUNTS else np.float64


@dataclass(frozen=True)
class BatchResult:
    """Recorded arrays of one batch: kept trajectories (kept steps, runs, vehicles), per-step
    (steps + 1, runs), per-run (runs,) and per-vehicle (runs, vehicles) summaries."""

    runs: np.ndarray
    kept_steps: np.ndarray  # the step index of each kept trajectory frame
    trajectories: dict[str, np.ndarray]  # empty when a sink took them
    steps: dict[str, np.ndarray]
    run_summary: dict[str, np.ndarray]
    vehicle_summary: dict[str, np.ndarray]
    storage: list[np.ndarray] = field(default_factory=list, repr=False, compare=False)

    def release(self) -> None:
        """Give the recorder storage behind `trajectories` and `steps` back for the next batch,
        once they were copied out (e.g. into tables): the owner of the result calls this, and no
        one may read them (nor views of them) afterwards. Both are emptied here."""
        self.trajectories.clear()
        self.steps.clear()
        storage, self.storage[:] = list(self.storage), []
        POOL.give(*storage)


def start(config: Config, seed: int, runs: np.ndarray) -> tuple[State, Neighbours]:
    """The state at t = 0 of the given runs, with each vehicle's leader, and its neighbours."""
    state = initial_state(config, seed, runs)
    nb = neighbours(state.x, state.lane, state.target_lane, config.vehicles.length,
                    period_of(config.road))
    return replace(state, leader=nb.leader), nb


def simulate_batch(config: Config, policy: Policy, seed: int, runs: np.ndarray,
                   on_step: Callable[[], None] | None = None,
                   advance: Advance | None = None, sink: Sink | None = None,
                   initial: State | None = None, correct: Advance | None = None,
                   move: Move | None = None,
                   replay: fused.Replay | None = None) -> BatchResult:
    """Simulate the given global run indices together, recording as `config.run` says.

    `advance` (see `step`) lets an external simulator integrate the motion; None: eq. 1. `move`,
    given with it, is the same integrator on the compiled step's arrays (fused.Move): then the
    compiled phases run the batch too, a step at a time, with the same bits. Where
    `fused.supports` says so (CEGT, EGT, IDM and outside drivers, alone or mixed per vehicle, on
    the engine's own motion) the compiled phases run the batch (`fused.Loop`), with the same
    bits; everything else takes `step`. `sink` (see Recorder) receives the kept trajectory blocks
    instead of the result. A `policies.mixed.Mixed` (drivers per vehicle) is bound to the batch's
    runs first. An outside source of the scene (a recorded scene, cegt.realtraffic) may give the
    state at t = 0 (`initial`, in place of `state.initial_state`) and `correct`, a function
    applied to the state after every step, before it is recorded (the recorded speeds of
    replayed vehicles); either takes the numpy step. Without them nothing changes. `replay`
    (fused.Replay), given with them, is the same scene for the compiled step, which then runs it
    in place of `advance` and `correct` where `fused.supports` says so. A Mixed already bound
    (masks set: a scene's assignment) keeps its masks.
    """
    runs = np.asarray(runs, dtype=np.int64)
    if isinstance(policy, Mixed) and policy.masks is None:  # drivers per vehicle: this batch's
        policy = policy.for_batch(seed, runs)
    if initial is None:
        state, nb = start(config, seed, runs)
    else:
        nb = neighbours(initial.x, initial.lane, initial.target_lane, config.vehicles.length,
                        period_of(config.road))
        state = replace(initial, leader=nb.leader)
    b, n = state.shape
    y, vy, ay = lateral(config, state.lane, state.target_lane, state.lc_elapsed)
    recorder = Recorder(config, (b, n), sink)
    recorder.add(0, {"c_bar": np.zeros(b), "e_causal": np.zeros(b),
                     "colliding_pairs": np.zeros(b, np.int64),
                     "collision_events": np.zeros(b, np.int64)},
                 _snapshot(state, nb, y, vy, ay, None))
    if replay is not None:  # a recorded scene: compiled where it can follow it
        compiled = fused.supports(config, policy, None, replay=replay)
    else:
        compiled = (initial is None and correct is None
                    and fused.supports(config, policy, advance, move))
    if compiled:
        loop = fused.Loop(config, policy, seed, runs, state, move, replay)
        while loop.step_index < config.n_steps:
            # With outside drivers a step at a time (each decided in Python between two halves).
            count = 1 if loop.outside else recorder.room(
                loop.step_index + 1, min(fused.BLOCK, config.n_steps - loop.step_index))
            loop.advance(recorder, count)  # (A_causal added to the totals, as `add` does)
            if on_step is not None:
                for _ in range(count):
                    on_step()
        loop.release()
        return recorder.result(runs)
    style = run_style(config, seed, runs)
    for _ in range(config.n_steps):
        state, rec = step(config, policy, state, seed, runs, style, advance)
        if correct is not None:
            state = correct(state)
        counted = metrics.counted(config.metrics.collision_count, rec.events, rec.pairs)
        recorder.add(state.step, _step_row(state, rec),
                     _snapshot(state, rec.nb, rec.y, rec.vy, rec.ay, rec),
                     counted.per_vehicle((b, n)))
        if on_step is not None:
            on_step()
    return recorder.result(runs)
