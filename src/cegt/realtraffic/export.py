"""A simulated run written as a CommonRoad scenario (docs/real-traffic.md), through commonroad-io's
own writer: the source's lanelet network, every vehicle a dynamic obstacle with its own shape and
a trajectory over the steps it is present, no planning problem (the ego is an obstacle too).

A state's position is the road point at (x, lateral offset of the engine's y: lane offsets, in
between during a lane change), its orientation the road's heading there plus the lane change's
angle atan(vy / v), its velocity v. Reading the file back (`load.load_scene`) gives the same
arc length, lane and speed to the writer's precision (`DECIMALS` decimals: 0.1 mm, 0.1 mm/s).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from .extra import SceneError, require
from .load import Scene

DECIMALS = 4  # decimals the writer keeps (commonroad-io's default precision)


def _obstacle_id(used: set[int], wanted: int) -> int:
    k = int(wanted)
    while k in used:
        k += 1
    used.add(k)
    return k


def export_run(scene: Scene, trajectories: pd.DataFrame, policy: str, path: str | Path,
               engine_width: float, run: int = 0) -> Path:
    """Write the run `run` of `policy` (rows of a scene run's trajectories, with `present`) as a
    CommonRoad 2020a XML file at `path`."""
    require(str(path))
    from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile
    from commonroad.common.util import FileFormat
    from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape
    from commonroad.planning.planning_problem import PlanningProblemSet
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.scenario import Scenario
    from commonroad.scenario.state import CustomState, InitialState
    from commonroad.scenario.trajectory import Trajectory

    d = trajectories[(trajectories.policy == policy) & (trajectories.run == run)]
    if d.empty:
        raise SceneError(f"policy {policy!r}, run {run}: not in these trajectories")
    if "present" not in d.columns:
        raise SceneError("the trajectories lack the `present` column (not a scene run)")
    source = scene.scenario
    out = Scenario(source.dt, scenario_id=source.scenario_id)
    out.add_objects(source.lanelet_network)
    mapping = scene.tracks.mapping.set_index("vehicle")
    used = {ll.lanelet_id for ll in source.lanelet_network.lanelets}
    kinds = {t.value: t for t in ObstacleType}
    for vehicle, rows in d[d.present].groupby("vehicle", sort=True):
        rows = rows.sort_values("step")
        offset = scene.road.lateral(rows.y.to_numpy(), engine_width)
        points, road_heading = scene.road.world(rows.x.to_numpy(), offset)
        v = rows.v.to_numpy()
        with np.errstate(divide="ignore", invalid="ignore"):
            turn = np.where(np.abs(v) > 1e-9, np.arctan(rows.vy.to_numpy() / v), 0.0)
        heading = np.angle(np.exp(1j * (road_heading + turn)))
        steps = rows.step.to_numpy()
        info = mapping.loc[vehicle]
        shape = RectObstacleShape(width=float(info.width), length=float(info.length))
        first = InitialState(time_step=int(steps[0]), position=points[0],
                             orientation=float(heading[0]), velocity=float(v[0]),
                             acceleration=0.0, yaw_rate=0.0, slip_angle=0.0)
        states = [CustomState(time_step=int(t), position=p, orientation=float(h),
                              velocity=float(s))
                  for t, p, h, s in zip(steps[1:], points[1:], heading[1:], v[1:], strict=True)]
        prediction = (TrajectoryPrediction(Trajectory(int(steps[1]), states), shape)
                      if states else None)
        kind = kinds.get(str(info.type), ObstacleType.CAR)
        wanted = _obstacle_id(used, info.commonroad_id)
        try:  # keep the CommonRoad id where the scenario has not used it (the ego's may be)
            out.add_objects(DynamicObstacle(wanted, kind, shape, first, prediction))
        except ValueError:
            fresh = out.generate_object_id()
            used.add(fresh)
            out.add_objects(DynamicObstacle(fresh, kind, shape, first, prediction))
    path = Path(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        CommonRoadFileWriter(out, PlanningProblemSet(), author="cegt", affiliation="",
                             source=f"cegt.realtraffic export of {scene.path.name} ({policy})",
                             tags=set(), decimal_precision=DECIMALS,
                             file_format=FileFormat.XML).write_to_file(
            str(path), OverwriteExistingFile.ALWAYS)
    return path
