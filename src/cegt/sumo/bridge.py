"""The SUMO bridge: SUMO integrates the motion and judges collisions and TTC; the engine decides.

Each step of `cegt.simulate.step` (Algorithm 2) runs unchanged, except that eq. 1 is SUMO's move:
the bridge's `advance` commands every vehicle's speed v(t) (speed mode 32: every check off, so a
policy's collisions are not hidden), moves vehicles that are changing lanes along the quintic path
of eq. 28 with `moveToXY`, calls `simulationStep`, and reads every position back (one `getPosition`
per vehicle, cheaper than a subscription, see `Session`). SUMO's default Euler scheme moves
x(t+1) = x(t) + v dt with the speed v set for the step, which is the engine's eq. 1 with v = v(t),
so both schemes agree to rounding and SUMO's positions become the state. The engine then decides
v(t+1), detects collisions and scores rewards on SUMO's positions, and SUMO's own collision
detection and SSM device record their verdicts beside the engine's.

`sumo-krauss` and `sumo-idm` let SUMO's car-following models drive the same inserted vehicles (and
its lane-change model execute each lane changer's intended change): the bridge reads positions,
speeds and lanes back and the engine only scores them. See docs/sumo.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from ..config import ENTRY_POINT_GROUP, Config, ConfigError, driver_problem, entry_point_names, validate
from ..policies import REGISTRY, Decision, DecisionKind, Observation, Policy, make_policy
from ..policies.registry import resolve as resolve_driver
from ..random import Draws
from ..results import TABLES, Results, concat, tables, version, write_manifest, write_text
from ..simulate import advance_lanes, lateral, simulate_batch
from ..state import State, initial_state
from . import outputs
from .extra import INSTALL_HINT, SumoError, SumoUnavailable
from .network import DRIVERS, Layout, build_network, build_networks, layout, vehicle_ids, write_routes

SPEED_MODE_OFF = 32  # all speed checks off (safe speed, accel/decel bounds, right of way)
LANE_CHANGE_MODE_OFF = 0  # no lane change of SUMO's own; lateral motion comes from the engine
ANGLE_EAST = 90.0  # navigational degrees: the roads run along +x
KEEP_ROUTE_EXACT = 2  # moveToXY: place the front bumper exactly at (x, y), lateral offset kept



def policy_names() -> tuple[str, ...]:
    """The policies the bridge names: the built-in engine drivers, then SUMO's drivers (it also
    runs outside drivers, `check_policy`)."""
    return tuple(REGISTRY) + DRIVERS


def check_policy(name: str, what: str | None = None) -> None:
    """ConfigError unless the bridge can run `name` (`what` names it, default "policy 'name'"):
    one of SUMO's drivers, or any engine driver: a built-in, `package.module:Factory` or an entry
    point of group cegt.policies, loaded now (`registry.resolve`), so that a broken one is its
    one-line DriverError before SUMO starts."""
    if name in DRIVERS:
        return
    if driver_problem(name) is not None:
        installed = ", ".join(entry_point_names()) or "none installed"
        raise ConfigError(f"{what or f'policy {name!r}'}: unknown; allowed: "
                          f"{', '.join(policy_names())}, package.module:Factory or an entry point "
                          f"of group {ENTRY_POINT_GROUP} ({installed})")
    resolve_driver(name)


def folder_name(name: str) -> str:
    """The folder of a policy's SUMO files: its name, with the ':' of `package.module:Factory`
    as '-' (SUMO's tools read 'a:b' in a path as host:port)."""
    return name.replace(":", "-")


def load_libsumo():
    """(libsumo module, SUMO_HOME) or SumoUnavailable with the install hint.

    libsumo prints a warning on import when the installed pyarrow differs from the libarrow it was
    built against; the two load separate copies of Arrow and work together (tests/test_sumo.py
    checks it), so the warning is swallowed here.
    """
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            import libsumo
        import sumo
    except (ImportError, OSError) as err:
        raise SumoUnavailable(f"SUMO is not installed ({err}); install the extra: {INSTALL_HINT}") \
            from None
    home = getattr(sumo, "SUMO_HOME", None)
    if not home or not (Path(home) / "bin" / "netconvert").exists():
        raise SumoUnavailable(f"the eclipse-sumo wheel has no bin/netconvert (SUMO_HOME={home!r}); "
                              f"reinstall the extra: {INSTALL_HINT}")
    return libsumo, home


@dataclass(frozen=True)
class Options:
    """How the bridge runs SUMO (not part of the model configuration)."""

    ssm: bool = True  # equip every vehicle with an SSM device measuring TTC
    ssm_range: float = 50.0  # m, SSM detection range (SUMO's default)
    ssm_threshold: float | None = None  # s, TTC below which SSM logs an encounter; None: metrics'
    batch_size: int | None = None  # runs per SUMO simulation; None: all runs together
    compiled: bool = True  # the engine's compiled phases (fused) where they run; False: numpy step


@dataclass
class Timing:
    """Wall time (s) of the parts of the bridge, summed over batches."""

    total: float = 0.0  # the step loop (simulate_batch), what vehicle-steps/s refer to
    setup: float = 0.0  # netconvert, engine warm-up (numba), SUMO start, insertion
    outputs: float = 0.0  # closing SUMO and reading its collision and SSM files
    command: float = 0.0  # setSpeed / moveToXY calls
    sumo_step: float = 0.0  # simulationStep
    read: float = 0.0  # getPosition (and getSpeed, getLaneIndex), getCollisions, to arrays
    vehicle_steps: int = 0

    @property
    def engine(self) -> float:
        """Everything else: the engine's step (decision, rewards, collisions) and recording."""
        return max(self.total - self.command - self.sumo_step - self.read, 0.0)

    def as_dict(self) -> dict:
        rate = self.vehicle_steps / self.total if self.total > 0 else math.nan
        return {"vehicle_steps": self.vehicle_steps, "seconds": self.total,
                "vehicle_steps_per_s": rate, "engine_s": self.engine, "command_s": self.command,
                "sumo_step_s": self.sumo_step, "read_s": self.read, "setup_s": self.setup,
                "outputs_s": self.outputs}


# ---------------------------------------------------------------- SUMO's drivers as a policy


@dataclass
class SumoDriver:
    """A 'policy' whose target speeds are those SUMO's car-following model just chose.

    It never asks for a lane change: SUMO's lane-change model makes them, the bridge reports them.
    """

    name: str
    speed: np.ndarray | None = None  # (runs, vehicles), set by the session after each SUMO step

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        b, n = obs.shape
        return Decision(target_speed=np.array(self.speed, dtype=float),
                        kind=np.full((b, n), DecisionKind.EXTERNAL, dtype=np.int8),
                        a_causal=np.zeros((b, n)), p_imitation=np.full((b, n), np.nan),
                        lane_change=np.zeros((b, n), dtype=bool))


def driven_config(config: Config) -> Config:
    """The engine configuration under SUMO's drivers: SUMO's speeds are taken as they are.

    The engine's acceleration bounds would clip SUMO's emergency braking, and its collision
    slowdown (Algorithm 2) does not happen in SUMO (collision action 'warn'); both are off so that
    the recorded speeds are SUMO's. Rewards and metrics are unchanged.
    """
    return validate(dataclasses.replace(
        config, dynamics=dataclasses.replace(config.dynamics, a_min=-math.inf, a_max=math.inf),
        collision=dataclasses.replace(config.collision, slowdown=1.0)))


# ---------------------------------------------------------------- one SUMO simulation


def sumo_seed(seed: int, runs: np.ndarray) -> int:
    """SUMO's --seed for a simulation of `runs`: a function of (seed, run) for a single run, so
    that the random parts of SUMO's drivers (Krauss' dawdling, speed factors) depend only on the
    run, as everything else does (docs/model.md, Randomness)."""
    key = int(seed) * 1_000_003 + (int(runs[0]) if len(runs) == 1 else -1)
    return key % (2 ** 31 - 1)


def sumo_command(home: str, net: Path, routes: Path, folder: Path, config: Config,
                 options: Options, seed: int | None = None) -> list[str]:
    dt = config.dynamics.dt
    seed = config.run.seed if seed is None else seed
    cmd = [str(Path(home) / "bin" / "sumo"), "--net-file", str(net), "--route-files", str(routes),
           "--step-length", repr(dt), "--begin", "0", "--seed", str(seed % 2 ** 31),
           "--collision.action", "warn", "--collision.mingap-factor", "0",
           "--collision-output", str(folder / "collisions.xml"),
           "--ignore-route-errors", "true", "--time-to-teleport", "-1",
           "--no-step-log", "true", "--duration-log.disable", "true",
           # Warnings (collisions, emergency braking) go to the log only, not to the terminal.
           "--no-warnings", "true", "--error-log", str(folder / "sumo.log"), "--precision", "6"]
    if options.ssm:
        threshold = options.ssm_threshold or config.metrics.ttc_threshold
        cmd += ["--device.ssm.probability", "1", "--device.ssm.measures", "TTC",
                "--device.ssm.thresholds", repr(float(threshold)),
                "--device.ssm.range", repr(float(options.ssm_range)),
                "--device.ssm.trajectories", "true", "--device.ssm.file", str(folder / "ssm.xml")]
    return cmd


def _errors(text: str) -> str:
    """SUMO's 'Error: ...' lines of a log, joined into one line (empty if none)."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    errors = [ln.removeprefix("Error:").strip() for ln in lines if ln.startswith("Error")]
    return "; ".join(dict.fromkeys(errors))


def _last_errors(log: Path) -> str:
    try:
        return _errors(log.read_text(errors="replace"))
    except OSError:
        return ""


@contextlib.contextmanager
def _captured_stderr(into: list[str]):
    """Capture what SUMO's C++ code writes to the process's stderr (file descriptor 2).

    SUMO prints errors met while loading (before its --error-log is open) straight to stderr; the
    bridge turns them into one message instead of letting them interleave with its own.
    """
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            into.append(tmp.read().decode(errors="replace"))


class Calls:
    """The libsumo functions the step loop calls, resolved once.

    libsumo's public functions (`libsumo.vehicle.setSpeed`, ...) are Python wrappers around the
    compiled `libsumo._libsumo.vehicle_*` functions; calling those directly saves a Python call per
    vehicle and step (about 15 % of the bridge's share at 1,000 vehicles). The public ones are used
    if a libsumo ever lacks them.
    """

    def __init__(self, ls):
        raw = getattr(ls, "_libsumo", None)
        names = ("setSpeed", "getPosition", "getSpeed", "getLaneIndex")
        found = [getattr(raw, f"vehicle_{n}", None) for n in names]
        if any(f is None for f in found):
            found = [getattr(ls.vehicle, n) for n in names]
        self.set_speed, self.get_position, self.get_speed, self.get_lane_index = found


class Session:
    """One running SUMO simulation of a batch of runs; `advance` is the engine's integrator hook.

    State is read with one getter call per vehicle and variable, not with subscriptions: SUMO
    evaluates every subscription inside `simulationStep` and returns a dict of dicts, which at
    1,000 vehicles costs about 1 ms per step, three times as much as 1,000 `getPosition` calls
    (docs/sumo.md, Throughput).
    """

    def __init__(self, ls, cmd: list[str], config: Config, mode: str, lay: Layout, state0: State,
                 ids: list[str], folder: Path, timing: Timing,
                 driver: SumoDriver | None = None):
        self.ls, self.cmd, self.config, self.mode, self.lay = ls, cmd, config, mode, lay
        self.ids, self.folder, self.timing, self.driver = ids, folder, timing, driver
        self.calls = Calls(ls)
        self.id_array = np.array(ids, dtype=object)
        self.shape = state0.shape
        b, n = self.shape
        self.road_y = np.array([lay.y0(k) for k in range(b)])
        self.half = config.vehicles.length / 2
        self.x_front = (state0.x + self.half).reshape(-1)
        self.commanded = np.full(len(ids), np.nan)  # speed last set through TraCI (NaN: none)
        self.contact: set[tuple[int, int, int]] = set()
        self.contact_steps = np.zeros(b, np.int64)
        self.events = np.zeros(b, np.int64)
        self.position_error = np.zeros(b)
        self.lateral_error = np.zeros(b)
        self.index = {vid: j for j, vid in enumerate(ids)}
        self.started = False
        self.state0 = state0

    # -- lifecycle

    def start(self) -> None:
        ls = self.ls
        printed: list[str] = []
        try:
            with _captured_stderr(printed):
                ls.start(self.cmd)
                self.started = True
                ls.simulationStep()  # inserts every vehicle (depart 0) at its departPos
        except (ls.TraCIException, ls.FatalTraCIError) as err:
            detail = _errors("".join(printed)) or _last_errors(self.folder / "sumo.log") or str(err)
            raise SumoError(f"SUMO did not start: {detail}") from None
        finally:
            text = "".join(printed).strip()
            if text:
                with open(self.folder / "sumo.log", "a", encoding="utf-8") as log:
                    log.write(text + "\n")
        present = ls.vehicle.getIDCount()
        if present != len(self.ids):
            missing = sorted(set(self.ids) - set(ls.vehicle.getIDList()))[:3]
            raise SumoError(f"SUMO inserted {present} of {len(self.ids)} vehicles (missing e.g. "
                            f"{', '.join(missing)}); {_last_errors(self.folder / 'sumo.log')}")
        if self.driver is None:
            for vid in self.ids:
                ls.vehicle.setSpeedMode(vid, SPEED_MODE_OFF)
                ls.vehicle.setLaneChangeMode(vid, LANE_CHANGE_MODE_OFF)
        else:
            # The scenario's lane changers ask SUMO's lane-change model for their target lane.
            s0 = self.state0
            rows, cols = np.nonzero(s0.desired_lane != s0.lane)
            n = self.shape[1]
            for r, i in zip(rows, cols, strict=True):
                ls.vehicle.changeLane(self.ids[r * n + i], int(s0.desired_lane[r, i]),
                                      self.config.dynamics.duration + 1.0)
        pos, _, _ = self._read()
        # Collisions count over steps 1..T, as the engine's do (its contact history starts empty).
        self.contact, self.contact_steps[:], self.events[:] = set(), 0, 0
        start_error = np.abs(pos[:, 0] - self.x_front).max()
        if start_error > 1e-6:
            raise SumoError(f"SUMO placed a vehicle {start_error:.3g} m away from its departPos")
        if self.driver is not None:
            self.driver.speed = self.state0.v.copy()

    def close(self) -> None:
        if self.started:
            self.started = False
            with contextlib.suppress(Exception):
                self.ls.close()

    # -- one step

    def _read(self):
        """(positions (BN, 2), speeds (BN,) or None, lanes (BN,) or None), and SUMO's collisions."""
        t0 = time.perf_counter()
        calls, ids, count = self.calls, self.ids, len(self.ids)
        pos = np.fromiter(chain.from_iterable(map(calls.get_position, ids)), float,
                          2 * count).reshape(count, 2)
        speed = lane = None
        if self.driver is not None:
            speed = np.fromiter(map(calls.get_speed, ids), float, count)
            lane = np.fromiter(map(calls.get_lane_index, ids), np.int64, count)
        self._collisions()
        self.timing.read += time.perf_counter() - t0
        return pos, speed, lane

    def _collisions(self) -> None:
        """Pairs SUMO reports in contact at this step; an event when a pair enters contact."""
        found = self.ls.simulation.getCollisions()
        if not found and not self.contact:
            return
        now = set()
        n = self.shape[1]
        for c in found:
            i, j = self.index.get(c.collider), self.index.get(c.victim)
            if i is None or j is None or i // n != j // n:
                continue
            now.add((i // n, min(i, j) % n, max(i, j) % n))
        for row, _, _ in now:
            self.contact_steps[row] += 1
        for row, _, _ in now - self.contact:
            self.events[row] += 1
        self.contact = now

    def _command(self, v: np.ndarray, lane: np.ndarray, target: np.ndarray,
                 elapsed: np.ndarray) -> np.ndarray:
        """Set v(t) for every vehicle whose speed changed; place lane changers on the path.

        Returns y(t+1) of every vehicle relative to its road (the lane centre unless changing).
        """
        cfg = self.config
        dt = cfg.dynamics.dt
        w = cfg.road.lane_width
        v = v.reshape(-1)
        if (target != lane).any():
            lane_next, target_next, elapsed_next = advance_lanes(lane, target, elapsed, dt,
                                                                 cfg.lane_change.duration)
            y_next, _, _ = lateral(cfg, lane_next, target_next, elapsed_next)
            y_now, _, _ = lateral(cfg, lane, target, elapsed)
            moving = (y_next != y_now).reshape(-1)
        else:  # nobody is changing lanes: every vehicle stays on its lane's centre
            y_next, moving = lane * w, None
        # A speed set through TraCI holds until changed: command only the speeds that changed
        # (and those of vehicles placed by moveToXY this step).
        changed = v != self.commanded
        if moving is not None:
            changed |= moving
        changed = np.flatnonzero(changed)
        if changed.size == v.size:  # (most steps of most drivers: no fancy indexing then)
            deque(map(self.calls.set_speed, self.ids, v.tolist()), maxlen=0)
            self.commanded[:] = v
        elif changed.size:
            deque(map(self.calls.set_speed, self.id_array[changed].tolist(),
                      v[changed].tolist()), maxlen=0)
            self.commanded[changed] = v[changed]
        if moving is not None and moving.any():
            # The front bumper where SUMO's own Euler step would put it, at the path's y.
            xf = self.x_front + v * dt
            ya = (y_next + self.road_y[:, None]).reshape(-1)
            lay, n, move = self.lay, self.shape[1], self.ls.vehicle.moveToXY
            if lay.lane_edges:
                raise SumoError("a vehicle started a lane change on a road built without lane "
                                "changes (single-lane edges); this is a bug of the bridge")
            for j in np.flatnonzero(moving).tolist():
                move(self.ids[j], lay.edge(j // n), -1, float(xf[j]), float(ya[j]), ANGLE_EAST,
                     KEEP_ROUTE_EXACT)
        return y_next

    def advance(self, state: State) -> State:
        """Eq. 1 done by SUMO (`simulate.step`'s hook): the state with SUMO's x(t+1), and its
        lanes when SUMO drives (the array form of `move`)."""
        x = np.empty(self.shape)
        if self.driver is None:
            self.move(state.x, state.v, state.lane, state.target_lane, state.lc_elapsed,
                      state.lane_changes, x)
            return dataclasses.replace(state, x=x)
        lane, target = state.lane.copy(), state.target_lane.copy()
        elapsed, changes = state.lc_elapsed.copy(), state.lane_changes.copy()
        self.move(state.x, state.v, lane, target, elapsed, changes, x)
        return dataclasses.replace(state, x=x, lane=lane, target_lane=target, lc_elapsed=elapsed,
                                   lane_changes=changes)

    def move(self, x: np.ndarray, v: np.ndarray, lane: np.ndarray, target: np.ndarray,
             elapsed: np.ndarray, lane_changes: np.ndarray, out: np.ndarray) -> None:
        """Eq. 1 done by SUMO on the state's arrays at t (`fused.Move`, the compiled phases' hook):
        SUMO's x(t+1) into `out`; when SUMO drives, its lanes into lane and target (lc_elapsed
        NaN, lane_changes counting SUMO's changes), in place."""
        try:
            self._move(x, v, lane, target, elapsed, lane_changes, out)
        except self.ls.TraCIException:
            gone = sorted(set(self.ids) - set(self.ls.vehicle.getIDList()))
            if not gone:
                raise
            # A vehicle reached the end of its road: SUMO removed it, and every call naming it fails.
            raise SumoError(f"{len(gone)} vehicle(s) left SUMO's road (e.g. {', '.join(gone[:3])}"
                            "); the road is too short for this run") from None

    def _move(self, x, v, lane, target, elapsed, lane_changes, out) -> None:
        cfg = self.config
        dt = cfg.dynamics.dt
        b, n = self.shape
        t0 = time.perf_counter()
        y_next = self._command(v, lane, target, elapsed) if self.driver is None else None
        t1 = time.perf_counter()
        self.ls.simulationStep()
        t2 = time.perf_counter()
        self.timing.command += t1 - t0
        self.timing.sumo_step += t2 - t1
        pos, speed, lane_now = self._read()
        self.x_front = pos[:, 0]
        np.subtract(pos[:, 0].reshape(b, n), self.half, out=out)
        y_sumo = pos[:, 1].reshape(b, n) - self.road_y[:, None]
        predicted = x + v * dt  # eq. 1
        self.position_error = np.maximum(self.position_error,
                                         np.abs(out - predicted).max(axis=1))
        if self.driver is None:
            self.lateral_error = np.maximum(self.lateral_error,
                                            np.abs(y_sumo - y_next).max(axis=1))
            return
        lane_now = lane_now.reshape(b, n)
        self.driver.speed = speed.reshape(b, n)
        y_lane = lane_now * cfg.road.lane_width
        self.lateral_error = np.maximum(self.lateral_error, np.abs(y_sumo - y_lane).max(axis=1))
        lane_changes += lane_now != lane
        lane[...] = lane_now
        target[...] = lane_now
        elapsed[...] = np.nan

    # -- verdicts

    def summary(self, options: Options) -> dict[str, np.ndarray]:
        """SUMO's per-run columns for runs.parquet (call after `close`, when files are complete)."""
        b = self.shape[0]
        cfg = self.config
        records = outputs.collisions(self.folder / "collisions.xml")
        counted = np.bincount([r.row for r in records], minlength=b).astype(np.int64)
        out = {"sumo_collisions": counted, "sumo_collision_events": self.events.copy(),
               "sumo_contact_steps": self.contact_steps.copy()}
        if options.ssm:
            sample = outputs.ssm_ttc(self.folder / "ssm.xml")
            low, below = outputs.ttc_summary(sample, b, cfg.dynamics.dt,
                                             cfg.metrics.ttc_threshold)
        else:
            low, below = np.full(b, np.nan), np.full(b, np.nan)
        out["sumo_min_ttc"] = low
        out["sumo_time_ttc_below_4s"] = below
        out["sumo_max_position_error"] = self.position_error.copy()
        out["sumo_max_lateral_error"] = self.lateral_error.copy()
        return out


# ---------------------------------------------------------------- runs, batches and the folder


@dataclass
class SumoRun:
    """What `simulate_sumo` produced: the results (also saved) and the bridge's report."""

    results: Results
    report: dict = field(default_factory=dict)


def _check(config: Config) -> None:
    if config.road.periodic:
        raise ConfigError("road.periodic = true: the SUMO bridge builds a straight road; set "
                          "road.periodic=false")
    ms = config.dynamics.dt * 1000.0
    if abs(ms - round(ms)) > 1e-9:
        raise ConfigError(f"dynamics.dt = {config.dynamics.dt!r}: SUMO's step length must be a "
                          "whole number of milliseconds (its time resolution)")


def single_lane_edges(sumo_drives: bool, state0: State) -> bool:
    """Whether the batch's roads are built as one single-lane edge per lane (`network.Layout`).

    Single-lane edges spare SUMO's lane changer its work (about half of SUMO's step at 1,000
    vehicles) when nobody changes lanes: engine policies whose vehicles all keep their lane (a
    vehicle only ever changes towards its desired lane). A change between two edges would be off
    the vehicle's route, which SUMO handles differently from a change within one edge (it checks
    collisions before moving the vehicle), so batches with lane changers keep one edge per road.
    """
    return not sumo_drives and bool((state0.desired_lane == state0.lane).all())


def batch_layout(config: Config, seed: int, runs: np.ndarray,
                 sumo_drives: bool) -> tuple[State, Layout]:
    """The initial state of a batch of runs and the layout of its roads."""
    state0 = initial_state(config, seed, runs)
    return state0, layout(config, state0.x, lane_edges=single_lane_edges(sumo_drives, state0))


def warm_up(config: Config, policy: Policy | SumoDriver, seed: int, runs: np.ndarray,
            compiled: bool = True) -> None:
    """One engine-only step of the first run, so that numba compiles (or loads from its cache) the
    engine's kernels during setup and not inside the timed step loop; the result is discarded.

    It goes through the same path as the bridge's steps (an external integrator, here eq. 1 itself:
    the compiled phases with positions given, or the numpy step when not `compiled`).
    """
    one = validate(dataclasses.replace(
        config, dynamics=dataclasses.replace(config.dynamics, duration=config.dynamics.dt)))
    if isinstance(policy, SumoDriver):
        policy = SumoDriver(policy.name, initial_state(config, seed, runs[:1]).v)
    dt = config.dynamics.dt

    def move(x, v, lane, target, elapsed, lane_changes, out):
        np.add(x, v * dt, out=out)

    simulate_batch(one, policy, seed, runs[:1],
                   advance=lambda s: dataclasses.replace(s, x=s.x + s.v * dt),
                   move=move if compiled else None)


def run_batch(ls, home: str, config: Config, name: str, policy: Policy | None, runs: np.ndarray,
              folder: Path, options: Options, timing: Timing,
              on_step: Callable[[], None] | None = None,
              networks: dict[tuple[str, str], Path] | None = None, warm: bool = True):
    """Simulate one batch of runs in one SUMO simulation: (BatchResult, SUMO's per-run columns).

    `policy` is an engine policy, or None for SUMO's driver `name` (one of DRIVERS). `networks`
    holds the networks already built (see `network.build_network`). `warm`: warm the engine's
    kernels up first (`warm_up`; a later batch of the same policy finds them compiled).
    """
    t_setup = time.perf_counter()
    folder.mkdir(parents=True, exist_ok=True)
    seed = config.run.seed
    state0, lay = batch_layout(config, seed, runs, policy is None)
    b, n = state0.shape
    ids = vehicle_ids(b, n)
    net = build_network(config, lay, folder, home, networks)
    routes = write_routes(config, lay, ids, state0.x, state0.v, state0.lane, name, folder)
    driver = SumoDriver(name) if policy is None else None
    engine_config = driven_config(config) if policy is None else config
    cmd = sumo_command(home, net, routes, folder, config, options, sumo_seed(seed, runs))
    session = Session(ls, cmd, config, name, lay, state0, ids, folder, timing, driver)
    if warm:
        warm_up(engine_config, driver if policy is None else policy, seed, runs, options.compiled)
    try:
        session.start()
        start = time.perf_counter()
        timing.setup += start - t_setup
        batch = simulate_batch(engine_config, driver if policy is None else policy, seed, runs,
                               on_step, advance=session.advance,
                               move=session.move if options.compiled else None)
        timing.total += time.perf_counter() - start
    except (ls.TraCIException, ls.FatalTraCIError) as err:
        detail = _last_errors(folder / "sumo.log")
        raise SumoError(f"SUMO failed: {err}" + (f" ({detail})" if detail else "")) from None
    finally:
        t_close = time.perf_counter()
        session.close()
    timing.vehicle_steps += b * n * config.n_steps
    columns = session.summary(options)
    timing.outputs += time.perf_counter() - t_close
    return batch, columns, cmd


def simulate_sumo(config: Config, policies: Iterable[str], out: str | Path,
                  options: Options = Options(),
                  progress: Callable[[int], None] | None = None,
                  files: str | Path | None = None) -> SumoRun:
    """Run each policy on the configuration's runs inside SUMO and save a results folder.

    The folder has the same tables as `cegt simulate` (runs.parquet with SUMO's columns beside the
    engine's). SUMO's network, routes, collision and SSM output and log go to `files/<policy>/`
    with `files/bridge.json` (default `out/sumo`, covered by the manifest). Those files name
    absolute paths and SUMO's own timestamps: `cegt paper` sends them to a temporary folder, so that
    its outputs are the same bytes on every run.
    """
    _check(config)
    names = tuple(policies)
    for name in names:
        check_policy(name)
    if len(set(names)) != len(names):
        raise ConfigError(f"policy list {','.join(names)}: a policy is named twice")
    ls, home = load_libsumo()
    out = Path(out)
    files = out / "sumo" if files is None else Path(files)
    # The manifest marks a complete folder: drop an old one before any file changes.
    (out / "manifest.json").unlink(missing_ok=True)
    ids = np.arange(config.run.runs, dtype=np.int64)
    size = options.batch_size or len(ids)
    parts, report = [], {"sumo_version": _sumo_version(ls), "cegt_version": version(),
                         "policies": {}}
    n = config.vehicles.n_vehicles
    networks: dict[tuple[str, str], Path] = {}  # every policy drives on the same roads
    for name in names:
        policy = None if name in DRIVERS else make_policy(name, config)
        # SUMO's drivers draw random numbers from SUMO's generator, shared by all vehicles of a
        # simulation: each run gets its own simulation so that it depends on its run index only.
        step = 1 if policy is None else size
        chunks = [ids[s:s + step] for s in range(0, len(ids), step)]
        base = files / folder_name(name)
        if base.exists():
            shutil.rmtree(base)
        folders = [base if len(chunks) == 1 else base / (
            f"run{chunk[0]}" if policy is None else f"batch{k}") for k, chunk in enumerate(chunks)]
        timing, commands = Timing(), []
        if len(chunks) > 1:  # every simulation's roads at once (netconverts side by side)
            t_build = time.perf_counter()
            roads = [batch_layout(config, config.run.seed, chunk, policy is None)[1]
                     for chunk in chunks]
            build_networks(config, list(zip(roads, folders, strict=True)), home, networks)
            timing.setup += time.perf_counter() - t_build
        for k, (chunk, folder) in enumerate(zip(chunks, folders, strict=True)):
            on_step = None if progress is None else (lambda c=chunk: progress(len(c) * n))
            batch, columns, cmd = run_batch(ls, home, config, name, policy, chunk, folder, options,
                                            timing, on_step, networks, warm=k == 0)
            part = tables(config, name, batch, config.run.seed, names)
            for key, value in columns.items():
                part["runs"][key] = value
            parts.append(part)
            commands.append(cmd)
        report["policies"][name] = {
            "driver": "sumo" if policy is None else "engine",
            "runs_per_batch": [len(c) for c in chunks], "sumo_commands": commands,
            "timing": timing.as_dict()}
    data = concat(parts)
    results = Results(config=config, version=version(), **data)
    report["options"] = dataclasses.asdict(options)
    write_text(files / "bridge.json", json.dumps(report, indent=2, default=str) + "\n")
    results.save(out)
    if files.resolve().is_relative_to(out.resolve()):  # SUMO's files are part of the folder
        sumo_files = [str((files / "bridge.json").relative_to(out))] + [
            str(p.relative_to(out)) for name in names
            for p in sorted((files / folder_name(name)).rglob("*"))
            if p.is_file()]
        write_manifest(out, ["config.toml"] + [f"{t}.parquet" for t in TABLES] + sumo_files)
    return SumoRun(results=results, report=report)


def _sumo_version(ls) -> str:
    try:
        return str(ls.__version__)
    except AttributeError:
        return "unknown"


def krauss_seconds(config: Config, runs: np.ndarray) -> float:
    """Seconds SUMO's own `simulationStep` takes with Krauss driving the configuration's vehicles.

    The reference of `cegt bench`: SUMO's work alone (no engine scoring, no SSM device), on the
    same road and initial states as the engine's.
    """
    ls, home = load_libsumo()
    timing = Timing()
    with tempfile.TemporaryDirectory() as tmp:
        run_batch(ls, home, config, "sumo-krauss", None, np.asarray(runs, dtype=np.int64),
                  Path(tmp), Options(ssm=False), timing)
    return timing.sumo_step


def bridge_seconds(config: Config, runs: np.ndarray, policy: Policy) -> float:
    """Seconds of the bridge's step loop with `policy` deciding and SUMO moving the vehicles.

    The other side of `cegt bench`'s bridge target: SUMO's step, the commands and reads, and the
    engine's step, on the same road and initial states as `krauss_seconds`.
    """
    ls, home = load_libsumo()
    timing = Timing()
    with tempfile.TemporaryDirectory() as tmp:
        run_batch(ls, home, config, policy.name, policy, np.asarray(runs, dtype=np.int64),
                  Path(tmp), Options(ssm=False), timing)
    return timing.total
