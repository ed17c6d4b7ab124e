"""Synthetic CommonRoad scenes built with commonroad-io's own API (tests, `cegt bench`).

A road of `lanes` parallel lanes along a centre line that starts at the origin heading `heading`
(rad) and bends with curvature `curvature` (1/m; 0: straight), cut into `pieces` successor
lanelets per lane, left/right adjacency set. Vehicles drive along lane centres at constant speed;
their exact arc lengths along lane 0's centre are known (`Truth`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Car:
    lane: int
    s0: float  # m, arc length on lane 0's centre line at its first step
    v: float  # m/s
    first: int = 0  # first step
    last: int | None = None  # last step (None: the scene's end)
    length: float = 4.5
    width: float = 1.8
    kind: str = "car"


@dataclass(frozen=True)
class Spec:
    lanes: int = 2
    width: float = 3.5
    length: float = 400.0  # m of road (along lane 0)
    heading: float = 0.0
    curvature: float = 0.0
    pieces: int = 1
    dt: float = 0.1
    steps: int = 50
    cars: tuple[Car, ...] = ()
    ego: tuple[float, float, float] | None = None  # (lane, s, v) of a planning problem
    vertices: int = 201  # centre-line vertices per lane (over the whole road)
    opposite: bool = False  # lane 1 runs the other way
    fork: bool = False  # lane 0's last lanelet forks into two successors
    extra_ids: dict = field(default_factory=dict)


def centre(spec: Spec, lane: int, s: np.ndarray) -> np.ndarray:
    """Points at arc length s along lane 0 and lateral offset lane * width (exact geometry)."""
    s = np.asarray(s, dtype=float)
    d = lane * spec.width
    if spec.curvature == 0:
        u = np.array([np.cos(spec.heading), np.sin(spec.heading)])
        n = np.array([-u[1], u[0]])
        return s[:, None] * u + d * n
    r = 1.0 / spec.curvature  # turning left around the centre at distance r
    angle = spec.heading + s / r
    cx, cy = -r * np.sin(spec.heading), r * np.cos(spec.heading)
    rr = r - d
    return np.stack([cx + rr * np.sin(angle), cy - rr * np.cos(angle)], axis=1)


def heading_at(spec: Spec, s: np.ndarray) -> np.ndarray:
    return spec.heading + np.asarray(s, dtype=float) * spec.curvature


def build(spec: Spec, path: str | Path):
    """Write the scene to `path` (2020a XML) and return (scenario, planning problem set)."""
    from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile
    from commonroad.common.util import FileFormat, Interval
    from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape
    from commonroad.planning.goal import GoalRegion
    from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.lanelet import Lanelet
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.scenario import Scenario, ScenarioID
    from commonroad.scenario.state import CustomState, InitialState
    from commonroad.scenario.trajectory import Trajectory

    sc = Scenario(spec.dt, ScenarioID(country_id="ZAM", map_name="Cegt", map_id=1))
    cuts = np.linspace(0, spec.length, spec.pieces + 1)
    per = max(2, (spec.vertices - 1) // spec.pieces + 1)
    ids = {(k, p): 1000 + 100 * k + p for k in range(spec.lanes) for p in range(spec.pieces)}
    for k in range(spec.lanes):
        for p in range(spec.pieces):
            s = np.linspace(cuts[p], cuts[p + 1], per)
            c = centre(spec, k, s)
            left = centre(spec, k, s) + (centre(spec, k + 1, s) - c) * 0.5
            right = c - (centre(spec, k + 1, s) - c) * 0.5
            opposite = spec.opposite and k == 1
            if opposite:
                c, left, right = c[::-1], right[::-1], left[::-1]
            same = not (spec.opposite and (k == 1 or k + 1 == 1))
            succ = [ids[(k, p + 1)]] if p + 1 < spec.pieces else []
            pred = [ids[(k, p - 1)]] if p > 0 else []
            if opposite:
                succ, pred = pred, succ
            if spec.fork and k == 0 and p + 1 == spec.pieces:
                succ = [9001, 9002]
            sc.add_objects(Lanelet(
                left, c, right, ids[(k, p)], predecessor=pred, successor=succ,
                adjacent_left=ids[(k + 1, p)] if k + 1 < spec.lanes else None,
                adjacent_left_same_direction=same if k + 1 < spec.lanes else None,
                adjacent_right=ids[(k - 1, p)] if k > 0 else None,
                adjacent_right_same_direction=(not (spec.opposite and k in (1, 2)))
                if k > 0 else None))
    if spec.fork:
        end = spec.length
        for j, lid in enumerate((9001, 9002)):
            s = np.linspace(end, end + 50, 5)
            c = centre(spec, 0, s) + np.array([0, -4.0 * j])[None] * np.arange(5)[:, None] / 4
            sc.add_objects(Lanelet(c + [0, 1.75], c, c - [0, 1.75], lid,
                                   predecessor=[ids[(0, spec.pieces - 1)]]))
    for car in spec.cars:
        last = spec.steps if car.last is None else car.last
        steps = np.arange(car.first, last + 1)
        s = car.s0 + car.v * (steps - car.first) * spec.dt
        pts = centre(spec, car.lane, s)
        # the speed along the vehicle's own path: on a curve its lane is longer or shorter
        scale = 1.0 - car.lane * spec.width * spec.curvature
        h = heading_at(spec, s)
        shape = RectObstacleShape(width=car.width, length=car.length)
        init = InitialState(time_step=int(steps[0]), position=pts[0], orientation=float(h[0]),
                            velocity=car.v * scale, acceleration=0.0, yaw_rate=0.0,
                            slip_angle=0.0)
        states = [CustomState(time_step=int(t), position=p, orientation=float(o),
                              velocity=car.v * scale)
                  for t, p, o in zip(steps[1:], pts[1:], h[1:], strict=True)]
        pred = TrajectoryPrediction(Trajectory(int(steps[1]), states), shape) if states else None
        kind = ObstacleType(car.kind)
        sc.add_objects(DynamicObstacle(sc.generate_object_id(), kind, shape, init, pred))
    problems = PlanningProblemSet()
    if spec.ego is not None:
        lane, s, v = spec.ego
        p = centre(spec, int(lane), np.array([s]))[0]
        init = InitialState(time_step=0, position=p, orientation=float(heading_at(spec, s)),
                            velocity=Interval(v - 1.0, v + 1.0), acceleration=0.0,
                            yaw_rate=0.0, slip_angle=0.0)
        goal = GoalRegion([CustomState(time_step=Interval(spec.steps // 2, spec.steps),
                                       velocity=Interval(0.0, 40.0))])
        problems = PlanningProblemSet([PlanningProblem(sc.generate_object_id(), init, goal)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        CommonRoadFileWriter(sc, problems, author="cegt tests", affiliation="", source="cegt",
                             tags=set(), file_format=FileFormat.XML).write_to_file(
            str(path), OverwriteExistingFile.ALWAYS)
    return sc, problems


def traffic(n: int, steps: int, lanes: int = 3, seed: int = 0) -> Spec:
    """A straight scene of n vehicles over `steps` steps (the bench's 25 x 100)."""
    rng = np.random.default_rng(seed)
    cars = tuple(Car(lane=int(k % lanes), s0=float(20 + 30 * (k // lanes) + rng.uniform(0, 5)),
                     v=float(rng.uniform(20, 25))) for k in range(n))
    return Spec(lanes=lanes, length=1500.0, steps=steps, cars=cars, heading=-0.74)
