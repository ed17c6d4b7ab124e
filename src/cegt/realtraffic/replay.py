"""Simulating from a recorded scene: replayed humans, policy-driven vehicles, absent vehicles.

A scene run has the engine's fixed set of vehicles (every recorded vehicle and the ego). Each is
  - replayed: it follows its recording exactly. The engine's outside integrator (`advance`, as the
    SUMO bridge uses it) sets its x(t+1) and lane from the recording, and `correct` (applied after
    each step) sets its recorded speed v(t+1) and cancels any lane change the engine would start
    for it; it does not react to anyone (the standard log replay);
  - driven: by the policy under test (the controlled vehicles) or by IDM/MOBIL (a reactive
    background); it enters at its first recorded state (position, lane, speed) and from then on
    moves by the engine (eq. 1-2) until it passes the end of the road;
  - absent (before it enters, after it leaves): parked far behind the road (x = PARK - k *
    PARK_SPACING for vehicle k + 1) in a lane of its own beyond the road's (lane n_lanes + k),
    so no vehicle sees it as a leader or follower, it has none itself (so it is not held back
    by the pass-through guard when it enters) and no collision can involve it; its speed is the
    mean recorded speed of the vehicles present at that step, so that the run's mean speed in
    the efficiency reward (eq. 12) stays that of the present vehicles. A vehicle leaving first
    moves on one step at its speed, already in its parking lane (so no follower is held behind
    a vanished leader by the pass-through guard), then parks. (Lane -1 would hide a vehicle from
    the numpy neighbour search too, but the compiled one counting-sorts by lane and needs lanes
    >= 0.) The `present` mask says which vehicles are on the road at each step; every comparison uses it.

The ego vehicle of a planning problem has no recording beyond its initial state: when it is not
controlled, IDM drives it. `replay` is not a driver name of the registry (it needs the recording,
which no configuration holds): `--scenario PATH.xml` wires it (docs/real-traffic.md).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

from .. import fused
from ..config import Config, ConfigError, Scenario, validate
from ..policies import registry
from ..policies.base import Decision, DecisionKind, Observation
from ..policies.mixed import Mixed
from ..random import Draws, Purpose, uniform
from ..results import Results, concat, tables, version, write_manifest, write_text
from ..simulate import BatchResult, simulate_batch
from ..state import State, initial_state
from .extra import SceneError
from .load import Scene

PARK = -1.0e6  # m: where absent vehicles wait, far behind any road
PARK_SPACING = 1.0e3  # m between two parked vehicles
REPLAY = "replay"  # the driver that follows the recording
BACKGROUNDS = ("replay", "idm")
HUMAN = "replay"  # the policy name of a full replay (every recorded vehicle replayed)


def scene_config(scene: Scene, base: Config | None = None) -> Config:
    """The configuration of a scene: road, vehicle count and size, time step and duration from the
    recording, every other field from `base` (default: the defaults).

    Lanes and lane width from the mapped road; the road length covers the reference line and
    every recorded position; vehicles.initial_lanes each vehicle's lane at entry (what a lane
    changer's target lane must be adjacent to); vehicles.length and collision.d_safe (which the defaults tie
    together) the median recorded length; collision.lateral_threshold 1 mm below the lane width
    (the defaults make them equal: vehicles side by side in adjacent lanes never touch, and the
    1 mm keeps that true of lane centres k * width in floating point); dynamics.v_max at least
    the highest recorded speed (rounded up, + 1 m/s) so that no replayed speed is clipped."""
    base = base or Config()
    tr, road = scene.tracks, scene.road
    if tr.n_steps < 1:
        raise SceneError(f"{scene.path}: the scene has a single time step; nothing to simulate")
    length = round(float(np.median(tr.length)), 4)
    top = float(np.nanmax(tr.v)) if np.isfinite(tr.v).any() else 0.0
    far = float(np.nanmax(tr.s)) if np.isfinite(tr.s).any() else 0.0
    entry = np.maximum(tr.lane[tr.present.argmax(axis=0), np.arange(tr.n_vehicles)], 0)
    config = dataclasses.replace(
        base,
        scenario=Scenario(name=scene.name, description=f"CommonRoad scene {scene.path.name} "
                                                       f"({scene.version}), cegt.realtraffic"),
        road=dataclasses.replace(base.road, n_lanes=road.n_lanes,
                                 lane_width=round(road.lane_width, 4),
                                 length=round(max(road.length, far), 3), periodic=False),
        vehicles=dataclasses.replace(base.vehicles, n_vehicles=tr.n_vehicles, length=length,
                                     width=round(float(np.median(tr.width)), 4),
                                     initial_lanes=tuple(int(k) for k in entry),
                                     lane_changers=(), target_lanes=(), placement="platoon"),
        dynamics=dataclasses.replace(base.dynamics, dt=tr.dt, duration=tr.n_steps * tr.dt,
                                     v_max=max(base.dynamics.v_max, math.ceil(top) + 1.0)),
        collision=dataclasses.replace(base.collision, d_safe=length,
                                      lateral_threshold=round(road.lane_width, 4) - 0.001),
        run=dataclasses.replace(base.run, runs=1),
        drivers=dataclasses.replace(base.drivers, assign=(), share=1.0))
    return validate(config)


def controlled_mask(spec: str, scene: Scene, seed: int = 0) -> np.ndarray:
    """The vehicles the policy under test drives, bool (vehicles,), from `--controlled`:
    all | none | ego | share:F (round(F * vehicles), half up, the smallest U(seed, 0, 0, vehicle,
    DRIVER), as `[drivers] share` draws them) | a comma list of our vehicle numbers."""
    tr = scene.tracks
    n = tr.n_vehicles
    spec = spec.strip()
    if spec == "all":
        return np.ones(n, bool)
    if spec == "none":
        return np.zeros(n, bool)
    if spec == "ego":
        if not tr.ego.any():
            raise SceneError(f"--controlled ego: {scene.path} has no planning problem (no ego "
                             "vehicle); use all, share:F or vehicle numbers")
        return tr.ego.copy()
    if spec.startswith("share:"):
        try:
            share = float(spec[6:])
        except ValueError:
            share = math.nan
        if not 0 <= share <= 1:
            raise SceneError(f"--controlled {spec}: the share must be a number in 0..1")
        k = math.floor(share * n + 0.5)
        u = uniform(seed, 0, 0, np.arange(n), Purpose.DRIVER)
        mask = np.zeros(n, bool)
        mask[np.argsort(u, kind="stable")[:k]] = True
        return mask
    try:
        numbers = [int(p) for p in spec.split(",") if p.strip()]
    except ValueError:
        numbers = []
    if not numbers or any(not 1 <= k <= n for k in numbers):
        raise SceneError(f"--controlled {spec!r}: must be all, none, ego, share:F or vehicle "
                         f"numbers 1..{n} (comma list; mapping.csv names them)")
    mask = np.zeros(n, bool)
    mask[np.array(numbers) - 1] = True
    return mask


def driver_names(scene: Scene, policy: str, controlled: np.ndarray, background: str) -> list[str]:
    """Each vehicle's driver: the policy for the controlled ones, else the background (`replay`
    or `idm`); an ego without a recording to replay is driven by IDM."""
    if background not in BACKGROUNDS:
        raise SceneError(f"--background {background!r}: must be one of {', '.join(BACKGROUNDS)}")
    tr = scene.tracks
    recorded = tr.present.sum(axis=0) > 1
    names = []
    for k in range(tr.n_vehicles):
        if controlled[k] and policy != HUMAN:
            names.append(policy)
        elif background == REPLAY and (recorded[k] or not tr.ego[k]):
            names.append(REPLAY)
        else:
            names.append("idm")
    return names


@dataclass(frozen=True)
class ReplayDriver(fused.Recorded):
    """Target speed = the recorded speed of the next step (the engine's speed is then set to it
    exactly by `Replayer.correct`); where the vehicle has no recorded state, its current speed.
    The compiled step decides the same from the batch's `fused.Replay` (Drive.REPLAY)."""

    v: np.ndarray  # (steps + 1, vehicles) recorded speeds, NaN where absent
    name: str = REPLAY

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        t = min(int(np.max(draws.step)), len(self.v) - 1)
        target = np.where(np.isnan(self.v[t]), obs.v, self.v[t])
        return Decision(target_speed=np.broadcast_to(target, obs.shape),
                        kind=np.full(obs.shape, DecisionKind.EXTERNAL, dtype=np.int8))


def scene_policy(config: Config, policy: str, names: list[str], tracks) -> object:
    """The policy object of a scene run: one driver per distinct name in `names`; several (or
    the replay) as a `Mixed` bound to the scene's assignment (which simulate_batch keeps)."""
    distinct = list(dict.fromkeys(names))
    built = tuple(ReplayDriver(tracks.v) if name == REPLAY else registry.build(name, config)
                  for name in distinct)
    if len(built) == 1 and distinct[0] != REPLAY:
        return built[0]
    arr = np.array(names)
    masks = tuple((arr == name)[None, :] for name in distinct)
    return Mixed(policy, config, tuple(distinct), built, masks)


def lane_wishes(config: Config, replayed: np.ndarray) -> np.ndarray:
    """(vehicles,) the lane each driven lane changer (`vehicles.lane_changers`, `target_lanes`)
    intends to reach from its entry on, -1 for the others: a driven vehicle changes lanes as on
    the highway (the gap-acceptance rule, or MOBIL for IDM); a replayed one keeps its recording."""
    wish = np.full(len(replayed), -1, dtype=np.int64)
    veh = config.vehicles
    for av, lane in zip(veh.lane_changers, veh.target_lanes, strict=True):
        if not replayed[av - 1]:
            wish[av - 1] = lane
    return wish


def parked_speeds(v: np.ndarray, present: np.ndarray) -> np.ndarray:
    """(steps + 1,) m/s: the mean speed of the vehicles present at each step (0 where none), with
    the bits of numpy's mean of each step's present speeds (`Replayer._parked_speed`): the
    present speeds moved to the front of their row, each row summed over its count."""
    count = present.sum(axis=1)
    front = np.take_along_axis(np.nan_to_num(v), np.argsort(~present, axis=1, kind="stable"),
                               axis=1)
    out = np.zeros(len(v))
    for m in np.unique(count[count > 0]):  # one pairwise sum per distinct count, as v.mean()
        rows = count == m
        out[rows] = front[rows, :m].sum(axis=1) / m
    return out


@dataclass
class Replayer:
    """The outside integrator (`advance`) and the correction (`correct`) of a scene run."""

    tracks: object  # vehicles.Tracks
    replayed: np.ndarray  # bool (vehicles,)
    dt: float
    road_end: float  # m: a driven vehicle leaves once its x passes it
    n_lanes: int
    # (vehicles,) the lane a driven lane changer intends to reach from its entry, -1 for none
    # (`lane_wishes`); None: no lane changer
    wish: np.ndarray | None = None
    entry: np.ndarray = field(init=False)  # (vehicles,) a driven vehicle's desired lane, or -1
    present: np.ndarray = field(init=False)  # (steps + 1, vehicles): who is on the road
    _now: np.ndarray = field(init=False)
    _entering: np.ndarray = field(init=False)
    _left: np.ndarray = field(init=False)  # driven vehicles that left the road for good
    _lane_changes: np.ndarray = field(init=False)
    _v_before: np.ndarray = field(init=False)

    def __post_init__(self):
        tr = self.tracks
        self.present = np.zeros_like(tr.present)
        self.present[0] = tr.present[0]
        self._now = tr.present[0].copy()
        self._entering = np.zeros(tr.n_vehicles, bool)
        self._left = np.zeros(tr.n_vehicles, bool)
        self.first = tr.present.argmax(axis=0)
        self.park = PARK - PARK_SPACING * np.arange(tr.n_vehicles)
        self.park_lane = self.n_lanes + np.arange(tr.n_vehicles, dtype=np.int64)
        if self.wish is None:
            self.wish = np.full(tr.n_vehicles, -1, dtype=np.int64)
        # The lane a driven vehicle wants from its entry (its lane then, or a lane changer's
        # target), also while it waits parked: it enters wanting it, not its parking lane.
        entry_lane = tr.lane[self.first, np.arange(tr.n_vehicles)]
        self.entry = np.where(self.replayed, -1, np.where(self.wish >= 0, self.wish, entry_lane))

    def initial(self, config: Config, seed: int = 0) -> State:
        """The state at t = 0: recorded positions, lanes and speeds; absent vehicles parked."""
        tr = self.tracks
        state = initial_state(config, seed, np.zeros(1, dtype=np.int64))
        here = tr.present[0]
        x = np.where(here, tr.s[0], self.park)[None]
        lane = np.where(here, tr.lane[0], self.park_lane)[None].astype(np.int64)
        v = np.where(here, tr.v[0], self._parked_speed(0))[None]
        desired = np.where(self.entry >= 0, self.entry, lane)
        return dataclasses.replace(state, x=x, v=v, lane=lane, target_lane=lane.copy(),
                                   desired_lane=desired, lc_elapsed=np.full(x.shape, np.nan))

    def _parked_speed(self, t: int) -> float:
        v = self.tracks.v[t][self.tracks.present[t]]
        return float(v.mean()) if v.size else 0.0

    def compiled(self) -> fused.Replay:
        """The same scene for the compiled step (one run): the recording as arrays, the parked
        speed of every step made beforehand (`parked_speeds`); the presence it finds is written
        to `present`."""
        tr, n = self.tracks, self.tracks.n_vehicles
        return fused.Replay(
            on=True, last=int(tr.n_steps), road_end=float(self.road_end),
            s=np.ascontiguousarray(np.nan_to_num(tr.s), dtype=float),
            v=np.ascontiguousarray(tr.v, dtype=float),
            v0=np.ascontiguousarray(np.nan_to_num(tr.v), dtype=float),
            lane=np.ascontiguousarray(tr.lane, dtype=np.int64),
            present=np.ascontiguousarray(tr.present, dtype=np.bool_),
            replayed=np.ascontiguousarray(self.replayed, dtype=np.bool_),
            first=self.first.astype(np.int64), park=self.park.astype(float),
            park_lane=self.park_lane, entry=self.entry.astype(np.int64),
            parked_v=parked_speeds(tr.v, tr.present),
            now=tr.present[:1].copy(), entering=np.zeros((1, n), np.bool_),
            left=np.zeros((1, n), np.bool_), v_before=np.zeros((1, n)),
            changes=np.zeros((1, n), np.int64), clock=np.zeros(1, np.int64),
            seen=self.present[:, None, :])

    def advance(self, state: State) -> State:
        """x(t+1) and lanes: replayed vehicles from the recording, driven ones by eq. 1, absent
        ones parked (module docstring)."""
        tr = self.tracks
        t = int(np.max(state.step))
        nxt = min(t + 1, tr.n_steps)
        was = self._now
        x = state.x[0] + state.v[0] * self.dt  # eq. 1
        recorded = tr.present[nxt]
        driven = ~self.replayed
        self._left |= driven & was & (x > self.road_end)
        now = np.where(self.replayed, recorded, (was | (self.first == nxt)) & ~self._left)
        entering = now & ~was
        follow = now & was & self.replayed
        leaving = was & ~now
        absent = ~now & ~was
        lane = state.lane[0].copy()
        target = state.target_lane[0].copy()
        elapsed = state.lc_elapsed[0].copy()
        changes = state.lane_changes[0].copy()
        placed = follow | entering
        new_lane = np.where(placed, tr.lane[nxt], lane)
        changes = changes + (follow & (new_lane != lane))
        x = np.where(placed, np.nan_to_num(tr.s[nxt]), x)
        x = np.where(absent, self.park, x)
        lane = np.where(leaving | absent, self.park_lane, new_lane)
        target = np.where(placed | leaving | absent, lane, target)
        elapsed = np.where(placed | leaving | absent, np.nan, elapsed)
        self._now, self._entering = now, entering
        self._lane_changes = changes
        self._v_before = state.v[0].copy()
        self.present[nxt] = now
        return dataclasses.replace(state, x=x[None], lane=lane[None], target_lane=target[None],
                                   lc_elapsed=elapsed[None], lane_changes=changes[None])

    def correct(self, state: State) -> State:
        """After the step: replayed vehicles at their recorded x, speed and lane (any lane change
        the engine started for them cancelled), entering vehicles at their recorded speed,
        absent ones parked at the present vehicles' mean speed."""
        tr = self.tracks
        nxt = min(int(np.max(state.step)), tr.n_steps)
        now, entering = self._now, self._entering
        rep = now & self.replayed
        x = np.where(rep, np.nan_to_num(tr.s[nxt]), state.x[0])
        v = np.where(rep | entering, np.nan_to_num(tr.v[nxt]), state.v[0])
        v = np.where(now, v, self._parked_speed(nxt))
        a = np.where(rep, (v - self._v_before) / self.dt, state.a[0])
        a = np.where(entering | ~now, 0.0, a)
        lane = np.where(now, state.lane[0], self.park_lane)
        lane = np.where(rep, tr.lane[nxt], lane)
        fixed = rep | ~now
        target = np.where(fixed, lane, state.target_lane[0])
        waiting = ~now & ~self._left & (self.entry >= 0)  # a driven vehicle yet to enter
        desired = np.where(fixed, np.where(waiting, self.entry, lane), state.desired_lane[0])
        elapsed = np.where(fixed, np.nan, state.lc_elapsed[0])
        changes = np.where(fixed, self._lane_changes, state.lane_changes[0])
        return dataclasses.replace(state, x=x[None], v=v[None], a=a[None], lane=lane[None],
                                   target_lane=target[None], desired_lane=desired[None],
                                   lc_elapsed=elapsed[None], lane_changes=changes[None])


@dataclass(frozen=True)
class SceneRun:
    """The runs of one scene: the results tables (the trajectories carry `present`) and, per
    policy, who drove each vehicle."""

    scene: Scene
    results: Results
    drivers: dict[str, list[str]]
    controlled: np.ndarray
    background: str


def scene_batch(config: Config, scene: Scene, policy, names: list[str],
                on_step: Callable[[], None] | None = None) -> tuple[BatchResult, np.ndarray]:
    """One policy's run of the scene (`policy` from scene_policy, each vehicle's driver in
    `names`) and who was on the road at each step, bool (steps + 1, vehicles): on the compiled
    step where it follows the scene (fused.supports), else the numpy step with the hooks."""
    tr, seed = scene.tracks, config.run.seed
    replayed = np.array([d == REPLAY for d in names])
    hooks = Replayer(tr, replayed, config.dynamics.dt, config.road.length, config.road.n_lanes,
                     lane_wishes(config, replayed))
    batch = simulate_batch(config, policy, seed, np.zeros(1, dtype=np.int64), on_step,
                           advance=hooks.advance, initial=hooks.initial(config, seed),
                           correct=hooks.correct, replay=hooks.compiled())
    return batch, hooks.present


def simulate_scene(scene: Scene, policies: list[str] | tuple[str, ...], controlled: str = "ego",
                   background: str = "replay", config: Config | None = None,
                   progress: Callable[[int], None] | None = None) -> SceneRun:
    """Every policy on the scene (the same vehicles, starts and background); `replay` in
    `policies` is the full replay (every recorded vehicle replayed). `config` (default:
    `scene_config(scene)`) must have the scene's vehicle count and time step."""
    config = scene_config(scene) if config is None else config
    tr = scene.tracks
    if config.vehicles.n_vehicles != tr.n_vehicles:
        raise SceneError(f"vehicles.n_vehicles = {config.vehicles.n_vehicles}: the scene "
                         f"{scene.path} has {tr.n_vehicles} vehicles")
    if not math.isclose(config.dynamics.dt, tr.dt, rel_tol=1e-9):
        raise SceneError(f"dynamics.dt = {config.dynamics.dt!r}: the scene {scene.path} is "
                         f"recorded every {tr.dt!r} s")
    if config.n_steps > tr.n_steps:
        raise SceneError(f"dynamics.duration = {config.dynamics.duration!r}: the scene "
                         f"{scene.path} lasts {tr.n_steps * tr.dt:.6g} s")
    names = tuple(dict.fromkeys(policies))
    if not names:
        raise SceneError("--policy: name at least one policy")
    for name in names:
        if name != HUMAN:
            registry.resolve(name, what="policy")
    mask = controlled_mask(controlled, scene, config.run.seed)
    plans = {name: driver_names(scene, name, mask, background) for name in names}
    objects = {name: scene_policy(config, name, plans[name], tr) for name in names}  # may raise
    parts, present = [], {}
    seed = config.run.seed
    for name in names:
        on_step = None if progress is None else (lambda: progress(tr.n_vehicles))
        batch, on_road = scene_batch(config, scene, objects[name], plans[name], on_step)
        part = tables(config, name, batch, seed, names)
        batch.release()
        traj = part["trajectories"]
        steps = traj["step"].to_numpy()
        vehicle = traj["vehicle"].to_numpy() - 1
        traj["present"] = on_road[:config.n_steps + 1][steps, vehicle]
        categories = list(dict.fromkeys([*names, REPLAY, "idm"]))
        codes = np.array([categories.index(d) for d in plans[name]])
        traj["driver"] = pd.Categorical.from_codes(codes[vehicle], categories=categories)
        part["vehicles"]["driver"] = pd.Categorical.from_codes(
            codes[part["vehicles"]["vehicle"].to_numpy() - 1], categories=categories)
        present[name] = on_road
        parts.append(part)
    results = Results(config=config, version=version(), **concat(parts))
    return SceneRun(scene=scene, results=results, drivers=plans, controlled=mask,
                    background=background)


def scene_record(run: SceneRun) -> dict:
    """What a results folder says about the scene (scene.json): the source file and its hash,
    the mapping's figures, who drove which vehicle."""
    scene = run.scene
    return {"cegt_version": version(), "source": str(scene.path.resolve()),
            "sha256": scene.sha256, "benchmark_id": scene.benchmark_id,
            "commonroad_version": scene.version, "dt": scene.tracks.dt,
            "steps": scene.tracks.n_steps, "vehicles": scene.tracks.n_vehicles,
            "lanes": scene.road.n_lanes, "lane_offsets_m": [round(float(o), 4)
                                                             for o in scene.road.offsets],
            "reference_lanelets": list(scene.road.reference_ids),
            "controlled": [int(k) + 1 for k in np.flatnonzero(run.controlled)],
            "background": run.background, "drivers": run.drivers,
            "commonroad_io": _commonroad_version()}


def _commonroad_version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("commonroad-io")
    except PackageNotFoundError:
        return "unknown"


def save_scene_run(run: SceneRun, folder: str | Path) -> Path:
    """A results folder (config.toml, the four tables) with mapping.csv and scene.json, all in the
    manifest."""
    folder = Path(folder)
    run.results.save(folder)
    write_text(folder / "mapping.csv", run.scene.tracks.mapping.to_csv(index=False))
    write_text(folder / "scene.json", json.dumps(scene_record(run), indent=2) + "\n")
    from ..results import TABLES

    write_manifest(folder, ["config.toml", "mapping.csv", "scene.json"]
                   + [f"{t}.parquet" for t in TABLES])
    return folder


__all__ = ["ConfigError", "SceneRun", "scene_config", "simulate_scene", "save_scene_run"]
