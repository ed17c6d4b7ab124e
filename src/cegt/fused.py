"""The compiled step: named phases of Algorithm 2 over the whole batch, each run's vehicles driven
by their own driver (CEGT, EGT, IDM/MOBIL, Nash, Stackelberg, scripted compiled; any other driver
decided from outside).

`simulate.step` composes numpy functions and the policy's `decide`; each of its few hundred calls
costs microseconds of dispatch, which at a few vehicles per run is most of the step. Here the same
step of Algorithm 2 (eq. 1-2, 10-25, 27-28, 31-32; docs/model.md step 8 for lane-change starts) is
a sequence of compiled phases, each a loop over the runs of the batch, in the order of
`simulate.step`:

  _move                      1. positions (eq. 1), the pass-through net, lane changes advanced,
                                lateral motion (eq. 27-28)
  _neighbours                2. one sort per run (kept from the last step where it holds),
                                leaders and followers (road.neighbours)
  _decide                    3. cooperation draws (eq. 13-15) and the built-in drivers' decisions
                                (Algorithm 1 for CEGT and EGT; IDM and MOBIL)
  (outside drivers)             decided in Python on the whole batch, between two compiled calls
  _speeds_and_collisions     4. speeds (eq. 2), collisions (eq. 31-32) and their handling
  _reward_and_causal         5. the step reward (eq. 10-15) and the causal module (eq. 3-9)
  _lane_change_starts        6. the driver's own starts (MOBIL) or the gap-acceptance rule
  _record                    7. the new state and the recorded fields of the step

Every phase performs the IEEE operations of its numpy twin in the same order (sums over vehicles
follow numpy's pairwise summation), so a run's results are bit for bit those of `simulate.step`
(tests/test_fused.py, tests/test_fused_mixed.py). The constants come by name (`Params`), the
state and the working arrays as named tuples (`World`, `Work`, all (runs, vehicles)), and the
recorded fields are indexed by constants derived from FLOAT_FIELDS and INT_FIELDS.

Which driver decides a vehicle is its code in a (runs, vehicles) array (`Drive`): one policy for
all, or a `policies.mixed.Mixed` of several. Without outside drivers a block of up to BLOCK steps
is one compiled call (`_steps`); with some, every step is two compiled calls (`_until_decision`,
`_after_decision`) around one `decide` call per outside driver on the whole batch, whose
observation is a set of copies of the working arrays (a driver may keep or change them).
An outside integrator (the SUMO bridge: SUMO moves the vehicles) is a Python call before each
step (`Move`, `Loop._moved`) that writes x(t+1) where eq. 1 would (`Params.given`); phases 1-7
then run on those positions, one step a call.

What depends on the draws alone is made for a block of steps beforehand: the normal draws
(kernels.normal_grid) and the imitation thresholds on A_causal (causal.imitation_threshold, the
form of eq. 17 both paths decide with); the recorded P_imitation (eq. 17 itself, with
cegt.random's arithmetic exp: causal.imitation_probability_block) is made afterwards. Used when
the kernels are on, the motion is the engine's own or a `Move`'s, the causal window never wraps
within the run and no reading switch is set (`supports`); everything else takes
`simulate.step`. A recorded scene (cegt.realtraffic) comes as a `Replay`: its replayed
vehicles are Drive.REPLAY, and three guarded hooks (`_replay_advance` in phase 1,
`_replay_decide` in phase 3, `_replay_correct` after phase 7) do what the numpy step's outside
hooks `advance` and `correct` (realtraffic.replay.Replayer) do. Nash and Stackelberg decide
through their per-run deciders (policies/nash.py, stackelberg.py: `_play`), the same functions
their numpy `decide` loops over.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Callable, NamedTuple

import numpy as np

from . import causal, kernels, lanechange
from .causal import adjustment_at, effectiveness_at, influence_at, mean_total_at, welford_at
from .config import Config, readings_set
from .dynamics import position_at, slowdown_at, speed_at
from .kernels import _accumulate_compiled as _accumulate
from .kernels import _jit, _run_stream, _uniform_of, numba
from .lanechange import path_at
from .metrics import ttc_at, ttc_signed_at
from .policies.base import DecisionKind, Observation, complete, trial_offsets
from .policies.cegt import CEGT, imitation_target_at
from .policies.egt import EGT
from .policies.idm import IDMMobil, _lower_bound, _mobil_terms, _segment, idm_constants
from .policies.idm import mobil_constants
from .policies.idm import _acceleration as _idm_acceleration
from .policies.idm import target_at as _idm_target
from .policies.mixed import Mixed
from .policies import nash, predict, stackelberg
from .policies.nash import Nash
from .policies import scripted
from .policies.scripted import Scripted
from .policies.stackelberg import Stackelberg
from .random import Draws, Purpose
from .random import _normal_rows_compiled as _normal_rows
from .random import _uniform_rows_compiled as _uniform_rows
from .rewards import collision_at, cooperation_at, efficiency_at, predicted_gap_at, safety_at
from .rewards import step_reward_at
from .state import run_style
from .storage import POOL

BLOCK = 64  # steps advanced by one compiled call (their draws made in one vectorised call)

# ---------------------------------------------------------------- recorded fields, by name

# The fields of a step as the recorder holds them (simulate.Recorder): floats, then integers
# (kind and flags too); "events" (new collision events per vehicle) feeds the totals and is not a
# trajectory field. simulate re-exports both tuples.
FLOAT_FIELDS = ("x", "y", "v", "a", "vy", "ay", "gap", "ttc", "ttc_signed", "reward",
                "reward_safety", "reward_efficiency", "reward_cooperation", "reward_collision",
                "a_causal", "cum_reward", "causal_influence", "p_imitation")
INT_FIELDS = ("lane", "target_lane", "kind", "in_collision", "changing_lane", "lane_changes",
              "events")
ROW_FIELDS = ("c_bar", "e_causal", "colliding_pairs", "collision_events")

_F = {name: k for k, name in enumerate(FLOAT_FIELDS)}
_I = {name: k for k, name in enumerate(INT_FIELDS)}
_R = {name: k for k, name in enumerate(ROW_FIELDS)}
F_X, F_Y, F_V, F_A = _F["x"], _F["y"], _F["v"], _F["a"]
F_VY, F_AY, F_GAP, F_TTC, F_TTC_SIGNED = _F["vy"], _F["ay"], _F["gap"], _F["ttc"], _F["ttc_signed"]
F_REWARD, F_SAFETY, F_EFFICIENCY = _F["reward"], _F["reward_safety"], _F["reward_efficiency"]
F_COOPERATION, F_COLLISION = _F["reward_cooperation"], _F["reward_collision"]
F_A_CAUSAL, F_CUM_REWARD = _F["a_causal"], _F["cum_reward"]
F_INFLUENCE, F_P_IMITATION = _F["causal_influence"], _F["p_imitation"]
I_LANE, I_TARGET, I_KIND = _I["lane"], _I["target_lane"], _I["kind"]
I_IN_COLLISION, I_CHANGING, I_LANE_CHANGES = _I["in_collision"], _I["changing_lane"], \
    _I["lane_changes"]
I_EVENTS = _I["events"]
R_C_BAR, R_E_CAUSAL = _R["c_bar"], _R["e_causal"]
R_PAIRS, R_EVENTS = _R["colliding_pairs"], _R["collision_events"]

IMITATION, MUTATION = int(DecisionKind.IMITATION), int(DecisionKind.MUTATION)
IDM = int(DecisionKind.IDM)
EXTERNAL = int(DecisionKind.EXTERNAL)


# ---------------------------------------------------------------- who drives a vehicle


class Drive(IntEnum):
    """Who decides a vehicle's target speed in the compiled step (`Loop.codes`)."""

    CEGT = 0
    EGT = 1
    IDM = 2  # IDM speeds and MOBIL's lane-change starts
    OUTSIDE = 3  # any other driver: decided in Python between the two halves of a step
    NASH = 4  # the per-run decider of policies/nash.py
    STACKELBERG = 5  # the per-run decider of policies/stackelberg.py
    REPLAY = 6  # follows a recording (the batch's Replay: realtraffic.replay)
    SCRIPTED = 7  # the speed profile of policies/scripted.py (`Script`)


_CEGT, _EGT, _IDM, _OUTSIDE = int(Drive.CEGT), int(Drive.EGT), int(Drive.IDM), int(Drive.OUTSIDE)
_NASH, _STACKELBERG = int(Drive.NASH), int(Drive.STACKELBERG)
_REPLAY = int(Drive.REPLAY)
_SCRIPTED = int(Drive.SCRIPTED)
_CONSTANT, _BRAKE, _OSCILLATE, _CUT_IN = (scripted.PROFILES.index(name) for name in
                                          ("constant", "brake", "oscillate", "cut_in"))
_BUILT_IN = {CEGT: Drive.CEGT, EGT: Drive.EGT, IDMMobil: Drive.IDM, Nash: Drive.NASH,
             Stackelberg: Drive.STACKELBERG, Scripted: Drive.SCRIPTED}


class Recorded:
    """The base of a driver whose vehicles follow a recording (realtraffic.replay.ReplayDriver):
    the compiled step takes their speeds from the batch's `Replay` (Drive.REPLAY)."""


def drive_of(policy) -> Drive | None:
    """The code of a driver of whole vehicles (not a Mixed); None where the step cannot run it."""
    built_in = _BUILT_IN.get(type(policy))
    if built_in is not None:
        return built_in
    if isinstance(policy, Recorded):
        return Drive.REPLAY
    return None if isinstance(policy, Mixed) else Drive.OUTSIDE


def _drivers(policy) -> tuple:
    return policy.policies if isinstance(policy, Mixed) else (policy,)


def supports(config: Config, policy, advance, move=None, replay=None) -> bool:
    """Whether the compiled step reproduces `simulate.step` for this policy and configuration
    (an outside integrator `advance` only with its array form `move`, Move; a recorded scene's
    vehicles need its `replay`, a Replay, to follow)."""
    window = config.causal.window
    return (kernels.enabled() and (advance is None or move is not None)
            and all(drive_of(p) is not None for p in _drivers(policy))
            and (replay is not None
                 or all(drive_of(p) != Drive.REPLAY for p in _drivers(policy)))
            and (window == 0 or window > config.n_steps) and not readings_set(config))


# ---------------------------------------------------------------- constants, state, working arrays


class Params(NamedTuple):
    """The constants of the step, by name (the config fields they come from: `params`)."""

    dt: float  # s
    a_min: float  # m/s^2
    a_max: float
    v_min: float  # m/s
    v_max: float
    min_spacing: float  # m, the pass-through net
    duration: float  # s, of a lane change
    lane_width: float  # m
    length: float  # m, of a vehicle
    coop_scale: float  # (N - 1) gamma (eq. 13)
    neg_lam: float  # -lambda
    sigma: float  # m/s, imitation noise (eq. 21)
    vicinity: float  # m
    horizon: float  # s, the safety term's look-ahead
    safety_base: float
    efficiency_base: float
    penalty: float  # P_collision
    d_safe: float  # m
    lateral_threshold: float  # m
    slowdown: float  # share of speed kept in a collision
    w_c: float  # causal weight
    cm: float  # causal noise scale (eq. 16)
    p_imitation: float  # EGT's fixed P_imitation
    lc_probability: float  # R_lane
    lc_time_gap: float  # s
    period: float  # m, ring circumference (inf on an open road)
    done_at: float  # s, a lane change is done when its elapsed time reaches this
    periodic: int  # 1 on a ring road
    given: int = 0  # 1: x(t+1) comes from an outside integrator (Move), written before _move


# An outside integrator (the SUMO bridge) on the compiled step's arrays, called before each step:
# (x, v, lane, target, lc_elapsed, lane_changes) at t -> x(t+1) written into `out` (Work.x_new),
# in place of eq. 1; one that changes lanes itself (SUMO's drivers) overwrites lane, target,
# lc_elapsed and lane_changes in place, as `simulate.step`'s `advance` returns them.
Move = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                 np.ndarray], None]


def params(config: Config) -> Params:
    dyn, r, c, ev = config.dynamics, config.rewards, config.causal, config.evolution
    lc, col = config.lane_change, config.collision
    n = config.vehicles.n_vehicles
    f = float
    return Params(
        dt=f(dyn.dt), a_min=f(dyn.a_min), a_max=f(dyn.a_max), v_min=f(dyn.v_min),
        v_max=f(dyn.v_max), min_spacing=f(col.min_spacing), duration=f(lc.duration),
        lane_width=f(config.road.lane_width), length=f(config.vehicles.length),
        coop_scale=f((n - 1) * r.gamma), neg_lam=f(-r.lam), sigma=f(ev.sigma),
        vicinity=f(ev.vicinity), horizon=f(r.safety_horizon), safety_base=f(r.safety_base),
        efficiency_base=f(r.efficiency_base), penalty=f(r.collision_penalty),
        d_safe=f(col.d_safe), lateral_threshold=f(col.lateral_threshold),
        slowdown=f(col.slowdown), w_c=f(c.w_c), cm=f(c.cm), p_imitation=f(ev.p_imitation),
        lc_probability=f(lc.probability), lc_time_gap=f(lc.time_gap),
        period=f(config.road.length) if config.road.periodic else np.inf,
        done_at=f(lc.duration - 1e-9), periodic=int(config.road.periodic))


class World(NamedTuple):
    """The state of the batch, (runs, vehicles) unless marked, advanced in place."""

    x: np.ndarray
    v: np.ndarray
    a: np.ndarray  # m/s^2, the acceleration applied in the last step (the prediction's a_l)
    lane: np.ndarray
    target: np.ndarray
    desired: np.ndarray
    elapsed: np.ndarray  # s into the current lane change, NaN when not changing
    lane_changes: np.ndarray
    reward: np.ndarray
    cum_reward: np.ndarray
    leader: np.ndarray
    moments: np.ndarray  # (7, runs, vehicles): the running (position, reward) co-moments
    c_bar: np.ndarray  # (runs,)
    c_low: np.ndarray  # (runs,)
    c_high: np.ndarray  # (runs,)
    total_sum: np.ndarray  # (runs,)


class Replay(NamedTuple):
    """A recorded scene the batch follows (realtraffic.replay, its module docstring says what is
    replayed, driven and parked): the recording, arrays (steps + 1, vehicles) shared by the runs,
    the parking places, and who is on the road, (runs, vehicles), advanced in place. `on` is
    False (and the arrays empty) outside a scene run. Phase 1 applies `Replayer.advance`
    (`_replay_advance`), phase 3 decides the replayed vehicles (`_replay_decide`) and, after
    phase 7, `_replay_correct` applies `Replayer.correct`, with the same operations."""

    on: bool
    last: int  # the recording's last step
    road_end: float  # m: a driven vehicle leaves once its x passes it
    s: np.ndarray  # m, recorded positions (0 where absent)
    v: np.ndarray  # m/s, recorded speeds (NaN where absent): the replayed vehicles' targets ...
    v0: np.ndarray  # ... and (0 where absent) the speed set after the step
    lane: np.ndarray  # recorded lanes
    present: np.ndarray  # bool: recorded at the step
    replayed: np.ndarray  # bool (vehicles,)
    first: np.ndarray  # (vehicles,) the first recorded step
    park: np.ndarray  # (vehicles,) m, where an absent vehicle waits ...
    park_lane: np.ndarray  # (vehicles,) ... in a lane of its own
    entry: np.ndarray  # (vehicles,) a driven vehicle's desired lane from its entry on, or -1
    parked_v: np.ndarray  # (steps + 1,) m/s, the absent vehicles' speed
    now: np.ndarray  # bool (runs, vehicles): on the road
    entering: np.ndarray  # bool (runs, vehicles): entered at this step
    left: np.ndarray  # bool (runs, vehicles): a driven vehicle that left for good
    v_before: np.ndarray  # (runs, vehicles) m/s, the speed before the step
    changes: np.ndarray  # (runs, vehicles) lane changes after phase 1
    clock: np.ndarray  # (runs,) each run's step before this one: the Loop's clock (that array)
    seen: np.ndarray  # bool (steps + 1, runs, vehicles): `now` of every step (the output)


def no_replay() -> Replay:
    """The Replay of a batch without a recorded scene (off)."""
    f, i = np.zeros((0, 0)), np.zeros((0, 0), dtype=np.int64)
    flag = np.zeros((0, 0), dtype=np.bool_)
    f1, i1 = np.zeros(0), np.zeros(0, dtype=np.int64)
    return Replay(on=False, last=0, road_end=0.0, s=f, v=f, v0=f, lane=i, present=flag,
                  replayed=np.zeros(0, dtype=np.bool_), first=i1, park=f1, park_lane=i1,
                  entry=i1, parked_v=f1, now=flag, entering=flag, left=flag, v_before=f, changes=i,
                  clock=i1, seen=np.zeros((0, 0, 0), dtype=np.bool_))


class Work(NamedTuple):
    """What one phase hands the next within a step, (runs, vehicles) unless marked."""

    x_new: np.ndarray  # m, x(t+1)
    s: np.ndarray  # m, road position (x wrapped on a ring)
    ln: np.ndarray  # lane after the lane-change advance
    ldr: np.ndarray  # leader, -1 for none
    flw: np.ndarray  # follower
    gap: np.ndarray  # m
    gap_b: np.ndarray  # m, to the follower
    v_ldr: np.ndarray  # m/s, leader's speed (0 for none): for outside drivers only
    a_ldr: np.ndarray  # m/s^2, leader's last acceleration (0 for none): outside drivers only
    gap_ldr: np.ndarray  # m, the leader's own gap (inf for none): outside drivers only
    v_ldr2: np.ndarray  # m/s, the leader's leader's speed (0 for none): outside drivers only
    by_s: np.ndarray  # vehicles in road order
    e_veh: np.ndarray  # (runs, 2 vehicles): the (vehicle, lane) entries ...
    e_lane: np.ndarray
    e_x: np.ndarray
    order: np.ndarray  # ... and their (lane, x) order
    count: np.ndarray  # (runs,) entries
    coop: np.ndarray  # R_cooperation draw (eq. 13)
    a_c: np.ndarray  # A_causal
    imitates: np.ndarray
    best_j: np.ndarray  # the imitated vehicle
    target_speed: np.ndarray  # m/s, the decision
    kind: np.ndarray  # DecisionKind
    p_imit: np.ndarray  # P_imitation as recorded
    own_lc: np.ndarray  # the driver decides its lane-change starts (lc_request) ...
    lc_request: np.ndarray  # ... and asks for one now (else the gap-acceptance rule)
    a_idm: np.ndarray  # m/s^2, every vehicle's IDM acceleration (runs with an IDM vehicle)
    v_new: np.ndarray  # m/s, v(t+1)
    in_pairs: np.ndarray  # colliding pairs a vehicle is in
    rw: np.ndarray  # the step reward
    v_lead: np.ndarray  # m/s, the leader's v(t+1) (0 for none) ...
    v_mean: np.ndarray  # ... the run's v_avg (eq. 12) and ...
    samples: np.ndarray  # ... its causal sample count after the step, beside each vehicle
    infl: np.ndarray  # C_i
    total: np.ndarray  # (runs,) R_total (eq. 4)
    n_pairs: np.ndarray  # (runs,)
    fresh: np.ndarray  # (runs,) new contact events
    cap: np.ndarray  # (vehicles,) scratch of one run
    lap: np.ndarray  # (vehicles,)
    slowed: np.ndarray  # (vehicles,)
    starts: np.ndarray  # (lanes + 1,)
    score: np.ndarray  # (trials,)
    stack: np.ndarray  # numpy's pairwise summation (kernels.pairwise_scratch)
    values: np.ndarray
    replay: Replay  # the recorded scene the batch follows (off: no_replay())


class Script(NamedTuple):
    """The `scripted` driver's profile (config.Scripted; policies/scripted.py), as the compiled
    decision reads it: the constants of `scripted.target_speed`, and the oscillation's target of
    every step (time-only, made by numpy's sin: `scripted.oscillation`)."""

    profile: int  # index in scripted.PROFILES
    speed: float  # m/s
    start: float  # s
    low_speed: float  # m/s, brake
    deceleration: float  # m/s^2, brake
    resume_at: float  # s, brake: scripted.resume_at
    resume: float  # m/s^2, brake
    relative_speed: float  # m/s, cut_in
    time_gap: float  # s, cut_in
    approach: float  # s, cut_in
    reach2: float  # m/s^2, cut_in: 2 scripted.reach
    reference: int  # cut_in: the reference AV's vehicle index
    wave: np.ndarray  # (steps,) m/s, oscillate: the target at step s (t = s dt)


def script(config: Config, steps: int) -> Script:
    """The scripted driver's constants, its oscillation made for steps 0 .. steps - 1."""
    s, f = config.scripted, float
    profile = scripted.PROFILES.index(s.profile)
    wave = (scripted.oscillation(s, np.arange(steps, dtype=np.float64) * config.dynamics.dt)
            if s.profile == "oscillate" else np.zeros(1))
    return Script(profile=profile, speed=f(s.speed), start=f(s.start), low_speed=f(s.low_speed),
                  deceleration=f(s.deceleration), resume_at=f(scripted.resume_at(s)),
                  resume=f(s.resume), relative_speed=f(s.relative_speed),
                  time_gap=f(s.time_gap), approach=f(s.approach),
                  reach2=f(2.0 * scripted.reach(config)), reference=int(s.reference) - 1,
                  wave=np.ascontiguousarray(wave, dtype=np.float64))


class Games(NamedTuple):
    """What the game drivers' per-run deciders (policies/nash.py, stackelberg.py) need, and the
    prediction of CEGT's and EGT's trial scoring (policies/predict.py, docs/model.md E1), and
    the scripted driver's profile (`Script`).

    As `Nash.decide` and `Stackelberg.decide` do on the numpy step, a batch with a vehicle of a
    game driver has that game decided for every run, all vehicles playing (`everyone`), and each
    vehicle of the driver takes its own result; the per-run diagnostics are recorded for every
    run, as theirs are.
    """

    nash: bool  # a vehicle of the batch is Nash's
    stackelberg: bool
    nash_k: tuple  # nash.NashConstants
    nash_work: tuple  # nash.scratch(n, K)
    stackelberg_k: tuple  # stackelberg.StackelbergConstants
    stackelberg_work: tuple  # stackelberg.scratch(n, K, L)
    style: np.ndarray  # (runs,) the run's style error (state.run_style)
    everyone: np.ndarray  # bool (vehicles,), all True
    target: np.ndarray  # (vehicles,) one run's game decision ...
    kind: np.ndarray  # ... and its kinds
    predicts: bool  # CEGT and EGT score trials under a prediction of the leader (not the paper's)
    prediction: tuple  # predict.PredictionConstants
    means: np.ndarray  # (H,) the leader's predicted mean speeds (predict._leader_means)
    scripted: bool  # a vehicle of the batch is scripted's
    script: Script  # its profile (`Script`)
    sole: int  # the Drive code of every vehicle of the batch, -1 for several drivers


def games(config: Config, codes: np.ndarray, seed: int, runs: np.ndarray) -> Games:
    """The game deciders' constants and scratch for a batch of driver codes (`Games`)."""
    n = codes.shape[1]
    nk, sk = nash.constants(config), stackelberg.constants(config)
    with_nash, with_stackelberg = bool((codes == _NASH).any()), bool((codes == _STACKELBERG).any())
    return Games(
        nash=with_nash, stackelberg=with_stackelberg, nash_k=nk,
        nash_work=nash.scratch(n if with_nash else 1, nk.offsets.size), stackelberg_k=sk,
        stackelberg_work=stackelberg.scratch(n if with_stackelberg else 1, sk.offsets.size,
                                             sk.shifts.size),
        style=np.ascontiguousarray(run_style(config, seed, runs), dtype=np.float64),
        everyone=np.ones(n, dtype=np.bool_), target=np.empty(n),
        kind=np.empty(n, dtype=np.int64), predicts=not predict.is_default(config),
        prediction=predict.prediction_constants(config),
        means=np.empty(int(config.prediction.steps)), scripted=bool((codes == _SCRIPTED).any()),
        script=script(config, config.n_steps + 2),
        sole=int(codes.flat[0]) if codes.size and bool((codes == codes.flat[0]).all()) else -1)


def _play_py(w, k, g, b, game, diag):
    """Run b's decision by the game driver `game` (Drive.NASH or STACKELBERG), every vehicle a
    player, into g.target and g.kind; its per-run diagnostics into diag."""
    x, v, ln, tgt = k.x_new[b], w.v[b], k.ln[b], w.target[b]
    ldr, flw, gap, gap_b, coop = k.ldr[b], k.flw[b], k.gap[b], k.gap_b[b], k.coop[b]
    if game == _NASH:
        nash.decide_run(v, x, ln, tgt, ldr, flw, gap, gap_b, coop, g.style[b], g.everyone,
                        g.nash_k, g.nash_work, g.target, g.kind, diag)
    else:
        stackelberg.decide_run(v, x, ln, tgt, ldr, flw, gap, gap_b, coop, g.style[b],
                               g.everyone, g.stackelberg_k, g.stackelberg_work, g.target, g.kind,
                               diag)


_play = _jit(_play_py, _nrt=False)


def _predict_leader_py(w, k, g, b, i, idm_c):
    """g.means = the predicted mean speeds of vehicle i's leader (predict._leader_means), from
    what simulate.observe gives the numpy scoring: the leader's speed and last acceleration (0
    without a leader), its own gap (inf without) and its leader's speed (0 without)."""
    j = k.ldr[b, i]
    v_l = w.v[b, j] if j >= 0 else 0.0
    a_l = w.a[b, j] if j >= 0 else 0.0
    s = k.gap[b, j] if j >= 0 else np.inf
    jj = k.ldr[b, j] if j >= 0 else -1
    w_l = w.v[b, jj] if jj >= 0 else 0.0
    predict._leader_means(v_l, a_l, s, w_l, g.prediction, idm_c, g.means)


_predict_leader = _jit(_predict_leader_py, _nrt=False)


def _take_game_py(k, g, codes, b, game):
    """The vehicles of run b driven by `game` take its decision (no A_causal, no P_imitation,
    the gap-acceptance rule for their lane changes, as on the numpy step)."""
    for i in range(codes.shape[1]):
        if codes[b, i] == game:
            k.target_speed[b, i], k.kind[b, i] = g.target[i], g.kind[i]
            k.p_imit[b, i] = np.nan
            k.own_lc[b, i] = False


_take_game = _jit(_take_game_py, _nrt=False)


def work(b: int, n: int, n_lanes: int, n_trials: int, replay: Replay | None = None) -> Work:
    """The working arrays of a batch of b runs of n vehicles in n_lanes lanes (a recorded scene's
    parking lanes too), made once per batch."""
    f, i = (lambda *s: np.empty(s)), (lambda *s: np.empty(s, dtype=np.int64))
    flag = lambda *s: np.zeros(s, dtype=np.bool_)  # noqa: E731
    stack, values = kernels.pairwise_scratch()
    return Work(
        x_new=f(b, n), s=f(b, n), ln=i(b, n), ldr=i(b, n), flw=i(b, n), gap=f(b, n),
        gap_b=f(b, n), v_ldr=f(b, n), a_ldr=f(b, n), gap_ldr=f(b, n), v_ldr2=f(b, n),
        by_s=np.tile(np.arange(n, dtype=np.int64), (b, 1)),  # a permutation: phase 2 starts there
        e_veh=i(b, 2 * n), e_lane=i(b, 2 * n), e_x=f(b, 2 * n), order=i(b, 2 * n), count=i(b),
        coop=f(b, n), a_c=np.zeros((b, n)),
        imitates=flag(b, n), best_j=i(b, n), target_speed=f(b, n), kind=i(b, n),
        p_imit=f(b, n), own_lc=flag(b, n), lc_request=flag(b, n), a_idm=f(b, n), v_new=f(b, n),
        in_pairs=i(b, n), rw=f(b, n), v_lead=f(b, n), v_mean=f(b, n),
        samples=f(b, n), infl=f(b, n), total=f(b), n_pairs=i(b), fresh=i(b), cap=f(n),
        lap=np.zeros(n), slowed=f(n), starts=i(n_lanes + 1), score=f(n_trials), stack=stack,
        values=values, replay=no_replay() if replay is None else replay)


# ---------------------------------------------------------------- one-value helpers


def _wrap_py(x, period):
    """road.wrap of one value: x mod period in [0, period)."""
    s = x % period
    return 0.0 if s >= period else s


_wrap = _jit(_wrap_py, inline="always")

# The per-run helpers of the step, compiled without numba's runtime (jit.jit says why).
_insertion, _entries, _link = kernels._insertion_order, kernels._entries, kernels._link
_vicinity, _best_trial, _pairwise_sum = kernels._vicinity, kernels._best_trial, kernels._pairwise_sum
_leaf_sum, _vicinity_apart, _best_trial_apart = (kernels._leaf_sum, kernels._vicinity_apart,
                                                 kernels._best_trial_apart)


# ---------------------------------------------------------------- a recorded scene (Replay)


def _replay_advance_py(w, k, b):
    """Run b's x(t+1) and lanes of phase 1 as realtraffic.replay.Replayer.advance sets them, on
    x(t+1) of eq. 1 and before the pass-through net: replayed vehicles at their recording, driven
    ones by eq. 1 (leaving once past the road's end), absent ones parked; a vehicle leaving moves
    one more step, in its parking lane."""
    R = k.replay
    nxt = min(R.clock[b] + 1, R.last)
    for i in range(w.x.shape[1]):
        was, rep = R.now[b, i], R.replayed[i]
        if not rep and was and k.x_new[b, i] > R.road_end:
            R.left[b, i] = True
        now = R.present[nxt, i] if rep else ((was or R.first[i] == nxt) and not R.left[b, i])
        entering, leaving, absent = now and not was, was and not now, not now and not was
        placed = (now and was and rep) or entering
        lane = R.lane[nxt, i] if placed else w.lane[b, i]
        if now and was and rep and lane != w.lane[b, i]:
            w.lane_changes[b, i] += 1
        if placed:
            k.x_new[b, i] = R.s[nxt, i]
        elif absent:
            k.x_new[b, i] = R.park[i]
        if leaving or absent:
            lane = R.park_lane[i]
        w.lane[b, i] = lane
        if placed or leaving or absent:
            w.target[b, i] = lane
            w.elapsed[b, i] = np.nan
        R.now[b, i], R.entering[b, i] = now, entering
        R.v_before[b, i], R.changes[b, i] = w.v[b, i], w.lane_changes[b, i]
        R.seen[nxt, b, i] = now


_replay_advance = _jit(_replay_advance_py, _nrt=False)


def _replay_decide_py(w, k, b, i):
    """Phase 3 for replayed vehicle i of run b (realtraffic.replay.ReplayDriver): the recorded
    speed of the next step (its current speed where none is recorded), an EXTERNAL decision,
    its lane changes by the gap-acceptance rule (which `_replay_correct` cancels)."""
    R = k.replay
    target = R.v[min(R.clock[b] + 1, R.last), i]
    k.target_speed[b, i] = w.v[b, i] if np.isnan(target) else target
    k.kind[b, i] = EXTERNAL
    k.p_imit[b, i] = np.nan
    k.own_lc[b, i] = False


_replay_decide = _jit(_replay_decide_py, _nrt=False)


def _replay_correct_py(P, w, k, f, fi):
    """After phase 7, the state and its record as realtraffic.replay.Replayer.correct sets them:
    replayed vehicles at their recorded x, speed and lane (a lane change started for them
    cancelled), entering ones at their recorded speed, absent ones parked at the present
    vehicles' mean speed; TTC (eq. 30) again at the speeds set (the recorder's, simulate._snapshot,
    as phase 5 makes it)."""
    R = k.replay
    b_runs, n = w.x.shape
    for b in range(b_runs):
        nxt = min(R.clock[b] + 1, R.last)
        for i in range(n):
            now, entering = R.now[b, i], R.entering[b, i]
            rep = now and R.replayed[i]
            if rep:
                w.x[b, i] = R.s[nxt, i]
            v = R.v0[nxt, i] if (rep or entering) else w.v[b, i]
            v = v if now else R.parked_v[nxt]
            a = (v - R.v_before[b, i]) / P.dt if rep else w.a[b, i]
            a = 0.0 if (entering or not now) else a
            lane = w.lane[b, i] if now else R.park_lane[i]
            lane = R.lane[nxt, i] if rep else lane
            fixed = rep or not now
            if fixed:
                w.target[b, i] = lane
                w.elapsed[b, i] = np.nan
                w.lane_changes[b, i] = R.changes[b, i]
                # a driven vehicle yet to enter waits wanting its lane from entry on
                waiting = not now and not R.left[b, i] and R.entry[i] >= 0
                w.desired[b, i] = R.entry[i] if waiting else lane
            w.v[b, i], w.a[b, i], w.lane[b, i] = v, a, lane
            f[F_X, b, i], f[F_V, b, i], f[F_A, b, i] = w.x[b, i], v, a
            fi[I_LANE, b, i], fi[I_TARGET, b, i] = lane, w.target[b, i]
            fi[I_CHANGING, b, i] = w.target[b, i] != lane
            fi[I_LANE_CHANGES, b, i] = w.lane_changes[b, i]
        for i in range(n):
            vn, j = w.v[b, i], k.ldr[b, i]
            vl = w.v[b, j] if j >= 0 else 0.0
            gap = k.gap[b, i]
            f[F_TTC, b, i] = ttc_at(gap if np.isfinite(gap) else np.nan, vn, vl)
            f[F_TTC_SIGNED, b, i] = ttc_signed_at(gap, vn, vl)


_replay_correct = _jit(_replay_correct_py, _nrt=False)


# ---------------------------------------------------------------- the phases, in order
# Phases without numba's runtime take row views (x[b]) for free; the one that gathers contact
# keys in a typed list needs it, and indexes rows instead.


def _positions_py(x, v, dt, out):
    """out = x(t+1) of eq. 1 for the flat arrays x and v (one loop the compiler vectorises)."""
    for m in range(x.size):
        out[m] = position_at(x[m], v[m], dt)


_positions = _jit(_positions_py, _nrt=False)


def _pass_through_net_py(P, w, k, b):
    """dynamics.prevent_pass_through of run b on k.x_new: each vehicle capped min_spacing behind
    its leader's x(t+1) (laps on a ring kept), repeated until no cap bites (at most N rounds).

    Its first round is a check that changes nothing where no vehicle comes within min_spacing
    of its leader, the usual case: on an open road that check is one loop without the caps."""
    n, period = w.x.shape[1], P.period
    x, leader, x_new, cap, lap = w.x[b], w.leader[b], k.x_new[b], k.cap, k.lap
    if not P.periodic:
        over = False
        for i in range(n):
            j = leader[i]
            over = over or (j >= 0 and x_new[i] > x_new[j] - P.min_spacing)
        if not over:
            return
    has_leader = False
    for i in range(n):
        has_leader = has_leader or leader[i] >= 0
    if not has_leader:
        return
    if P.periodic:
        for i in range(n):
            j = leader[i]
            if j >= 0:
                d = _wrap(x[j], period) - _wrap(x[i], period)
                lap[i] = x[j] - x[i] - (d + period if d < 0 else d)
            else:
                lap[i] = 0.0
    for _ in range(n):
        for i in range(n):
            cap[i] = x_new[max(leader[i], 0)] - P.min_spacing
            if P.periodic:
                cap[i] = cap[i] - lap[i]
        over = False
        for i in range(n):
            if leader[i] >= 0 and x_new[i] > cap[i]:
                x_new[i] = cap[i]
                over = True
        if not over:
            break


_pass_through_net = _jit(_pass_through_net_py, _nrt=False)


def _lane_changes_py(P, w, k, path, f):
    """Lane changes advanced (simulate.advance_lane_changes) into k.ln and w.elapsed, the road
    positions k.s, and the lateral motion (eq. 28, simulate.lateral) into f[F_Y], f[F_VY],
    f[F_AY]: one flat loop over the batch each. Where no vehicle of the batch is mid-change
    (every elapsed NaN), path_at gives 0 for all: it is called with that NaN, a constant."""
    pos_c, vel_c, acc_c = path
    target, lane, elapsed = w.target.reshape(-1), w.lane.reshape(-1), w.elapsed.reshape(-1)
    x_new, ln_out, s_out = k.x_new.reshape(-1), k.ln.reshape(-1), k.s.reshape(-1)
    y, vy, ay = f[F_Y].reshape(-1), f[F_VY].reshape(-1), f[F_AY].reshape(-1)
    period, width = P.period, P.lane_width
    moving = False
    for m in range(x_new.size):
        changing = target[m] != lane[m]
        el = elapsed[m] + P.dt
        done = changing and el >= P.done_at
        ln_out[m] = target[m] if done else lane[m]
        elapsed[m] = np.nan if (done or not changing) else el
        moving = moving or (changing and not done)
    for m in range(x_new.size):
        s_out[m] = _wrap(x_new[m], period) if P.periodic else x_new[m]
    if not moving:
        for m in range(x_new.size):
            y[m] = ln_out[m] * width + path_at(pos_c, np.nan, P.duration, 0.0)
            vy[m] = path_at(vel_c, np.nan, P.duration, 0.0)
            ay[m] = path_at(acc_c, np.nan, P.duration, 0.0)
        return
    for m in range(x_new.size):
        move = (target[m] - ln_out[m]) * width
        y[m] = ln_out[m] * width + path_at(pos_c, elapsed[m], P.duration, move)
        vy[m] = path_at(vel_c, elapsed[m], P.duration, move)
        ay[m] = path_at(acc_c, elapsed[m], P.duration, move)


_lane_changes = _jit(_lane_changes_py, _nrt=False)


def _move_py(P, w, k, path, f):
    """1. Kinematics (eq. 1; with P.given, x(t+1) already in k.x_new from an outside integrator)
    with the pass-through net (dynamics.prevent_pass_through), lane changes advanced
    (simulate.advance_lane_changes) and the lateral motion (eq. 28, simulate.lateral) into
    f[F_Y], f[F_VY], f[F_AY]."""
    if not P.given:
        _positions(w.x.reshape(-1), w.v.reshape(-1), P.dt, k.x_new.reshape(-1))
    for b in range(w.x.shape[0]):
        if k.replay.on:  # a recorded scene: its x(t+1) and lanes
            _replay_advance(w, k, b)
        _pass_through_net(P, w, k, b)
    _lane_changes(P, w, k, path, f)


_move = _jit(_move_py, _nrt=False)


def _neighbours_py(P, w, k):
    """2. Neighbours by one stable sort of road positions per run (road.neighbours): none where
    last step's order still holds (kernels._in_order), a large run's resumed from it
    (kernels._resort), and a run in one lane with nobody changing linked as one chain
    (kernels._chain), the results of _entries and _link."""
    b_runs, n = w.x.shape
    for b in range(b_runs):
        s, by_s = k.s[b], k.by_s[b]
        if kernels._in_order(s, by_s):
            pass  # last step's order still holds (the usual case)
        elif n <= kernels.SMALL_SORT:
            _insertion(s, by_s)
        elif not kernels._resort(s, by_s, 8 * n):  # a few vehicles passed others, or afresh
            kernels._order_by_x(s, by_s)
        if kernels._one_lane(k.ln[b], w.target[b]):
            k.count[b] = kernels._chain(by_s, s, k.ln[b], P.length, P.periodic, P.period,
                                        k.e_veh[b], k.e_lane[b], k.e_x[b], k.order[b],
                                        k.ldr[b], k.flw[b], k.gap[b], k.gap_b[b])
            continue
        k.count[b] = _entries(by_s, s, k.ln[b], w.target[b], k.starts, k.e_veh[b], k.e_lane[b],
                              k.e_x[b], k.order[b])
        _link(k.order[b], k.count[b], k.e_veh[b], k.e_lane[b], k.e_x[b], k.ln[b], P.length,
              P.periodic, P.period, k.ldr[b], k.flw[b], k.gap[b], k.gap_b[b])


_neighbours = _jit(_neighbours_py, _nrt=False)


def _cooperation_draws_py(P, w, k, head, runs, clock):
    """Every vehicle's R_cooperation draw (eq. 13-15), as `_decide` draws it: one run stream a
    run, then a branch-free loop over its vehicles (CEGT or EGT alone, `_evolutionary`)."""
    b_runs, n = w.x.shape
    for b in range(b_runs):
        stream = _run_stream(head, runs[b], clock[b] + 1)
        c_low, c_high = w.c_low[b], w.c_high[b]
        for i in range(n):
            k.coop[b, i] = cooperation_at(P.coop_scale, P.neg_lam, c_low, c_high,
                                          _uniform_of(stream, i, 0))


_cooperation_draws = _jit(_cooperation_draws_py, inline="always")


def _evolutionary_py(P, w, k, sole, head, runs, clock, causal_noise, threshold,
                     imitation_noise, offsets):
    """Phase 3's decisions when every vehicle of the batch is CEGT's (sole == _CEGT) or every one
    EGT's, scoring trials as the paper does: `_decide`'s operations for these drivers, without
    the per-vehicle dispatch, in branch-free loops over a run's vehicles (the imitators' targets
    made for every vehicle from a valid index and kept for the imitators)."""
    b_runs, n = w.x.shape
    nf = float(n)
    cegt = sole == _CEGT
    for b in range(b_runs):
        imitating = False
        if cegt:
            c_bar = w.c_bar[b]
            for i in range(n):
                a_c = adjustment_at(P.cm, causal_noise[b, i], c_bar)
                k.a_c[b, i] = a_c
                imitates = a_c > threshold[b, i]
                k.imitates[b, i] = imitates
                imitating = imitating | imitates
        else:
            stream = _run_stream(head, runs[b], clock[b] + 1)
            for i in range(n):
                k.a_c[b, i] = 0.0
                imitates = _uniform_of(stream, i, 0) < P.p_imitation
                k.imitates[b, i] = imitates
                imitating = imitating | imitates
        v, ldr, gap = w.v[b], k.ldr[b], k.gap[b]
        if imitating:
            _vicinity(k.s[b], k.by_s[b], w.reward[b], P.vicinity, P.period, k.imitates[b],
                      k.best_j[b])
        v_sum = _row_sum(v, 0, n, k.stack, k.values)
        for i in range(n):
            imitates = k.imitates[b, i]
            j = k.best_j[b, i] if imitates else i
            k.target_speed[b, i] = imitation_target_at(v[j], P.sigma, imitation_noise[b, i])
            k.kind[b, i] = IMITATION if imitates else MUTATION
            k.p_imit[b, i] = P.p_imitation  # CEGT's is made afterwards, from A_causal (eq. 17)
            k.own_lc[b, i] = False
        for i in range(n):
            if not k.imitates[b, i]:
                vl = v[ldr[i]] if ldr[i] >= 0 else 0.0
                k.target_speed[b, i] = _best_trial(
                    v[i], gap[i], vl, v_sum - v[i], k.coop[b, i] + k.a_c[b, i], offsets, nf,
                    P.horizon, P.safety_base, P.efficiency_base, P.penalty, P.d_safe, P.length,
                    P.v_min, P.v_max, k.score)


_evolutionary = _jit(_evolutionary_py, _nrt=False)


def _decide_py(P, w, k, codes, heads, runs, clock, causal_noise, threshold, imitation_noise,
               offsets, idm_c, mobil_c, g, nash_diag, stackelberg_diag):
    """3. Every vehicle's cooperation draw (eq. 13-15) and the decisions of the built-in drivers.

    CEGT (Algorithm 1): A_causal = cm N + C_bar(t - 1) (eq. 16), N from `causal_noise`, imitation
    where A_causal > threshold (causal.imitation_threshold); EGT: A_causal = 0 and imitation where
    R < P_imitation. Imitators take the best-rewarded vehicle in the vicinity plus
    `imitation_noise` (eq. 21), the others the best trial speed (eq. 23-25). IDM (constants
    idm_c, mobil_c): v + a dt (policies.idm._acceleration) and MOBIL's lane-change requests
    (policies.idm._mobil_terms). Nash and Stackelberg (`g`, Games): their per-run deciders, the
    diagnostics of run b into nash_diag[b], stackelberg_diag[b]. Scripted: its profile (`_script`,
    g.script). Vehicles of outside drivers are left to them. `clock` (runs,): each run's step
    before this one (Loop.clock).
    """
    b_runs, n = w.x.shape
    nf = float(n)
    if (g.sole == _CEGT or g.sole == _EGT) and not g.predicts:
        _cooperation_draws(P, w, k, heads[0], runs, clock)
        _evolutionary(P, w, k, g.sole, heads[1], runs, clock, causal_noise, threshold,
                      imitation_noise, offsets)
        return
    for b in range(b_runs):
        s_coop = _run_stream(heads[0], runs[b], clock[b] + 1)
        s_strategy = _run_stream(heads[1], runs[b], clock[b] + 1)
        any_imitating, any_idm = False, False
        for i in range(n):
            u = _uniform_of(s_coop, i, 0)
            k.coop[b, i] = cooperation_at(P.coop_scale, P.neg_lam, w.c_low[b], w.c_high[b], u)
            code = codes[b, i]
            imitates = False
            if code == _CEGT:
                a_c = adjustment_at(P.cm, causal_noise[b, i], w.c_bar[b])
                k.a_c[b, i] = a_c
                imitates = a_c > threshold[b, i]
            elif code == _EGT:
                k.a_c[b, i] = 0.0
                imitates = _uniform_of(s_strategy, i, 0) < P.p_imitation
            elif code == _IDM:
                k.a_c[b, i] = 0.0
                any_idm = True
            elif code == _NASH or code == _STACKELBERG or code == _SCRIPTED or code == _REPLAY:
                k.a_c[b, i] = 0.0
            k.imitates[b, i] = imitates
            any_imitating = any_imitating or imitates
        v, ldr, gap = w.v[b], k.ldr[b], k.gap[b]
        if any_imitating:
            _vicinity_apart(k.s[b], k.by_s[b], w.reward[b], P.vicinity, P.period, k.imitates[b],
                            k.best_j[b])
        v_sum = _pairwise_sum(v, 0, n, k.stack, k.values)
        if any_idm:
            for i in range(n):
                vl = v[ldr[i]] if ldr[i] >= 0 else 0.0
                k.a_idm[b, i] = _idm_acceleration(v[i], gap[i], vl, idm_c)
        if g.nash:
            _play(w, k, g, b, _NASH, nash_diag[b])
            _take_game(k, g, codes, b, _NASH)
        if g.stackelberg:
            _play(w, k, g, b, _STACKELBERG, stackelberg_diag[b])
            _take_game(k, g, codes, b, _STACKELBERG)
        for i in range(n):
            code = codes[b, i]
            if code == _OUTSIDE or code == _NASH or code == _STACKELBERG:
                continue
            if code == _REPLAY:
                _replay_decide(w, k, b, i)
                continue
            if code == _IDM:
                k.target_speed[b, i] = _idm_target(v[i], k.a_idm[b, i], P.dt)
                k.kind[b, i] = IDM
                k.p_imit[b, i] = np.nan
                request = False
                if w.desired[b, i] != k.ln[b, i] and w.target[b, i] == k.ln[b, i]:
                    request = _mobil_terms(i, k.s[b], v, k.ln[b], w.desired[b], ldr, k.flw[b],
                                           gap, k.a_idm[b], P.period, P.length, idm_c, mobil_c,
                                           k.e_veh[b], k.e_lane[b], k.e_x[b], k.order[b],
                                           k.count[b])[8]
                k.own_lc[b, i], k.lc_request[b, i] = True, request
                continue
            if code == _SCRIPTED:
                _script(P, w, k, g.script, clock, b, i)
                continue
            if k.imitates[b, i]:
                k.target_speed[b, i] = imitation_target_at(v[k.best_j[b, i]], P.sigma,
                                                           imitation_noise[b, i])
                k.kind[b, i] = IMITATION
            elif g.predicts:
                _predict_leader(w, k, g, b, i, idm_c)
                k.target_speed[b, i] = predict._best_trial_ahead(
                    v[i], gap[i], g.means, v_sum - v[i], k.coop[b, i] + k.a_c[b, i], offsets, nf,
                    g.prediction.horizon, g.prediction.steps, P.safety_base, P.efficiency_base,
                    P.penalty, P.d_safe, P.length, P.v_min, P.v_max, k.score)
                k.kind[b, i] = MUTATION
            else:
                vl = v[ldr[i]] if ldr[i] >= 0 else 0.0
                k.target_speed[b, i] = _best_trial_apart(
                    v[i], gap[i], vl, v_sum - v[i], k.coop[b, i] + k.a_c[b, i], offsets, nf,
                    P.horizon, P.safety_base, P.efficiency_base, P.penalty, P.d_safe, P.length,
                    P.v_min, P.v_max, k.score)
                k.kind[b, i] = MUTATION
            k.p_imit[b, i] = P.p_imitation  # CEGT's is made afterwards, from A_causal (eq. 17)
            k.own_lc[b, i] = False


_decide = _jit(_decide_py, _nrt=False)


def _script_py(P, w, k, sc, clock, b, i):
    """Vehicle i of run b driven by the scripted profile `sc` (Script): scripted.target_speed's
    operations on one vehicle at t = (clock + 1) dt (np.maximum and np.minimum as numpy takes
    them: the first operand where it is strictly beyond the second or NaN, else the second),
    and Scripted.decide's decision (EXTERNAL, no P_imitation, its own lane changes: a cut-in's
    from `start` on)."""
    step = clock[b] + 1
    t = float(step) * P.dt
    v = w.v[b, i]
    before = t < sc.start
    if sc.profile == _CONSTANT:
        target = sc.speed
    elif sc.profile == _BRAKE:
        if before:
            target = sc.speed
        elif t < sc.resume_at:
            braking = v - sc.deceleration * P.dt
            target = sc.low_speed if (sc.low_speed > braking or np.isnan(sc.low_speed)) \
                else braking
        else:
            resuming = v + sc.resume * P.dt
            target = sc.speed if (sc.speed < resuming or np.isnan(sc.speed)) else resuming
    elif sc.profile == _OSCILLATE:
        target = sc.wave[step]
    elif before:  # _CUT_IN, steering to its place at `start`
        x_ref, v_ref = k.x_new[b, sc.reference], w.v[b, sc.reference]
        speed = v_ref + sc.relative_speed
        left = sc.start - t
        x_goal = (x_ref + P.length + sc.time_gap * v_ref
                  - sc.relative_speed * (left if (left > 0.0 or np.isnan(left)) else 0.0))
        error = x_goal - k.x_new[b, i]
        size = abs(error)
        by_time, by_bound = size / sc.approach, np.sqrt(sc.reach2 * size)
        closing = by_time if (by_time < by_bound or np.isnan(by_time)) else by_bound
        sign = (1.0 if error > 0 else (-1.0 if error < 0 else (0.0 if error == 0 else np.nan)))
        steer = speed + sign * closing
        target = steer if (steer > 0.0 or np.isnan(steer)) else 0.0
    else:
        target = v
    k.target_speed[b, i] = target
    k.kind[b, i] = EXTERNAL
    k.p_imit[b, i] = np.nan
    k.own_lc[b, i] = True
    k.lc_request[b, i] = sc.profile == _CUT_IN and not before


_script = _jit(_script_py, _nrt=False)


def _observe_py(w, k):
    """What the observation of outside drivers adds about each vehicle's leader, as
    simulate.observe: its speed and last acceleration (0 for none), its own gap (inf for none)
    and its leader's speed (0 for none)."""
    b_runs, n = w.x.shape
    for b in range(b_runs):
        for i in range(n):
            j = k.ldr[b, i]
            k.v_ldr[b, i] = w.v[b, j] if j >= 0 else 0.0
            k.a_ldr[b, i] = w.a[b, j] if j >= 0 else 0.0
            k.gap_ldr[b, i] = k.gap[b, j] if j >= 0 else np.inf
            jj = k.ldr[b, j] if j >= 0 else -1
            k.v_ldr2[b, i] = w.v[b, jj] if jj >= 0 else 0.0


_observe = _jit(_observe_py, _nrt=False)


def _speeds_and_collisions_py(P, w, k, f, fi, keys):
    """4. Speeds toward the targets within the bounds (eq. 2); collisions (eq. 31-32) by the road
    order of the neighbours phase, and their handling (Algorithm 2: both slow down, the follower
    to the slower). Returns this step's contact keys, sorted (dynamics.new_events)."""
    b_runs, n = w.x.shape
    period, slowed, v_new = P.period, k.slowed, k.v_new
    # Appended to a list (rare), as an array grown in the loop would be reference-counted.
    found = numba.typed.List.empty_list(numba.types.int64)
    for b in range(b_runs):
        for i in range(n):
            v_new[b, i] = speed_at(w.v[b, i], k.target_speed[b, i], P.dt, P.a_min, P.a_max,
                                   P.v_min, P.v_max)
            slowed[i] = v_new[b, i]
            k.in_pairs[b, i] = 0
            fi[I_EVENTS, b, i] = 0
        n_pairs, fresh = 0, 0
        for step_k in range(1, n):  # pass k: each vehicle and the k-th next in x order
            close_any = False
            for p in range(n if P.periodic else n - step_k):
                q = p + step_k - n if p + step_k >= n else p + step_k
                fo, lead = k.by_s[b, p], k.by_s[b, q]
                dx = (k.s[b, lead] - k.s[b, fo] + (period if p + step_k >= n else 0.0)
                      if P.periodic else k.s[b, lead] - k.s[b, fo])
                if dx < P.d_safe:
                    close_any = True
                    if abs(f[F_Y, b, lead] - f[F_Y, b, fo]) < P.lateral_threshold:
                        # A colliding pair (eq. 32): both slow down, the follower to the slower.
                        vf, vl = v_new[b, fo], v_new[b, lead]
                        slow_f = slowdown_at(vf, vl, P.slowdown)
                        slowed[fo] = slowed[fo] if slowed[fo] < slow_f else slow_f
                        slow_l = slowdown_at(vl, vl, P.slowdown)
                        slowed[lead] = slowed[lead] if slowed[lead] < slow_l else slow_l
                        k.in_pairs[b, fo] += 1
                        k.in_pairs[b, lead] += 1
                        key = (b * n + min(fo, lead)) * n + max(fo, lead)
                        at = np.searchsorted(keys, key)
                        if not (at < keys.size and keys[at] == key):  # a new contact event
                            fresh += 1
                            fi[I_EVENTS, b, fo] += 1
                            fi[I_EVENTS, b, lead] += 1
                        found.append(key)
                        n_pairs += 1
            if not close_any:
                break
        for i in range(n):
            v_new[b, i] = slowed[i] if slowed[i] > P.v_min else P.v_min
        k.n_pairs[b], k.fresh[b] = n_pairs, fresh
    keys_now = np.empty(len(found), dtype=np.int64)
    for j in range(keys_now.size):
        keys_now[j] = found[j]
    keys_now.sort()
    return keys_now


_speeds_and_collisions = _jit(_speeds_and_collisions_py)


def _row_sum_py(a, lo, n, stack, values):
    """`_pairwise_sum` of a[lo:lo + n] with its one leaf inlined (at most 128 values: no call)."""
    return _leaf_sum(a, lo, n) if n <= 128 else _pairwise_sum(a, lo, n, stack, values)


_row_sum = _jit(_row_sum_py, _nrt=False, inline="always")


def _reward_inputs_py(w, k, clock):
    """What phase 5 needs of a vehicle's run or leader, laid out flat beside the vehicle (so the
    loops after it are elementwise): the leader's new speed (0 for none), the run's v_avg and
    the run's sample count after this step (as a float: the same value)."""
    b_runs, n = w.x.shape
    nf = float(n)
    v_new, ldr = k.v_new.reshape(-1), k.ldr.reshape(-1)
    v_lead, v_mean, samples = k.v_lead.reshape(-1), k.v_mean.reshape(-1), k.samples.reshape(-1)
    for b in range(b_runs):
        lo = b * n
        v_avg = _row_sum(v_new, lo, n, k.stack, k.values) / nf
        count_after = float(clock[b] + 1)
        for m in range(lo, lo + n):
            j = ldr[m]
            v_lead[m] = v_new[lo + j] if j >= 0 else 0.0
            v_mean[m] = v_avg
            samples[m] = count_after


_reward_inputs = _jit(_reward_inputs_py, _nrt=False)


def _reward_terms_py(P, k, f):
    """The realised step reward (eq. 10-15) of every vehicle of the batch, and its terms."""
    v_new, gap, v_lead, v_mean = (k.v_new.reshape(-1), k.gap.reshape(-1), k.v_lead.reshape(-1),
                                  k.v_mean.reshape(-1))
    in_pairs, coop, a_c, rw = (k.in_pairs.reshape(-1), k.coop.reshape(-1), k.a_c.reshape(-1),
                               k.rw.reshape(-1))
    out_s, out_e = f[F_SAFETY].reshape(-1), f[F_EFFICIENCY].reshape(-1)
    out_c = f[F_COLLISION].reshape(-1)
    for m in range(v_new.size):
        vn = v_new[m]
        safety = safety_at(predicted_gap_at(gap[m], v_lead[m], vn, P.horizon), P.safety_base)
        efficiency = efficiency_at(vn, v_mean[m], P.efficiency_base)
        collision = collision_at(P.penalty, in_pairs[m])
        rw[m] = step_reward_at(safety, efficiency, coop[m], a_c[m], collision)
        out_s[m], out_e[m], out_c[m] = safety, efficiency, collision
    _copy(coop, f[F_COOPERATION].reshape(-1))


_reward_terms = _jit(_reward_terms_py, _nrt=False)


def _ttc_fields_py(k, f):
    """TTC (eq. 30) of the recorded step at the speeds applied, signed and not, and the gap
    (NaN for none), of every vehicle of the batch."""
    v_new, gap, v_lead = k.v_new.reshape(-1), k.gap.reshape(-1), k.v_lead.reshape(-1)
    out_t, out_ts = f[F_TTC].reshape(-1), f[F_TTC_SIGNED].reshape(-1)
    out_g = f[F_GAP].reshape(-1)
    for m in range(v_new.size):
        g, vn, vl = gap[m], v_new[m], v_lead[m]
        g_known = g if np.isfinite(g) else np.nan
        out_t[m] = ttc_at(g_known, vn, vl)
        out_ts[m] = ttc_signed_at(g, vn, vl)
        out_g[m] = g_known


_ttc_fields = _jit(_ttc_fields_py, _nrt=False)


def _causal_update_py(P, w, k):
    """Welford's update of every vehicle's (position, reward) co-moments (causal.update; the
    first sample of a run is its shift) and its C_i (eq. 5-9)."""
    mom = w.moments
    mean_p, mean_r, m2_p, m2_r, c_pr = (mom[0].reshape(-1), mom[1].reshape(-1),
                                        mom[2].reshape(-1), mom[3].reshape(-1),
                                        mom[4].reshape(-1))
    shift_p, shift_r = mom[5].reshape(-1), mom[6].reshape(-1)
    x_new, rw, samples, infl = (k.x_new.reshape(-1), k.rw.reshape(-1), k.samples.reshape(-1),
                                k.infl.reshape(-1))
    for m in range(x_new.size):
        count, xn, r = samples[m], x_new[m], rw[m]
        first = count == 1.0
        sp = xn if first else shift_p[m]
        sr = r if first else shift_r[m]
        mp, mr, pp, rr, pr = welford_at(count, xn, r, sp, sr, mean_p[m], mean_r[m], m2_p[m],
                                        m2_r[m], c_pr[m])
        mean_p[m], mean_r[m], m2_p[m], m2_r[m], c_pr[m] = mp, mr, pp, rr, pr
        shift_p[m], shift_r[m] = sp, sr
        infl[m] = influence_at(count, mp, mr, sp, sr, pp, rr, pr, P.w_c, causal.REL_TOL)


_causal_update = _jit(_causal_update_py, _nrt=False)


def _run_sums_py(w, k):
    """Each run's sums over its vehicles of C_i (into C_bar, divided by `_run_rows`) and of the
    step reward (R_total, into Work.total)."""
    b_runs, n = w.x.shape
    infl, rw = k.infl.reshape(-1), k.rw.reshape(-1)
    for b in range(b_runs):
        w.c_bar[b] = _row_sum(infl, b * n, n, k.stack, k.values)
        k.total[b] = _row_sum(rw, b * n, n, k.stack, k.values)


_run_sums = _jit(_run_sums_py, _nrt=False)


def _run_rows_py(P, w, k, row, clock):
    """Each run's C_bar, E_causal (eq. 3-5), its C_low and C_high (eq. 14-15), and its row
    (ROW_FIELDS), from its sums (`_run_sums`): elementwise over the runs."""
    b_runs, n = w.x.shape
    nf = float(n)
    for b in range(b_runs):
        step = clock[b]
        c_bar_b = w.c_bar[b] / nf
        total = k.total[b]
        e_causal = effectiveness_at(total / nf, P.cm, c_bar_b, mean_total_at(w.total_sum[b], step))
        colliding = float(k.n_pairs[b])
        low, high = w.c_low[b], w.c_high[b]
        w.c_low[b] = colliding if step == 0 else (low if low < colliding else colliding)
        w.c_high[b] = colliding if step == 0 else (high if high > colliding else colliding)
        w.total_sum[b] = w.total_sum[b] + total
        w.c_bar[b] = c_bar_b
        row[R_C_BAR, b], row[R_E_CAUSAL, b] = c_bar_b, e_causal
        row[R_PAIRS, b], row[R_EVENTS, b] = k.n_pairs[b], k.fresh[b]


_run_rows = _jit(_run_rows_py, _nrt=False)


def _reward_and_causal_py(P, w, k, f, row, clock):
    """5. The realised step reward (eq. 10-15) at the applied speeds, TTC (eq. 30), and the causal
    module (eq. 3-9: Welford's co-moments, C_i, C_bar, E_causal); the per-run row (ROW_FIELDS).
    `clock` (runs,): each run's step before this one. Flat loops over the whole batch between
    the per-run sums, so that the divisions and square roots are vectorised."""
    _reward_inputs(w, k, clock)
    _reward_terms(P, k, f)
    _ttc_fields(k, f)
    _causal_update(P, w, k)
    _run_sums(w, k)
    _run_rows(P, w, k, row, clock)


_reward_and_causal = _jit(_reward_and_causal_py, _nrt=False)


def _wanting_py(desired, lane):
    """Whether a vehicle of the flat arrays wants another lane than its own (a lane change can
    start only for such a one: its draw is made only then)."""
    wants = False
    for m in range(lane.size):
        wants = wants or desired[m] != lane[m]
    return wants


_wanting = _jit(_wanting_py, _nrt=False, inline="always")


def _lane_change_starts_py(P, w, k, heads, runs, clock):
    """6. Lane-change starts: the driver's own where it decides them (MOBIL; an outside driver's
    `lane_change`), else the gap-acceptance rule (docs/model.md, step 8): with probability
    R_lane, if both new gaps are >= max(d_safe, time_gap * v)."""
    b_runs, n = w.x.shape
    period, length = P.period, P.length
    if not _wanting(w.desired.reshape(-1), k.ln.reshape(-1)):
        return  # nobody wants another lane (one lane, or all in their desired one)
    for b in range(b_runs):
        if not _wanting(w.desired[b], k.ln[b]):
            continue
        s_lane = _run_stream(heads[2], runs[b], clock[b] + 1)
        e_lane, e_x, order, count = k.e_lane[b], k.e_x[b], k.order[b], k.count[b]
        for i in range(n):
            ln = k.ln[b, i]
            wants = w.desired[b, i] != ln and w.target[b, i] == ln
            if k.own_lc[b, i]:
                start = wants and k.lc_request[b, i]
            elif wants and _uniform_of(s_lane, i, 0) < P.lc_probability:
                step_dir = 1 if w.desired[b, i] > ln else -1
                to = ln + step_dir
                start_at, stop = _segment(e_lane, e_x, order, count, to)
                si = k.s[b, i]  # the first entry of the lane at or ahead of s[i], the one behind
                ahead_at = _lower_bound(e_lane, e_x, order, start_at, stop, to, si)
                behind_at = ahead_at - 1
                if P.periodic and start_at < stop:
                    ahead_at = start_at if ahead_at == stop else ahead_at
                    behind_at = stop - 1 if behind_at < start_at else behind_at
                gap_ahead, gap_behind = np.inf, np.inf
                if ahead_at < stop:
                    d = e_x[order[ahead_at]] - si
                    gap_ahead = (d + period if (P.periodic and d < 0) else d) - length
                if behind_at >= start_at:
                    d = si - e_x[order[behind_at]]
                    gap_behind = (d + period if (P.periodic and d < 0) else d) - length
                need = P.lc_time_gap * k.v_new[b, i]
                need = P.d_safe if P.d_safe > need else need
                start = gap_ahead >= need and gap_behind >= need
            else:
                start = False
            if start:
                w.target[b, i] = ln + (1 if w.desired[b, i] > ln else -1)
                w.elapsed[b, i] = 0.0
                w.lane_changes[b, i] += 1


_lane_change_starts = _jit(_lane_change_starts_py, _nrt=False)


def _copy_py(source, out):
    """out[:] = source, for 1-d arrays of the same size (no temporary: no runtime needed)."""
    for m in range(source.size):
        out[m] = source[m]


_copy = _jit(_copy_py, _nrt=False)


def _add_py(source, out):
    """out += source, for 1-d arrays of the same size."""
    for m in range(source.size):
        out[m] += source[m]


_add = _jit(_add_py, _nrt=False)


def _record_motion_py(P, w, k, f):
    """x, v, a, the step reward and its running sum: recorded (f) and made the new state (w)."""
    x_new, v_new, rw = k.x_new.reshape(-1), k.v_new.reshape(-1), k.rw.reshape(-1)
    x, v, a, cum, reward = (w.x.reshape(-1), w.v.reshape(-1), w.a.reshape(-1),
                            w.cum_reward.reshape(-1), w.reward.reshape(-1))
    out_x, out_v, out_a, out_reward, out_cum = (f[F_X].reshape(-1), f[F_V].reshape(-1),
                                                f[F_A].reshape(-1), f[F_REWARD].reshape(-1),
                                                f[F_CUM_REWARD].reshape(-1))
    for m in range(x.size):
        x_m, v_m, r_m = x_new[m], v_new[m], rw[m]
        a_m = (v_m - v[m]) / P.dt
        cum_m = cum[m] + r_m
        out_x[m], out_v[m], out_a[m], out_reward[m], out_cum[m] = x_m, v_m, a_m, r_m, cum_m
        x[m], v[m], a[m], reward[m], cum[m] = x_m, v_m, a_m, r_m, cum_m


def _record_causal_py(k, f):
    """A_causal, C_i and P_imitation as recorded (CEGT's P_imitation follows: Loop._p_imitation)."""
    a_c, infl, p_imit = k.a_c.reshape(-1), k.infl.reshape(-1), k.p_imit.reshape(-1)
    out_a_c, out_infl, out_p = (f[F_A_CAUSAL].reshape(-1), f[F_INFLUENCE].reshape(-1),
                                f[F_P_IMITATION].reshape(-1))
    for m in range(a_c.size):
        out_a_c[m], out_infl[m], out_p[m] = a_c[m], infl[m], p_imit[m]


def _record_lanes_py(w, k, fi):
    """The integer fields (lanes, kind, flags, lane changes), and the new lanes and leaders."""
    ln, target, kind, in_pairs = (k.ln.reshape(-1), w.target.reshape(-1), k.kind.reshape(-1),
                                  k.in_pairs.reshape(-1))
    changes, lane, leader, ldr = (w.lane_changes.reshape(-1), w.lane.reshape(-1),
                                  w.leader.reshape(-1), k.ldr.reshape(-1))
    out_lane, out_target, out_kind, out_in, out_changing, out_changes = (
        fi[I_LANE].reshape(-1), fi[I_TARGET].reshape(-1), fi[I_KIND].reshape(-1),
        fi[I_IN_COLLISION].reshape(-1), fi[I_CHANGING].reshape(-1),
        fi[I_LANE_CHANGES].reshape(-1))
    for m in range(ln.size):
        ln_m, target_m = ln[m], target[m]
        out_lane[m], out_target[m], out_kind[m] = ln_m, target_m, kind[m]
        out_in[m], out_changing[m], out_changes[m] = in_pairs[m] > 0, target_m != ln_m, changes[m]
        lane[m], leader[m] = ln_m, ldr[m]


_record_motion = _jit(_record_motion_py, _nrt=False, inline="always")
_record_causal = _jit(_record_causal_py, _nrt=False, inline="always")
_record_lanes = _jit(_record_lanes_py, _nrt=False, inline="always")


def _record_py(P, w, k, f, fi):
    """7. The new state, and what is recorded of it (FLOAT_FIELDS, INT_FIELDS): three flat loops
    over the batch, each writing a few fields (few enough memory streams a loop that it runs at
    the speed of the stores, and every loop vectorises)."""
    _record_motion(P, w, k, f)
    _record_causal(k, f)
    _record_lanes(w, k, fi)


_record = _jit(_record_py, _nrt=False)


# ---------------------------------------------------------------- a block of steps, a half step


def _until_decision_py(P, w, k, codes, heads, runs, clock, causal_noise, threshold,
                       imitation_noise, offsets, path, idm_c, mobil_c, f, g, nash_diag,
                       stackelberg_diag):
    """The first half of a step: phases 1-3 (with outside drivers, then their observation)."""
    _move(P, w, k, path, f)
    _neighbours(P, w, k)
    _decide(P, w, k, codes, heads, runs, clock, causal_noise, threshold, imitation_noise, offsets,
            idm_c, mobil_c, g, nash_diag, stackelberg_diag)


_until_decision = _jit(_until_decision_py, _nrt=False)


def _after_decision_py(P, w, k, heads, runs, clock, keys, f, fi, row, at, ttc_threshold, v_sum,
                       min_ttc, min_gap, below, any_below, imitation, evolutionary,
                       events_vehicle):
    """The second half: phases 4-7 with every decision in place; the new contact keys (`clock`
    is advanced by the caller)."""
    keys = _speeds_and_collisions(P, w, k, f, fi, keys)
    _reward_and_causal(P, w, k, f, row, clock)
    _lane_change_starts(P, w, k, heads, runs, clock)
    _record(P, w, k, f, fi)
    if k.replay.on:  # a recorded scene: its corrections (Replayer.correct) before the totals
        _replay_correct(P, w, k, f, fi)
    _accumulate(f[at[0]], f[at[1]], f[at[2]], fi[at[3]], fi[at[4]], ttc_threshold, v_sum,
                min_ttc, min_gap, below, any_below, imitation, evolutionary, events_vehicle)
    return keys


_after_decision = _jit(_after_decision_py)


def _steps_py(P, w, k, codes, heads, runs, clock, keys, causal_noise, threshold,
              imitation_noise, offsets, path, idm_c, mobil_c, out_f, out_i, out_r, slots, at,
              ttc_threshold, v_sum, min_ttc, min_gap, below, any_below, imitation, evolutionary,
              events_vehicle, causal_sum, g, nash_diag, stackelberg_diag):
    """Steps clock + 1 .. clock + len(slots) of a batch without outside drivers (`clock`, each
    run's step, advanced in place): each written to out_f[slots[j]], out_i[slots[j]] and
    out_r[j] (the game drivers' diagnostics to nash_diag[j], stackelberg_diag[j]), and added to
    the summaries' totals (metrics.Totals, A_causal to `causal_sum` as Totals.add_causal adds
    it); returns the contact keys. `at` holds the positions
    of v, ttc, gap (floats) and kind, events (ints) in the fields."""
    for j in range(slots.size):
        f, fi = out_f[slots[j]], out_i[slots[j]]
        _until_decision(P, w, k, codes, heads, runs, clock, causal_noise[j], threshold[j],
                        imitation_noise[j], offsets, path, idm_c, mobil_c, f, g, nash_diag[j],
                        stackelberg_diag[j])
        keys = _after_decision(P, w, k, heads, runs, clock, keys, f, fi, out_r[j], at,
                               ttc_threshold, v_sum, min_ttc, min_gap, below, any_below,
                               imitation, evolutionary, events_vehicle)
        _add(k.a_c.reshape(-1), causal_sum.reshape(-1))
        for b in range(clock.size):
            clock[b] += 1
    return keys


_steps = _jit(_steps_py)


# ---------------------------------------------------------------- the batch


def _put(target: np.ndarray, value, mask: np.ndarray | None) -> None:
    """target = value, where mask (None: everywhere)."""
    np.copyto(target, value, where=True if mask is None else mask)


class Loop:
    """The state of a batch as flat arrays, advanced by the compiled phases.

    `codes` (runs, vehicles) says who drives each vehicle (Drive); `outside` lists the drivers
    decided in Python, (name, policy, mask or None for every vehicle), in the order of the
    policy's drivers. `clock` (runs,) is each run's step: all equal, or, when `state.step` is a
    (runs,) array (the RL environments, whose rows restart one at a time: `restart`), a clock
    per run, whose draws are those each run gets alone at its step (random.uniform_rows); then
    `step_index` counts the steps the loop advanced. `replay` (a Replay) is the recorded scene
    the batch follows (its clock is the Loop's).
    """

    def __init__(self, config: Config, policy, seed: int, runs: np.ndarray, state,
                 move: Move | None = None, replay: Replay | None = None):
        self.config, self.seed, self.runs, self.move = config, seed, runs, move
        b, n = state.shape
        self.codes, self.outside = self._plan(policy, (b, n))
        is_cegt = self.codes == _CEGT
        self.cegt = bool(is_cegt.any())  # A_causal and the imitation thresholds are drawn
        self.cegt_mask = None if bool(is_cegt.all()) else is_cegt  # None: every vehicle
        self.idm_constants = idm_constants(config.idm), mobil_constants(config.mobil)
        self.params = params(config) if move is None else params(config)._replace(given=1)
        self.heads = np.array([kernels.stream_head(seed, p) for p in
                               (Purpose.COOPERATION, Purpose.STRATEGY, Purpose.LANE_CHANGE)])
        ev = config.evolution
        self.offsets = np.ascontiguousarray(trial_offsets(ev.trial_range, ev.trial_step))
        self.path = tuple(np.ascontiguousarray(c) for c in
                          lanechange._unit_path(float(config.lane_change.duration)))
        copy = lambda a, dtype: np.array(a, dtype=dtype, order="C")  # noqa: E731 (flat loops)
        self.world = World(
            x=copy(state.x, dtype=float), v=copy(state.v, dtype=float),
            a=copy(state.a, dtype=float), lane=copy(state.lane, dtype=np.int64), target=copy(state.target_lane, dtype=np.int64),
            desired=copy(state.desired_lane, dtype=np.int64),
            elapsed=copy(state.lc_elapsed, dtype=float),
            lane_changes=copy(state.lane_changes, dtype=np.int64),
            reward=copy(state.reward, dtype=float), cum_reward=copy(state.cum_reward, dtype=float),
            leader=copy(state.leader, dtype=np.int64), moments=np.zeros((7, b, n)),
            c_bar=copy(state.c_bar, dtype=float), c_low=copy(state.c_low, dtype=float),
            c_high=copy(state.c_high, dtype=float),
            total_sum=copy(state.total_reward_sum, dtype=float))
        self.games = games(config, self.codes, seed, runs)
        self.keys = np.zeros(0, dtype=np.int64)
        self.per_run = np.ndim(state.step) > 0
        self.clock = np.array(np.broadcast_to(state.step, (b,)), dtype=np.int64)
        self.step_index = 0 if self.per_run else int(state.step)
        if replay is None:
            self.work = work(b, n, int(config.road.n_lanes), self.offsets.size)
        else:  # a recorded scene, its parking lanes beyond the road's
            self.work = work(b, n, int(config.road.n_lanes) + n, self.offsets.size,
                             replay._replace(clock=self.clock))
        self.row_heads = tuple(kernels.stream_head(seed, p) for p in (
            Purpose.IMITATION_NOISE, Purpose.CAUSAL_NOISE, Purpose.STRATEGY))
        self.draws = self.rows = None  # buffers taken at the first block (`release`)
        if self.outside:
            self.style = run_style(config, seed, runs)
            self.seen = self._seen()

    def _seen(self) -> dict[str, np.ndarray]:
        """The working arrays the outside drivers' Observation copies (`_step_outside`)."""
        w, k = self.world, self.work
        return dict(
            x=k.x_new, v=w.v, lane=k.ln, target_lane=w.target, desired_lane=w.desired,
            leader=k.ldr, follower=k.flw, gap=k.gap, gap_behind=k.gap_b, v_leader=k.v_ldr,
            previous_reward=w.reward, c_bar=w.c_bar, cooperation=k.coop, a_leader=k.a_ldr,
            gap_of_leader=k.gap_ldr, v_leader_of_leader=k.v_ldr2)

    @staticmethod
    def _plan(policy, shape):
        """(codes, outside drivers) of a pure policy or a bound Mixed."""
        if not isinstance(policy, Mixed):
            drive = drive_of(policy)
            outside = [(policy.name, policy, None)] if drive == Drive.OUTSIDE else []
            return np.full(shape, int(drive), dtype=np.int64), outside
        if policy.masks is None:
            raise RuntimeError("fused.Loop: bind the Mixed to the batch first (for_batch)")
        codes, outside = np.empty(shape, dtype=np.int64), []
        for name, p, mask in zip(policy.drivers, policy.policies, policy.masks, strict=True):
            drive = drive_of(p)
            codes[mask] = int(drive)
            if drive == Drive.OUTSIDE:
                outside.append((name, p, mask))
        return codes, outside

    def _draws(self, count: int):
        """(causal noise, imitation thresholds, imitation noise) of the next `count` steps."""
        c, (b, n) = self.config, self.world.x.shape
        steps = np.arange(self.step_index + 1, self.step_index + count + 1)
        if self.per_run:  # one step (outside drivers), each run at its own clock
            if self.draws is None:
                self.draws = POOL.take((3 if self.cegt else 1, 1, b, n))
            at, heads, d = self.clock + 1, self.row_heads, self.draws
            _normal_rows(heads[0], self.runs, at, n, d[0, 0])  # random.normal_rows
            if not self.cegt:
                return steps, np.zeros((1, 1, 1)), np.zeros((1, 1, 1)), d[0]
            _normal_rows(heads[1], self.runs, at, n, d[1, 0])
            _uniform_rows(heads[2], self.runs, at, n, 0, d[2, 0])
            threshold = kernels.imitation_threshold(d[2], c.causal.alpha, c.causal.beta)
            return steps, d[1], threshold, d[0]
        if self.draws is None:  # the draws of a block, made in place (fresh memory costs faults)
            self.draws = POOL.take((3 if self.cegt else 1, BLOCK, b, n))
        imitation_noise = kernels.normal_grid(self.seed, int(Purpose.IMITATION_NOISE), self.runs,
                                              steps, n, out=self.draws[0, :count])
        if self.cegt:
            causal_noise = kernels.normal_grid(self.seed, int(Purpose.CAUSAL_NOISE), self.runs,
                                               steps, n, out=self.draws[1, :count])
            u = kernels.uniform_grid(self.seed, int(Purpose.STRATEGY), self.runs, steps, n,
                                     out=self.draws[2, :count])
            threshold = kernels.imitation_threshold(u, c.causal.alpha, c.causal.beta)
        else:
            causal_noise = threshold = np.zeros((count, 1, 1))
        return steps, causal_noise, threshold, imitation_noise

    def _cover(self, count: int) -> None:
        """The scripted oscillation made for the next `count` steps of every run (`Script`)."""
        last = int(self.clock.max()) + count + 1
        if self.games.scripted and last >= self.games.script.wave.size > 1:
            self.games = self.games._replace(script=script(self.config, 2 * last))

    def advance(self, recorder, count: int) -> None:
        """Advance `count` steps, recording them through `recorder`: in one compiled call, or,
        with outside drivers, step by step (`_step_outside`); with an outside integrator
        (`move`), one compiled call a step, each after its move (`_moved`), the draws and the
        commit still made once for the `count` steps."""
        self._cover(count)
        if self.outside:
            for _ in range(count):
                self._moved()
                self._step_outside(recorder)
            return
        c, b = self.config, self.world.x.shape[0]
        steps, causal_noise, threshold, imitation_noise = self._draws(count)
        slots = recorder.reserve(steps)
        rows = self._row_buffer(count)
        nash_diag, stackelberg_diag = self._game_rows(count)
        t = recorder.totals
        for j, k in [(0, count)] if self.move is None else [(j, j + 1) for j in range(count)]:
            self._moved()
            self.keys = _steps(self.params, self.world, self.work, self.codes, self.heads,
                               self.runs, self.clock, self.keys, causal_noise[j:k], threshold[j:k],
                               imitation_noise[j:k], self.offsets, self.path, *self.idm_constants,
                               recorder.floats, recorder.ints, rows[j:k], slots[j:k],
                               recorder.positions, float(c.metrics.ttc_threshold), t.v_sum,
                               t.min_ttc, t.min_gap, t.below, t.any_below, t.imitation,
                               t.evolutionary, t.events_vehicle, t.causal_sum, self.games,
                               nash_diag[j:k], stackelberg_diag[j:k])
        self.step_index += count
        self._p_imitation(recorder, slots)
        row = dict(zip(ROW_FIELDS, rows.transpose(1, 0, 2), strict=True))
        row.update(self._game_diagnostics(nash_diag, stackelberg_diag))
        recorder.commit(steps, slots, row)

    def _moved(self) -> None:
        """x(t+1) from the outside integrator into Work.x_new, before the step's phases (and,
        when it changes lanes itself, the lane fields of the World)."""
        if self.move is not None:
            w = self.world
            self.move(w.x, w.v, w.lane, w.target, w.elapsed, w.lane_changes, self.work.x_new)

    def _row_buffer(self, count: int) -> np.ndarray:
        """Where the compiled step writes the per-run rows of `count` steps, (count, ROW_FIELDS,
        runs): one buffer for the batch (fresh memory costs page faults), as the recorder's
        `commit` copies out what it keeps."""
        if self.rows is None:
            self.rows = POOL.take((BLOCK, len(ROW_FIELDS), self.world.x.shape[0]))
        return self.rows[:count]

    def _game_rows(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """The per-run diagnostics the game deciders write for `count` steps, (count, runs, k);
        (count, 0, k) for a game nobody plays (never read: fresh memory costs page faults)."""
        b = self.world.x.shape[0]
        return tuple(np.full((count, b if played else 0, len(names)), np.nan)
                     for played, names in ((self.games.nash, nash.DIAGNOSTICS),
                                           (self.games.stackelberg, stackelberg.DIAGNOSTICS)))

    def _game_diagnostics(self, nash_diag: np.ndarray,
                          stackelberg_diag: np.ndarray) -> dict[str, np.ndarray]:
        """The step-table columns of the game drivers in the batch, (count, runs) each, named as
        their decide names them."""
        out = {}
        for played, names, diag in ((self.games.nash, nash.DIAGNOSTICS, nash_diag),
                                    (self.games.stackelberg, stackelberg.DIAGNOSTICS,
                                     stackelberg_diag)):
            if played:
                out.update({name: diag[:, :, j] for j, name in enumerate(names)})
        return out

    def _p_imitation(self, recorder, slots: np.ndarray) -> None:
        """P_imitation of the CEGT vehicles in the kept steps (eq. 17), from their A_causal."""
        if not self.cegt:
            return
        kept = slots[slots < recorder.scratch_slot]  # consecutive (Recorder.reserve)
        if kept.size:
            held, alpha, beta = slice(kept[0], kept[-1] + 1), self.config.causal.alpha, \
                self.config.causal.beta
            causal.imitation_probability_block(recorder.floats[held], F_A_CAUSAL, F_P_IMITATION,
                                               self.cegt_mask, alpha, beta)

    def _step_outside(self, recorder) -> None:
        """One step with outside drivers: phases 1-3 compiled, one decide call per outside driver
        on the whole batch (its Observation: copies of the working arrays), phases 4-7 compiled."""
        c, w, k = self.config, self.world, self.work
        b, n = w.x.shape
        steps, causal_noise, threshold, imitation_noise = self._draws(1)
        slots = recorder.reserve(steps)
        f, fi = recorder.floats[slots[0]], recorder.ints[slots[0]]
        nash_diag, stackelberg_diag = self._game_rows(1)
        _until_decision(self.params, w, k, self.codes, self.heads, self.runs, self.clock,
                        causal_noise[0], threshold[0], imitation_noise[0], self.offsets,
                        self.path, *self.idm_constants, f, self.games, nash_diag[0],
                        stackelberg_diag[0])
        _observe(w, k)
        # Copies, as the numpy step hands out: a driver may keep or write its observation.
        obs = Observation(y=f[F_Y].copy(), style=self.style.copy(), influence=None,
                          **{name: a.copy() for name, a in self.seen.items()})
        draws = Draws(self.seed, self.runs, n, self.clock + 1 if self.per_run
                      else self.step_index + 1)
        diagnostics = {key: value[0] for key, value in
                       self._game_diagnostics(nash_diag, stackelberg_diag).items()}
        for name, policy, mask in self.outside:
            d = complete(policy.decide(obs, draws), (b, n))
            _put(k.target_speed, d.target_speed, mask)
            _put(k.kind, d.kind, mask)
            _put(k.a_c, d.a_causal, mask)
            _put(k.p_imit, d.p_imitation, mask)
            if d.lane_change is None:
                _put(k.own_lc, False, mask)
            else:
                own = d.lane_change_own if (mask is None and d.lane_change_own is not None) \
                    else True
                _put(k.own_lc, own, mask)
                _put(k.lc_request, d.lane_change, mask)
            for key, value in d.diagnostics.items():  # named as Mixed.decide names them
                diagnostics[f"{name}:{key}" if (mask is not None and key in diagnostics)
                            else key] = value
        rows = np.empty((1, len(ROW_FIELDS), b))
        t = recorder.totals
        self.keys = _after_decision(self.params, w, k, self.heads, self.runs, self.clock,
                                    self.keys, f, fi, rows[0], recorder.positions,
                                    float(c.metrics.ttc_threshold), t.v_sum, t.min_ttc,
                                    t.min_gap, t.below, t.any_below, t.imitation, t.evolutionary,
                                    t.events_vehicle)
        self.clock += 1
        self.step_index += 1
        t.add_causal(f[F_A_CAUSAL])
        self._p_imitation(recorder, slots)
        row = dict(zip(ROW_FIELDS, rows.transpose(1, 0, 2), strict=True))
        row.update({key: np.asarray(value)[None] for key, value in diagnostics.items()})
        recorder.commit(steps, slots, row)

    def restart(self, mask: np.ndarray, state, runs: np.ndarray, policy) -> None:
        """Rows `mask` start again at their step 0 from `state` (their rows only, as from
        simulate.start), as the runs `runs` (every row's, after the restart), driven as `policy`
        (bound to the batch) says: their co-moments zeroed, their clock 0, their contacts
        dropped (a clock per run only)."""
        if not self.per_run:
            raise RuntimeError("fused.Loop.restart: needs a clock per run (state.step (runs,))")
        w, n = self.world, self.world.x.shape[1]
        for name, value in (("x", state.x), ("v", state.v), ("lane", state.lane),
                            ("target", state.target_lane), ("desired", state.desired_lane),
                            ("elapsed", state.lc_elapsed), ("lane_changes", state.lane_changes),
                            ("reward", state.reward), ("cum_reward", state.cum_reward),
                            ("leader", state.leader), ("c_bar", state.c_bar),
                            ("c_low", state.c_low), ("c_high", state.c_high),
                            ("total_sum", state.total_reward_sum)):
            getattr(w, name)[mask] = value
        w.moments[:, mask] = 0.0
        self.clock[mask] = 0
        if self.keys.size:  # key (row * n + lo) * n + hi
            self.keys = self.keys[~mask[self.keys // (n * n)]]
        self.runs = np.ascontiguousarray(runs, dtype=np.int64)
        codes, outside = self._plan(policy, w.x.shape)
        if not np.array_equal(codes, self.codes):
            self.rebind(policy)
            return
        self.outside = outside  # the same drivers: only the restarted rows' styles are new
        style = run_style(self.config, self.seed, self.runs[mask])
        self.games.style[mask] = style
        if self.outside:
            self.style[mask] = style

    def rebind(self, policy) -> None:
        """Drive the batch as `policy` (bound to it) says from the next step: the codes, the
        outside drivers and the game drivers' constants (their per-run style of `runs`)."""
        self.codes, self.outside = self._plan(policy, self.world.x.shape)
        is_cegt = self.codes == _CEGT
        cegt = bool(is_cegt.any())
        if cegt != self.cegt:
            self.release()  # the draw buffer's shape follows `cegt`
        self.cegt, self.cegt_mask = cegt, None if bool(is_cegt.all()) else is_cegt
        self.games = games(self.config, self.codes, self.seed, self.runs)
        if self.outside:
            self.style = self.games.style
            self.seen = self._seen()

    def release(self) -> None:
        """Give the draw and row buffers back (storage.POOL) once the batch is done: nothing
        outside the loop ever sees the draws (thresholds and noise are read by the compiled step
        alone), nor keeps the rows (`_row_buffer`)."""
        (draws, rows), self.draws, self.rows = (self.draws, self.rows), None, None
        POOL.give(draws, rows)
