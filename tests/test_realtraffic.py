"""Real traffic (cegt.realtraffic, docs/real-traffic.md): CommonRoad scenes built with commonroad-io's
own API, mapped onto the road, replayed, compared and exported. CI installs the extra
cegt[commonroad]; these tests need it (the missing-extra case is simulated)."""

from __future__ import annotations

import sys

import numpy as np
import pandas as pd
import pytest

from cegt.cli import main
from cegt.realtraffic import extra
from cegt.realtraffic.compare import arrays
from cegt.realtraffic.export import export_run
from cegt.realtraffic.load import load_scene
from cegt.realtraffic.replay import scene_config, simulate_scene
from cegt.realtraffic.synthetic import Car, Spec, build, centre

CARS = (Car(0, 60.0, 20.0), Car(1, 40.0, 22.0), Car(0, 20.0, 19.0),
        Car(1, 5.0, 21.0, first=10, length=12.0, width=2.5, kind="truck"),
        Car(0, 120.0, 18.0, last=30))


def _scene(tmp_path, name="s.xml", **kw):
    spec = Spec(**{"cars": CARS, **kw})
    path = tmp_path / name
    build(spec, path)
    return spec, load_scene(path)


def _true_s(spec, scene):
    """Each of our vehicles' exact arc length at each step (NaN where absent)."""
    out = np.full(scene.tracks.present.shape, np.nan)
    ids = scene.tracks.mapping.commonroad_id.tolist()
    obstacles = sorted(scene.scenario.dynamic_obstacles, key=lambda o: o.obstacle_id)
    for car, obstacle in zip(spec.cars, obstacles, strict=True):
        k = ids.index(obstacle.obstacle_id)
        last = spec.steps if car.last is None else car.last
        steps = np.arange(car.first, last + 1)
        out[steps, k] = car.s0 + car.v * (steps - car.first) * spec.dt
    return out


@pytest.mark.parametrize("kw, bound", [({}, 1e-3), ({"heading": -0.74}, 1e-3),
                                       ({"curvature": 1 / 400.0, "length": 300.0}, 0.01)])
def test_full_replay_reproduces_the_recorded_positions(tmp_path, kw, bound):
    spec, scene = _scene(tmp_path, **kw)
    run = simulate_scene(scene, ["replay"], controlled="none")
    a = arrays(run.results.trajectories, "replay", scene.tracks.n_steps, scene.tracks.n_vehicles)
    truth = _true_s(spec, scene)
    assert (a["present"] == scene.tracks.present).all()
    assert (a["present"] == np.isfinite(truth)).all()
    m = a["present"]
    assert np.abs(a["x"][m] - scene.tracks.s[m]).max() == 0.0  # exactly the projection
    # and the true arc length, to the file's 4 decimals (curves: the polyline's chords too)
    assert np.abs(a["x"][m] - truth[m]).max() < min(bound, 0.1)
    assert np.abs(a["v"][m] - scene.tracks.v[m]).max() < 1e-9
    assert (a["lane"][m] == scene.tracks.lane[m]).all()


def test_mapping_lanes_numbering_chains_and_sizes(tmp_path):
    spec, scene = _scene(tmp_path, lanes=3, pieces=4, dt=0.2, steps=40,
                         ego=(2, 80.0, 15.0))
    road, tr = scene.road, scene.tracks
    assert road.n_lanes == 3 and np.allclose(road.offsets, [0, 3.5, 7.0], atol=1e-6)
    assert road.lane_width == pytest.approx(3.5)
    assert road.length == pytest.approx(spec.length, rel=1e-6)  # four lanelets joined
    assert len(road.reference_ids) == 4
    assert tr.dt == 0.2 and tr.n_steps == 40
    # 1 = front-most at t = 0: the ego at 80 m is behind the car at 120 m and ahead of 60 m.
    m = tr.mapping
    assert list(m.role) == ["obstacle", "ego", "obstacle", "obstacle", "obstacle", "obstacle"]
    assert tr.s[0, 1] == pytest.approx(80.0) and tr.lane[0, 1] == 2
    assert tr.v[0, 1] == pytest.approx(15.0)  # interval 14..16 -> midpoint
    truck = m[m.type == "truck"].iloc[0]
    assert truck.length == 12.0 and truck.width == 2.5 and truck.first_step == 10
    assert truck.vehicle == 6  # the late entrant comes last
    late = truck.vehicle - 1
    assert not tr.present[:10, late].any() and tr.present[10:, late].all()
    config = scene_config(scene)
    assert config.dynamics.dt == 0.2 and config.n_steps == 40 and config.road.n_lanes == 3


def test_late_entry_exit_and_absent_vehicles_touch_no_one(tmp_path):
    _, scene = _scene(tmp_path)
    run = simulate_scene(scene, ["cegt", "idm"], controlled="all")
    t = run.results.trajectories
    for policy in ("cegt", "idm"):
        d = t[t.policy == policy]
        absent = d[~d.present]
        assert (absent.lane >= scene.road.n_lanes).all() and (absent.x < -1e5).all()
        assert not absent.in_collision.any()
        truck = d[d.vehicle == 5].sort_values("step")  # the late entrant comes last
        assert not truck.present.iloc[:10].any() and truck.present.iloc[10]
        assert truck.x.iloc[10] == pytest.approx(scene.tracks.s[10, 4])
        assert truck.v.iloc[10] == pytest.approx(scene.tracks.v[10, 4])
        assert np.isfinite(d.x).all() and np.isfinite(d.v).all()
    # Driven vehicles move by the engine: not the recording.
    a = arrays(t, "cegt", scene.tracks.n_steps, scene.tracks.n_vehicles)
    assert np.nanmax(np.abs(a["x"] - scene.tracks.s)[a["present"] & scene.tracks.present]) > 0.5


def test_mixed_ego_policy_among_replayed_humans(tmp_path):
    _, scene = _scene(tmp_path, ego=(1, 80.0, 15.0))
    run = simulate_scene(scene, ["cegt"], controlled="ego", background="replay")
    assert run.drivers["cegt"] == ["replay", "cegt", "replay", "replay", "replay", "replay"]
    a = arrays(run.results.trajectories, "cegt", scene.tracks.n_steps, scene.tracks.n_vehicles)
    rec = scene.tracks
    others = rec.present.copy()
    others[:, 1] = False
    assert np.abs(a["x"][others] - rec.s[others]).max() == 0.0
    assert a["present"][:, 1].all()  # the ego drives the whole scene
    idm = simulate_scene(scene, ["cegt"], controlled="ego", background="idm")
    assert idm.drivers["cegt"].count("idm") == 5


def test_round_trip_import_replay_export_import(tmp_path):
    _, scene = _scene(tmp_path, heading=-0.74, ego=(0, 90.0, 15.0))
    run = simulate_scene(scene, ["replay"], controlled="none")
    out = export_run(scene, run.results.trajectories, "replay", tmp_path / "back.xml",
                     run.results.config.road.lane_width)
    again = load_scene(out)
    a = arrays(run.results.trajectories, "replay", scene.tracks.n_steps, scene.tracks.n_vehicles)
    b = again.tracks
    assert (b.present == a["present"]).all()  # the ego, driven by IDM, is an obstacle now
    m = b.present
    assert np.abs(b.s[m] - a["x"][m]).max() < 1e-3  # the writer's 4 decimals
    assert np.abs(b.v[m] - a["v"][m]).max() < 1e-3
    assert (b.lane[m] == a["lane"][m]).all()
    assert list(b.mapping.length) == list(scene.tracks.mapping.length)


def test_compare_human_writes_table_figures_and_page(tmp_path):
    spec = Spec(cars=CARS, steps=30)
    build(spec, tmp_path / "a.xml")
    build(Spec(cars=CARS[:3], steps=20, heading=-0.74), tmp_path / "b.xml")
    out = tmp_path / "cmp"
    assert main(["compare-human", str(tmp_path / "a.xml"), str(tmp_path / "b.xml"),
                 "--policy", "cegt,idm", "--out", str(out), "--quiet"]) == 0
    table = pd.read_csv(out / "comparison.csv")
    assert list(table.policy[:3]) == ["human", "cegt", "idm"]
    assert (table.scene == "total").sum() == 3
    human = table[table.policy == "human"]
    assert (human.speed_rmse == 0).all() and (human.spacing_rmse == 0).all()
    assert (table[table.policy == "cegt"].speed_rmse > 0).all()
    html = (out / "compare-human.html").read_text()
    assert html.index("Summary") < html.index("Every scene") and "data:image/png" in html
    for name in ("comparison.md", "per_vehicle.csv", "figures/distributions.png", "run.json",
                 "manifest.json", "configs/ZAM_Cegt-1-a.toml", "mapping/ZAM_Cegt-1-b.csv"):
        assert (out / name).is_file(), name


def test_simulate_and_import_commands(tmp_path, capsys):
    build(Spec(cars=CARS, steps=20, ego=(0, 90.0, 15.0)), tmp_path / "s.xml")
    out = tmp_path / "run"
    assert main(["simulate", "--scenario", str(tmp_path / "s.xml"), "--policy", "cegt,replay",
                 "--out", str(out), "--quiet"]) == 0
    for name in ("config.toml", "trajectories.parquet", "mapping.csv", "scene.json"):
        assert (out / name).is_file()
    traj = pd.read_parquet(out / "trajectories.parquet")
    assert "present" in traj and set(traj.policy) == {"cegt", "replay"}
    preset = tmp_path / "p.toml"
    assert main(["import", str(tmp_path / "s.xml"), "--out", str(preset)]) == 0
    assert "[commonroad]" in preset.read_text()
    assert main(["simulate", "--scenario", str(preset), "--policy", "idm", "--out",
                 str(tmp_path / "run2"), "--quiet"]) == 0


def _bad(tmp_path, capsys, argv, text):
    out = tmp_path / "never"
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and text in err, err
    assert not out.exists()


def test_bad_inputs_are_one_line_exit_2_nothing_written(tmp_path, capsys, monkeypatch):
    bad = tmp_path / "bad.xml"
    bad.write_text('<commonRoad commonRoadVersion="2020a" timeStepSize="0.1"><lanelet id="1">')
    _bad(tmp_path, capsys, ["simulate", "--scenario", str(bad)], "not a readable CommonRoad")
    _bad(tmp_path, capsys, ["compare-human", str(bad)], "not a readable CommonRoad")
    _bad(tmp_path, capsys, ["simulate", "--scenario", str(tmp_path / "none.xml")], "no such")
    build(Spec(cars=()), tmp_path / "empty.xml")
    _bad(tmp_path, capsys, ["simulate", "--scenario", str(tmp_path / "empty.xml")],
         "no road vehicles")
    build(Spec(cars=CARS, fork=True), tmp_path / "fork.xml")
    _bad(tmp_path, capsys, ["compare-human", str(tmp_path / "fork.xml")], "forks into")
    build(Spec(cars=CARS[:1], opposite=True), tmp_path / "opp.xml")
    _bad(tmp_path, capsys, ["simulate", "--scenario", str(tmp_path / "opp.xml")],
         "opposite traffic")
    build(Spec(cars=CARS), tmp_path / "ok.xml")
    _bad(tmp_path, capsys, ["simulate", "--scenario", str(tmp_path / "ok.xml"), "--controlled",
                            "ego"], "no planning problem")
    _bad(tmp_path, capsys, ["simulate", "--scenario", str(tmp_path / "ok.xml"), "--controlled",
                            "9"], "vehicle numbers")
    _bad(tmp_path, capsys, ["simulate", "--scenario", str(tmp_path / "ok.xml"), "--policy",
                            "nope"], "nope")
    monkeypatch.setitem(sys.modules, "commonroad", None)  # the extra not installed
    assert not extra.available()
    _bad(tmp_path, capsys, ["simulate", "--scenario", str(tmp_path / "ok.xml")],
         "cegt[commonroad]")
    _bad(tmp_path, capsys, ["compare-human", str(tmp_path / "ok.xml")], "cegt[commonroad]")


def test_an_intersection_is_refused(tmp_path):
    from commonroad.scenario.intersection import Intersection

    _, scene = _scene(tmp_path)
    network = scene.scenario.lanelet_network
    network.add_intersection(Intersection(77, []))
    from cegt.realtraffic.extra import SceneError
    from cegt.realtraffic.scene import map_network

    with pytest.raises(SceneError, match="intersection"):
        map_network(network, "x.xml")


SCENE_2018B = """<?xml version="1.0" encoding="UTF-8"?>
<commonRoad timeStepSize="0.1" commonRoadVersion="2018b" author="cegt" affiliation=""
 source="cegt tests" benchmarkID="ZAM_Old-1_1_T-1" date="2024-01-01" tags="highway">
  <lanelet id="1">
    <leftBound><point><x>0</x><y>1.75</y></point><point><x>200</x><y>1.75</y></point></leftBound>
    <rightBound><point><x>0</x><y>-1.75</y></point><point><x>200</x><y>-1.75</y></point>
    </rightBound>
  </lanelet>
  <obstacle id="2"><role>dynamic</role><type>car</type>
    <shape><rectangle><length>4.5</length><width>1.8</width></rectangle></shape>
    <initialState><position><point><x>10</x><y>0</y></point></position>
      <orientation><exact>0</exact></orientation><time><exact>0</exact></time>
      <velocity><exact>20</exact></velocity></initialState>
    <trajectory>
      <state><position><point><x>12</x><y>0</y></point></position>
        <orientation><exact>0</exact></orientation><time><exact>1</exact></time>
        <velocity><exact>20</exact></velocity></state>
      <state><position><point><x>14</x><y>0</y></point></position>
        <orientation><exact>0</exact></orientation><time><exact>2</exact></time>
        <velocity><exact>20</exact></velocity></state>
    </trajectory>
  </obstacle>
</commonRoad>
"""


def test_a_2018b_file_loads(tmp_path):
    path = tmp_path / "old.xml"
    path.write_text(SCENE_2018B)
    scene = load_scene(path)
    assert scene.version == "2018b"
    assert scene.tracks.n_steps == 2 and np.allclose(scene.tracks.s[:, 0], [10, 12, 14])


def test_centre_geometry_is_what_the_scenes_say():
    spec = Spec(curvature=1 / 100.0)
    p = centre(spec, 0, np.array([0.0, np.pi * 50]))  # a quarter circle of radius 100
    assert np.allclose(p, [[0, 0], [100, 100]], atol=1e-9)
