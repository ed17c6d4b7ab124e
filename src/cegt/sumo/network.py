"""The scenario as SUMO input: a straight road per run (plain XML through netconvert) and routes.

Every run of a batch gets its own straight one-way road, the roads stacked `PITCH` metres apart so
that runs never interact. Network coordinates equal the engine's: x along the road (netconvert's
normalisation is switched off) and the centre of lane j of road k at y = k * PITCH + j * lane_width,
so an engine lateral position y maps to k * PITCH + y. A road starts behind the rearmost initial
vehicle and is long enough for a vehicle at `dynamics.v_max` to stay on it for the whole run; its
extent depends on its own run only, so a run's SUMO positions (and rounding) do not depend on which
runs share the simulation.

A road is one edge `road<k>` with `road.n_lanes` lanes when SUMO's own drivers change lanes, and
one single-lane edge `road<k>_<j>` per lane when the engine's policies drive (`lane_edges`). The
lanes lie at the same coordinates either way; with the engine driving, SUMO makes no lane change of
its own (the bridge moves lane changers with moveToXY), and on single-lane edges SUMO's lane
changer has nothing to examine, which halves the cost of a SUMO step (docs/sumo.md, Throughput).

Vehicles are inserted exactly at the engine's initial state (docs/model.md D13, `cegt.state.initial_state`):
`depart="0"`, explicit `departPos` (SUMO's position is the front bumper: x + length / 2),
`departSpeed` and `departLane`, and `insertionChecks="none"` so that SUMO never moves or delays one.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from ..config import Config
from .extra import SumoError

PITCH_MARGIN = 50.0  # m of empty space between the roads of two runs
REAR_MARGIN = 20.0  # m of road behind the rearmost vehicle's back bumper
FRONT_MARGIN = 100.0  # m of road ahead of the farthest point a vehicle can reach

# SUMO-driven baselines: SUMO's own car-following models on the same inserted vehicles.
DRIVERS = ("sumo-krauss", "sumo-idm")


@dataclass(frozen=True)
class Layout:
    """Where the roads of a batch lie in SUMO's network coordinates (m)."""

    n_lanes: int
    lane_width: float
    x_start: tuple[float, ...]  # per road
    x_end: tuple[float, ...]
    pitch: float
    lane_edges: bool = False  # one single-lane edge per lane (engine policies), else one edge

    @property
    def n_roads(self) -> int:
        return len(self.x_start)

    def edge(self, k: int, lane: int = 0) -> str:
        """The edge holding lane `lane` of road k."""
        return f"road{k}_{lane}" if self.lane_edges else f"road{k}"

    def lane_index(self, lane: int) -> int:
        """SUMO's index of lane `lane` within its edge."""
        return 0 if self.lane_edges else lane

    def y0(self, k: int) -> float:
        """y of the centre of lane 0 of road k."""
        return k * self.pitch


def layout(config: Config, x0: np.ndarray, lane_edges: bool = False) -> Layout:
    """The roads for initial centres x0 (runs, vehicles), long enough for the whole run."""
    veh, dyn, road = config.vehicles, config.dynamics, config.road
    reach = dyn.v_max * dyn.duration
    x_start = tuple(float(math.floor(v - veh.length - REAR_MARGIN)) for v in x0.min(axis=1))
    x_end = tuple(float(math.ceil(v + veh.length + reach + FRONT_MARGIN)) for v in x0.max(axis=1))
    pitch = math.ceil(road.n_lanes * road.lane_width + PITCH_MARGIN)
    return Layout(n_lanes=road.n_lanes, lane_width=road.lane_width, x_start=x_start, x_end=x_end,
                  pitch=float(pitch), lane_edges=lane_edges)


def vehicle_ids(n_runs: int, n_vehicles: int) -> list[str]:
    """IDs 'r<row>.<av>' zero-padded, so that SUMO's sorted order is (run row, AV) row-major."""
    wr, wv = len(str(max(n_runs - 1, 0))), len(str(n_vehicles))
    return [f"r{k:0{wr}d}.{i + 1:0{wv}d}" for k in range(n_runs) for i in range(n_vehicles)]


def _num(value: float) -> str:
    """A float written so that SUMO reads back exactly the same double."""
    return repr(float(value))


def write_plain(lay: Layout, folder: Path, speed: float) -> tuple[Path, Path]:
    """nodes.nod.xml and edges.edg.xml of the straight roads (SUMO plain XML), lane speed in m/s."""
    nodes = ["<nodes>"]
    edges = ["<edges>"]
    # spreadType center: an edge's lanes lie around its line, lane 0 lowest (the right-hand side).
    groups = [(j, 1) for j in range(lay.n_lanes)] if lay.lane_edges else [(0, lay.n_lanes)]
    for k in range(lay.n_roads):
        for first, count in groups:
            y = lay.y0(k) + (first + (count - 1) / 2) * lay.lane_width
            a, b = f"a{k}_{first}", f"b{k}_{first}"
            for node, x in ((a, lay.x_start[k]), (b, lay.x_end[k])):
                nodes.append(f'    <node id="{node}" x="{_num(x)}" y="{_num(y)}"/>')
            edges.append(f'    <edge id="{lay.edge(k, first)}" from="{a}" to="{b}" numLanes="{count}" '
                         f'width={quoteattr(_num(lay.lane_width))} speed={quoteattr(_num(speed))} '
                         f'spreadType="center"/>')
    nodes.append("</nodes>")
    edges.append("</edges>")
    node_file, edge_file = folder / "nodes.nod.xml", folder / "edges.edg.xml"
    write_input(node_file, "\n".join(nodes) + "\n")
    write_input(edge_file, "\n".join(edges) + "\n")
    return node_file, edge_file


def write_input(path: Path, text: str) -> None:
    """One of SUMO's input files, written plainly (no fsync, no rename, unlike the results'
    files): every run writes it anew right before netconvert or SUMO reads it, and a folder is
    complete only once its manifest is written; four fsyncs a run were a tenth of a small run."""
    path.write_text(text, encoding="utf-8")


def build_network(config: Config, lay: Layout, folder: Path, sumo_home: str,
                  built: dict[tuple[str, str], Path] | None = None) -> Path:
    """Write the plain XML and run netconvert; SumoError with netconvert's message on failure.

    `built` maps the plain XML of networks built before (nodes, edges) to their file: a network
    met again is copied instead of rebuilt (netconvert takes 0.1-0.3 s to start), so that the
    policies of one `simulate_sumo` call, which drive on the same roads, build each road once. The
    copy's header comment still names the input files of the folder it was first built in.
    """
    return build_networks(config, [(lay, folder)], sumo_home, built)[0]


def build_networks(config: Config, jobs: list[tuple[Layout, Path]], sumo_home: str,
                   built: dict[tuple[str, str], Path] | None = None,
                   workers: int | None = None) -> list[Path]:
    """`build_network` for each (layout, folder) of `jobs`, the netconverts of distinct networks
    run side by side (at most `workers` at once; default: the CPUs this process may use).

    A netconvert is mostly its own start-up, so SUMO's drivers, which need one road per run
    (one simulation each), had one start-up after another; their networks are built together
    before the runs. Each network is the same file as when built alone.
    """
    built = {} if built is None else built
    wanted, todo = [], {}
    for lay, folder in jobs:
        folder.mkdir(parents=True, exist_ok=True)
        # The lane speed limit is v_max: SUMO's own drivers then aim for the same top speed.
        node_file, edge_file = write_plain(lay, folder, max(config.dynamics.v_max, 0.1))
        net = folder / "net.net.xml"
        key = (node_file.read_text(encoding="utf-8"), edge_file.read_text(encoding="utf-8"))
        wanted.append((key, net))
        if not (key in built and built[key].is_file()) and key not in todo:
            todo[key] = (node_file, edge_file, net)
    if todo:
        if not workers:
            affinity = getattr(os, "sched_getaffinity", None)  # (Linux only)
            workers = len(affinity(0)) if affinity else os.cpu_count() or 1
        with ThreadPoolExecutor(max_workers=max(1, min(workers, len(todo)))) as pool:
            failures = [f for f in pool.map(lambda job: _netconvert(sumo_home, *job),
                                            todo.values()) if f]
        if failures:
            raise SumoError(failures[0])
        built.update({key: net for key, (_, _, net) in todo.items()})
    for key, net in wanted:
        if built[key] != net:
            shutil.copyfile(built[key], net)
    return [net for _, net in wanted]


def _netconvert(sumo_home: str, node_file: Path, edge_file: Path, net: Path) -> str | None:
    """Run netconvert on one road's plain XML; None, or the failure as one line.

    Without XML validation (the plain XML is ours): the same network, 0.2 s sooner.
    """
    exe = Path(sumo_home) / "bin" / "netconvert"
    cmd = [str(exe), "--node-files", str(node_file), "--edge-files", str(edge_file),
           "--output-file", str(net), "--offset.disable-normalization", "true",
           "--no-turnarounds", "true", "--precision", "6", "--no-warnings", "true",
           "--xml-validation", "never"]
    env = dict(os.environ, SUMO_HOME=sumo_home)
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    except (OSError, subprocess.TimeoutExpired) as err:
        return f"netconvert could not run ({exe}): {err}"
    if done.returncode != 0 or not net.is_file():
        lines = [ln.strip() for ln in (done.stderr + done.stdout).splitlines() if ln.strip()]
        errors = [ln.removeprefix("Error:").strip() for ln in lines if ln.startswith("Error")]
        detail = "; ".join(errors) or (lines[-1] if lines else "no output")
        return f"netconvert failed (exit {done.returncode}): {detail}"
    return None


# ---------------------------------------------------------------- vehicle types and routes


def vtype(config: Config, mode: str) -> dict[str, str]:
    """Attributes of the vehicle type for `mode`: an engine policy, or one of DRIVERS.

    Engine policies command speeds through TraCI with every check off, so the type must not limit
    them: huge acceleration and deceleration bounds, minGap 0, tau = dt, no driver imperfection, and
    a top speed above v_max. SUMO's own drivers keep their usual parameters: Krauss with SUMO's
    defaults, IDM with the configuration's [idm] parameters (Treiber's highway values, as the
    engine's IDM baseline uses), both limited to v_max by the lane speed.
    """
    veh, dyn = config.vehicles, config.dynamics
    common = {"length": _num(veh.length), "width": _num(veh.width)}
    if mode == "sumo-krauss":
        return {"id": "krauss", "carFollowModel": "Krauss", **common,
                "maxSpeed": _num(max(dyn.v_max, 0.1))}
    if mode == "sumo-idm":
        idm = config.idm
        return {"id": "idm", "carFollowModel": "IDM", **common,
                "accel": _num(idm.max_acceleration), "decel": _num(idm.comfortable_braking),
                "tau": _num(idm.time_headway), "minGap": _num(idm.min_gap),
                "delta": _num(idm.delta), "maxSpeed": _num(max(min(idm.desired_speed,
                                                                    dyn.v_max), 0.1))}
    big = "10000"
    return {"id": "commanded", "carFollowModel": "Krauss", **common, "minGap": "0",
            "accel": big, "decel": big, "emergencyDecel": big, "apparentDecel": big,
            "tau": _num(dyn.dt), "sigma": "0", "speedFactor": "1", "speedDev": "0",
            "maxSpeed": _num(dyn.v_max + 1.0), "maxSpeedLat": big, "lcAccelLat": big}


def write_routes(config: Config, lay: Layout, ids: list[str], x0: np.ndarray, v0: np.ndarray,
                 lane0: np.ndarray, mode: str, folder: Path) -> Path:
    """routes.rou.xml: the vehicle type, one route per road and every vehicle at its start."""
    typ = vtype(config, mode)
    attrs = " ".join(f"{k}={quoteattr(v)}" for k, v in typ.items())
    lines = ["<routes>", f"    <vType {attrs}/>"]
    for k in range(lay.n_roads):
        for j in range(lay.n_lanes if lay.lane_edges else 1):
            lines.append(f'    <route id="route{k}_{j}" edges="{lay.edge(k, j)}"/>')
    half = config.vehicles.length / 2
    b, n = x0.shape
    for k in range(b):
        for i in range(n):
            pos = x0[k, i] + half - lay.x_start[k]
            lane = int(lane0[k, i])
            route = f"route{k}_{lane if lay.lane_edges else 0}"
            lines.append(
                f'    <vehicle id="{ids[k * n + i]}" type="{typ["id"]}" route="{route}" '
                f'depart="0" departPos="{_num(pos)}" departSpeed="{_num(v0[k, i])}" '
                f'departLane="{lay.lane_index(lane)}" insertionChecks="none"/>')
    lines.append("</routes>")
    path = folder / "routes.rou.xml"
    write_input(path, "\n".join(lines) + "\n")
    return path
