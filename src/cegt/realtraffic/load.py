"""Reading a CommonRoad XML file (2018b or 2020a) through commonroad-io into a `Scene`.

commonroad-io's own reader parses the file; nothing here reads XML. Every failure is one
SceneError naming the file: missing, unreadable, malformed, a version the installed reader does
not take, not a highway, no vehicles, the extra not installed.
"""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass
from pathlib import Path

from .extra import SceneError, require
from .scene import Road, map_network
from .vehicles import Tracks, read_tracks


@dataclass(frozen=True)
class Scene:
    """One recorded scene: where it came from, the mapped road and the recorded tracks."""

    path: Path
    benchmark_id: str
    sha256: str
    scenario: object  # commonroad.scenario.scenario.Scenario
    problems: object  # commonroad.planning.planning_problem.PlanningProblemSet
    road: Road
    tracks: Tracks
    version: str  # the file's commonRoadVersion, as commonroad-io read it

    @property
    def name(self) -> str:
        return self.benchmark_id or self.path.stem


def _one_line(err: BaseException) -> str:
    return " ".join(f"{err.__class__.__name__}: {err}".split())[:200]


def read_file(path: str | Path):
    """(scenario, planning problems, the file's CommonRoad version) of a CommonRoad XML file,
    read by commonroad-io."""
    path = Path(path)
    where = str(path)
    require(where)
    if not path.is_file():
        raise SceneError(f"{where}: no such CommonRoad file")
    from commonroad.common.file_reader import CommonRoadFileReader

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # commonroad-io warns about defaults it fills in
            reader = CommonRoadFileReader(str(path))
            scenario, problems = reader.open()
    except AssertionError as err:  # the reader asserts the version it supports
        raise SceneError(f"{where}: not readable by the installed commonroad-io "
                         f"({' '.join(str(err).split())[:200]})") from None
    except Exception as err:  # a ParseError of malformed XML, a missing element, ...
        raise SceneError(f"{where}: not a readable CommonRoad XML file ({_one_line(err)})") \
            from None
    version = getattr(reader.file_reader, "_commonroad_version", None) or "unknown"
    return scenario, problems, str(version)


def load_scene(path: str | Path) -> Scene:
    """The scene of a CommonRoad file: its road mapped (`scene.map_network`) and its vehicles'
    tracks (`vehicles.read_tracks`)."""
    path = Path(path)
    scenario, problems, version = read_file(path)
    where = str(path)
    road = map_network(scenario.lanelet_network, where)
    tracks = read_tracks(scenario, problems, road, where)
    data = path.read_bytes()
    return Scene(path=path, benchmark_id=str(scenario.scenario_id), sha256=hashlib.sha256(data)
                 .hexdigest(), scenario=scenario, problems=problems, road=road, tracks=tracks,
                 version=version)
