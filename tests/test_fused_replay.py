"""A recorded scene on the compiled step (fused.Replay, Drive.REPLAY) gives the bits of the numpy
step with the Replayer's hooks (realtraffic/replay.py): the same four tables, trajectories and
presence, for a full replay, replayed humans beside policy and IDM vehicles, and every vehicle
driven; with late entries, exits, a recorded lane change and driven vehicles leaving the road."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from cegt import fused, kernels
from cegt.realtraffic.compare import arrays
from cegt.realtraffic.load import load_scene
from cegt.realtraffic.replay import Replayer, parked_speeds, scene_config, simulate_scene
from cegt.realtraffic.synthetic import Car, Spec, build, traffic

pytestmark = pytest.mark.skipif(kernels.numba is None, reason="numba is not installed")

CARS = (Car(0, 60.0, 20.0), Car(1, 40.0, 22.0), Car(0, 20.0, 19.0),
        Car(1, 5.0, 21.0, first=10, length=12.0, width=2.5, kind="truck"),
        Car(0, 120.0, 18.0, last=30))


def _scene(tmp_path, spec: Spec):
    path = tmp_path / "s.xml"
    build(spec, path)
    return load_scene(path)


def _with_lane_change(scene):
    """The scene with vehicle 4 (lane 1) recorded in lane 0 from step 20 on."""
    tr = scene.tracks
    k = 3
    assert tr.present[:, k].all() and (tr.lane[:, k] == 1).all()
    lane = tr.lane.copy()
    lane[20:, k] = 0
    return dataclasses.replace(scene, tracks=dataclasses.replace(tr, lane=lane))


SCENES = {
    "ego": lambda tmp: _scene(tmp, Spec(cars=CARS, ego=(1, 80.0, 15.0))),
    "lane change": lambda tmp: _with_lane_change(_scene(tmp, Spec(cars=CARS,
                                                                   ego=(1, 80.0, 15.0)))),
    "short road": lambda tmp: _scene(tmp, Spec(cars=CARS, length=150.0, steps=80,
                                               ego=(0, 100.0, 30.0))),
}
RUNS = [  # (policies, controlled, background)
    (["replay"], "none", "replay"),  # the full replay (the ego, unrecorded, by IDM)
    (["cegt", "egt"], "share:0.5", "replay"),  # replayed humans, the policy and the IDM ego
    (["cegt"], "ego", "idm"),  # the policy among IDM/MOBIL
    (["cegt", "idm", "nash"], "all", "replay"),  # every vehicle driven
]


def _equal(a, b) -> None:
    for name in ("trajectories", "steps", "runs", "vehicles"):
        pd.testing.assert_frame_equal(getattr(a.results, name), getattr(b.results, name),
                                      check_exact=True)


@pytest.fixture
def loops(monkeypatch):
    """The fused.Loop objects made while the fixture is active (the compiled path taken)."""
    made = []

    class Spy(fused.Loop):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(fused, "Loop", Spy)
    return made


@pytest.mark.parametrize("which", sorted(SCENES))
@pytest.mark.parametrize(("policies", "controlled", "background"), RUNS)
def test_a_scene_takes_the_compiled_step_bit_for_bit(tmp_path, engine_paths, loops, which,
                                                     policies, controlled, background):
    scene = SCENES[which](tmp_path)
    numpy_run, compiled = engine_paths.both(simulate_scene, scene, policies, controlled,
                                            background)
    assert len(loops) == len(policies) and all(loop.work.replay.on for loop in loops)
    _equal(numpy_run, compiled)
    t = compiled.results.trajectories
    assert t.present.any() and not t.present.all()  # absent vehicles are in the comparison
    # No vehicle on the road heads for a lane beyond it (an entering one once aimed at its
    # parking lane), and only driven vehicles (none here is a lane changer) change lanes.
    assert (t.target_lane[t.present] < scene.road.n_lanes).all()
    assert (t.lane_changes[t.present & (t.driver != "replay")] == 0).all()
    if which == "lane change" and background == "replay" and controlled == "none":
        d = t[(t.vehicle == 4) & (t.step >= 20)]
        assert (d.lane == 0).all() and (d.lane_changes == 1).all()
    if which == "short road" and controlled == "all":  # driven vehicles leave at the end
        a = arrays(t, "idm", scene.tracks.n_steps, scene.tracks.n_vehicles)
        assert (scene.tracks.present & ~a["present"]).any()


def test_the_bench_scene_with_every_vehicle_driven(tmp_path, engine_paths, loops):
    scene = _scene(tmp_path, traffic(25, 100))
    a, b = engine_paths.both(simulate_scene, scene, ["cegt"], "all")
    assert len(loops) == 1
    _equal(a, b)


def test_parked_speeds_are_numpys_mean_of_the_present(tmp_path):
    scene = _scene(tmp_path, Spec(cars=CARS, ego=(1, 80.0, 15.0)))
    tr = scene.tracks
    hooks = Replayer(tr, np.ones(tr.n_vehicles, bool), tr.dt, 400.0, 2)
    rng = np.random.default_rng(3)
    v = np.where(tr.present, rng.uniform(0, 40, tr.present.shape), np.nan)
    present = tr.present.copy()
    present[7] = False  # a step without anyone
    got = parked_speeds(v, present)
    assert got[7] == 0.0
    for t in range(len(v)):
        expect = float(v[t][present[t]].mean()) if present[t].any() else 0.0
        assert got[t] == expect  # bit for bit
    assert hooks.compiled().parked_v.tolist() == [hooks._parked_speed(t)
                                                  for t in range(tr.n_steps + 1)]


@pytest.mark.parametrize("policy", ["cegt", "idm"])
def test_driven_lane_changers_change_lanes_replayed_ones_keep_their_recording(
        tmp_path, engine_paths, loops, policy):
    # 1: lane 1 far ahead; 2: lane 0; 3: lane 0, enters at step 10. 15 s: a change lasts 5 s.
    cars = (Car(0, 60.0, 20.0), Car(1, 200.0, 20.0), Car(0, 10.0, 20.0, first=10))
    scene = _scene(tmp_path, Spec(cars=cars, steps=150, length=600.0))
    base = scene_config(scene)
    config = base.replace(vehicles=dataclasses.replace(base.vehicles, lane_changers=(2, 3),
                                                       target_lanes=(1, 1)))
    for controlled in ("all", "none"):
        a, b = engine_paths.both(simulate_scene, scene, [policy], controlled, "replay", config)
        _equal(a, b)
        d = b.results.trajectories.set_index(["step", "vehicle"])
        if controlled == "all":  # driven: 2 and 3 change to lane 1 (3 after its entry), not 1
            assert d.lane[150, 2] == 1 and d.lane_changes[150, 2] == 1
            assert not d.present[9, 3] and d.lane_changes[9, 3] == 0 and d.lane[10, 3] == 0
            assert d.lane[150, 3] == 1 and d.lane_changes[150, 3] == 1
            assert (d.lane_changes.xs(1, level="vehicle") == 0).all()
        else:  # replayed: the recorded lanes
            rec = b.results.trajectories
            rec = rec[rec.present]
            lanes = scene.tracks.lane[rec.step, rec.vehicle - 1]
            assert (rec.lane.to_numpy() == lanes).all() and (rec.lane_changes == 0).all()
