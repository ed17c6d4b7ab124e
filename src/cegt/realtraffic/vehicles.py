"""A CommonRoad scenario's vehicles as recorded tracks on the mapped road (docs/real-traffic.md).

Every dynamic obstacle of a road-vehicle type (ROAD_VEHICLES) is a vehicle with its own length
and width; its states (initial state and trajectory) give, per time step, the arc length s and
lane of its centre (`scene.Road.project`), its speed and heading. The planning problem's initial
state is the ego vehicle (an interval takes its midpoint, a shape its centre; its size is the
configuration's default vehicle). Vehicles are numbered 1 = front-most at t = 0 among those
present then, followed by the later entrants in order of entry (then front-most first); the
mapping table keeps each number's CommonRoad id.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from .extra import SceneError
from .scene import Road

ROAD_VEHICLES = ("car", "truck", "bus", "motorcycle", "taxi", "priorityVehicle")
EGO_LENGTH, EGO_WIDTH = 5.0, 1.8  # m: the configuration's default vehicle (config.Vehicles)


@dataclass(frozen=True)
class Tracks:
    """Recorded states on the road, arrays (steps + 1, vehicles) in our numbering."""

    present: np.ndarray  # bool: the vehicle has a recorded state at the step
    s: np.ndarray  # m, arc length of the centre (NaN where absent)
    d: np.ndarray  # m, lateral offset from the reference (NaN where absent)
    lane: np.ndarray  # int, lane (-1 where absent)
    v: np.ndarray  # m/s, speed (NaN where absent)
    heading: np.ndarray  # rad, world orientation (NaN where absent)
    length: np.ndarray  # (vehicles,) m
    width: np.ndarray  # (vehicles,) m
    mapping: pd.DataFrame  # vehicle, commonroad_id, role (obstacle|ego), type, first/last step
    dt: float

    @property
    def n_vehicles(self) -> int:
        return self.present.shape[1]

    @property
    def n_steps(self) -> int:
        return self.present.shape[0] - 1

    @property
    def ego(self) -> np.ndarray:
        """bool (vehicles,): the planning problem's ego vehicle(s)."""
        return (self.mapping.role == "ego").to_numpy()


def _exact(value) -> float:
    """A number, or an interval's midpoint (commonroad.common.util.Interval)."""
    if value is None:
        return np.nan
    if hasattr(value, "start") and hasattr(value, "end"):
        return 0.5 * (float(value.start) + float(value.end))
    return float(value)


def _position(value) -> np.ndarray:
    """A point, or a shape's centre (an interval-valued position)."""
    if value is None:
        return np.array([np.nan, np.nan])
    if hasattr(value, "center"):
        return np.asarray(value.center, dtype=float)
    if hasattr(value, "shapely_object"):
        c = value.shapely_object.centroid
        return np.array([c.x, c.y])
    return np.asarray(value, dtype=float).reshape(2)


def _states(obstacle) -> list:
    states = [obstacle.initial_state]
    prediction = getattr(obstacle, "prediction", None)
    trajectory = getattr(prediction, "trajectory", None)
    if trajectory is not None:
        states += list(trajectory.state_list)
    return states


def _shape(obstacle) -> tuple[float, float]:
    shape = obstacle.obstacle_shape
    if hasattr(shape, "length") and hasattr(shape, "width"):
        return float(shape.length), float(shape.width)
    if hasattr(shape, "radius"):
        return 2 * float(shape.radius), 2 * float(shape.radius)
    return EGO_LENGTH, EGO_WIDTH


def read_tracks(scenario, problems, road: Road, where: str) -> Tracks:
    """The recorded tracks of a scenario's road vehicles and ego (module docstring)."""
    dt = float(scenario.dt)
    rows = []  # (id, role, type, length, width, [(step, x, y, v, heading)])
    kinds: dict[str, int] = {}
    for obstacle in scenario.dynamic_obstacles:
        kind = getattr(obstacle.obstacle_type, "value", str(obstacle.obstacle_type))
        if kind not in ROAD_VEHICLES:
            kinds[kind] = kinds.get(kind, 0) + 1
            continue
        states = [(int(round(_exact(st.time_step))), *_position(st.position),
                   _exact(getattr(st, "velocity", None)), _exact(getattr(st, "orientation", None)))
                  for st in _states(obstacle)]
        rows.append((obstacle.obstacle_id, "obstacle", kind, *_shape(obstacle), states))
    for pid, problem in (problems.planning_problem_dict.items() if problems is not None else ()):
        st = problem.initial_state
        states = [(int(round(_exact(st.time_step))), *_position(st.position),
                   _exact(getattr(st, "velocity", None)), _exact(getattr(st, "orientation", None)))]
        rows.append((pid, "ego", "car", EGO_LENGTH, EGO_WIDTH, states))
    if not rows:
        found = ", ".join(f"{n} {k}" for k, n in sorted(kinds.items())) or "no dynamic obstacles"
        raise SceneError(f"{where}: no road vehicles and no planning problem (found: {found}); "
                         "a scene needs at least one car, truck, bus or motorcycle")
    first = min(s[0] for r in rows for s in r[5])
    last = max(s[0] for r in rows for s in r[5])
    steps = last - first
    flat = np.array([s for r in rows for s in r[5]], dtype=float)
    s_all, d_all, road_heading = road.project(flat[:, 1:3])
    # A missing speed: the recorded displacement per step (one-sided at the ends).
    n = len(rows)
    shape = (steps + 1, n)
    present = np.zeros(shape, bool)
    s = np.full(shape, np.nan)
    d = np.full(shape, np.nan)
    v = np.full(shape, np.nan)
    heading = np.full(shape, np.nan)
    at = 0
    for k, row in enumerate(rows):
        count = len(row[5])
        idx = flat[at:at + count, 0].astype(int) - first
        present[idx, k] = True
        s[idx, k] = s_all[at:at + count]
        d[idx, k] = d_all[at:at + count]
        v[idx, k] = flat[at:at + count, 3]
        h = flat[at:at + count, 4]
        heading[idx, k] = np.where(np.isnan(h), road_heading[at:at + count], h)
        at += count
    for k in range(n):
        miss = present[:, k] & np.isnan(v[:, k])
        if miss.any():
            steps_k = np.flatnonzero(present[:, k])
            if len(steps_k) > 1:
                grad = np.gradient(s[steps_k, k], steps_k * dt)
                v[steps_k, k] = np.where(np.isnan(v[steps_k, k]), grad, v[steps_k, k])
            else:
                v[steps_k, k] = np.where(np.isnan(v[steps_k, k]), 0.0, v[steps_k, k])
    # Our numbering: present at the first step, front-most first; then later entrants.
    entry = present.argmax(axis=0)
    s_entry = s[entry, np.arange(n)]
    order = np.lexsort((-s_entry, entry))
    present, s, d, v, heading = (a[:, order] for a in (present, s, d, v, heading))
    lane = np.where(present, road.lane(np.nan_to_num(d)), -1)
    lengths = np.array([rows[k][3] for k in order])
    widths = np.array([rows[k][4] for k in order])
    mapping = pd.DataFrame({
        "vehicle": np.arange(1, n + 1),
        "commonroad_id": [rows[k][0] for k in order],
        "role": [rows[k][1] for k in order],
        "type": [rows[k][2] for k in order],
        "length": lengths, "width": widths,
        "first_step": entry[order], "last_step": [int(np.flatnonzero(present[:, j])[-1])
                                                  for j in range(n)],
    })
    return Tracks(present=present, s=s, d=d, lane=lane, v=v, heading=heading, length=lengths,
                  width=widths, mapping=mapping, dt=dt)
