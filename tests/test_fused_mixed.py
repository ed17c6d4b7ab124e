"""Drivers per vehicle and outside drivers on the compiled phases (cegt.fused) give what the
numpy step (`simulate.step`) gives, bit for bit; a bad outside decision is the same one error."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from cegt import fused, kernels
from cegt.api import resolve_config
from cegt.policies import Decision, DriverError, make_policy
from cegt.simulate import simulate_batch

pytestmark = pytest.mark.skipif(kernels.numba is None, reason="numba is not installed")

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = "examples.slow_follower:SlowFollower"


@pytest.fixture(autouse=True)
def _example_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO))


def batch(scenario, policy, overrides, path, monkeypatch, runs=3, seed=4, duration=2.0):
    """simulate_batch on the compiled phases ("fused") or on simulate.step ("numpy")."""
    config = resolve_config(scenario, policy, runs, seed, duration, overrides)
    p = make_policy(policy, config)
    assert fused.supports(config, p, None)
    with monkeypatch.context() as m:
        loops, loop = [], fused.Loop
        if path == "numpy":
            m.setattr(fused, "supports", lambda *a: False)
        else:
            m.setattr(fused, "Loop", lambda *a: loops.append(1) or loop(*a))
        out = simulate_batch(config, p, seed, np.arange(runs))
        assert bool(loops) == (path == "fused")
    return out


def assert_identical(a, b):
    assert a.trajectories.keys() == b.trajectories.keys()
    for name in a.trajectories:
        np.testing.assert_array_equal(a.trajectories[name], b.trajectories[name], err_msg=name,
                                      strict=True)
    for part in ("steps", "run_summary", "vehicle_summary"):
        left, right = getattr(a, part), getattr(b, part)
        assert left.keys() == right.keys(), part
        for name in left:
            np.testing.assert_array_equal(left[name], right[name], err_msg=f"{part} {name}",
                                          strict=True)


MIXES = [
    ("case1", "cegt", ['drivers.assign=["3-4=idm"]']),
    ("case1", "egt", ['drivers.assign=["1=cegt", "4=idm"]',
                      "collision.d_safe=9", "vehicles.gap_low=1", "vehicles.gap_high=6"]),
    ("case2", "idm", ['drivers.assign=["2=cegt"]']),  # AV 3, IDM, changes lanes (MOBIL)
    ("case2", "cegt", ['drivers.assign=["1=idm"]', "lane_change.probability=1"]),  # AV 3 CEGT
    ("highway", "cegt", ["vehicles.n_vehicles=60", "drivers.share=0.3",
                         "drivers.background=idm"]),
    ("highway", "idm", ["vehicles.n_vehicles=40", "drivers.share=0.5",
                        "drivers.background=egt", 'drivers.assign=["1-5=cegt"]']),
    ("ring", "cegt", ["vehicles.n_vehicles=45", "road.length=750", "drivers.share=0.4",
                      "drivers.background=idm"]),
]


@pytest.mark.parametrize(("scenario", "policy", "overrides"), MIXES)
def test_mixed_runs_compiled_are_the_numpy_steps(monkeypatch, scenario, policy, overrides):
    compiled = batch(scenario, policy, overrides, "fused", monkeypatch)
    assert_identical(compiled, batch(scenario, policy, overrides, "numpy", monkeypatch))
    kinds = set(np.unique(compiled.trajectories["kind"][1:]))
    assert 6 in kinds and kinds & {1, 2}  # IDM beside imitation or mutation in one run


def test_the_mixes_exercise_collisions_and_lane_changes(monkeypatch):
    assert batch(*MIXES[1], "fused", monkeypatch).run_summary["collisions"].sum() > 0
    assert batch(*MIXES[2], "fused", monkeypatch).trajectories["lane_changes"].max() > 0


OUTSIDE = [
    ("case1", EXAMPLE, []),
    ("case1", "cegt", [f'drivers.assign=["3-4={EXAMPLE}"]']),
    ("case2", "idm", [f'drivers.assign=["1={EXAMPLE}"]']),
    ("highway", EXAMPLE, ["vehicles.n_vehicles=50"]),
    ("ring", "cegt", ["vehicles.n_vehicles=45", "road.length=750", "drivers.share=0.5",
                      f"drivers.background={EXAMPLE}"]),
]


@pytest.mark.parametrize(("scenario", "policy", "overrides"), OUTSIDE)
def test_outside_drivers_on_the_compiled_phases_are_the_numpy_steps(monkeypatch, scenario,
                                                                     policy, overrides):
    compiled = batch(scenario, policy, overrides, "fused", monkeypatch)
    assert_identical(compiled, batch(scenario, policy, overrides, "numpy", monkeypatch))
    assert 7 in set(np.unique(compiled.trajectories["kind"][1:]))  # EXTERNAL decisions


class LaneChanger:
    """An outside driver with its own lane changes, A_causal, P_imitation and a diagnostic; it
    counts its calls, and with `scribble` writes over its observation once it has decided (which
    must not reach the compiled engine: its observation is a copy)."""

    name = "lane_changer"
    calls, writeable, scribble = 0, set(), False

    def __init__(self, config):
        self.config = config

    def decide(self, obs, draws):
        LaneChanger.calls += 1
        LaneChanger.writeable.add(obs.x.flags.writeable or obs.gap.flags.writeable)
        ahead = np.isfinite(obs.gap)
        decision = Decision(target_speed=obs.v + np.where(ahead, -0.5, 0.3) + obs.cooperation,
                            a_causal=0.01 * obs.v, p_imitation=0.25,
                            lane_change=obs.gap < 30.0, diagnostics={"mine": obs.v.mean(axis=1)})
        if LaneChanger.scribble:
            for name in ("x", "v", "gap", "leader", "lane", "previous_reward"):
                getattr(obs, name)[...] = -1
        return decision


@pytest.mark.parametrize("overrides", [[], ['drivers.assign=["2-3=cegt"]']])
def test_own_lane_changes_and_diagnostics_of_outside_drivers(monkeypatch, overrides):
    sys.modules[__name__].LaneChanger = LaneChanger
    name = f"{__name__}:LaneChanger"
    LaneChanger.calls, LaneChanger.writeable = 0, set()
    compiled = batch("case2", name, overrides, "fused", monkeypatch, duration=3.0)
    assert LaneChanger.calls == 30  # once a step for the whole batch
    assert LaneChanger.writeable == {True}  # copies: the driver's own to keep or change
    assert_identical(compiled, batch("case2", name, overrides, "numpy", monkeypatch,
                                     duration=3.0))
    LaneChanger.scribble = True
    try:
        scribbled = batch("case2", name, overrides, "fused", monkeypatch, duration=3.0)
    finally:
        LaneChanger.scribble = False
    assert_identical(compiled, scribbled)
    assert "mine" in compiled.steps and compiled.trajectories["lane_changes"].max() > 0


class Bad:
    """Good decisions for three steps, then a bad one (`what`)."""

    name, what = "bad", ""

    def __init__(self, config):
        self.config = config

    def decide(self, obs, draws):
        if draws.step < 3:
            return Decision(target_speed=obs.v)
        if self.what == "raise":
            raise ZeroDivisionError("division by zero")
        return Decision(target_speed=obs.v * np.nan if self.what == "nan" else obs.v[:, :1])


@pytest.mark.parametrize(("what", "says"), [
    ("nan", "decide returned a target_speed that is not finite"),
    ("shape", "decide returned target_speed of shape (2, 1)"),
    ("raise", "decide raised ZeroDivisionError: division by zero"),
])
@pytest.mark.parametrize("assign", [False, True])
def test_bad_outside_decisions_are_the_same_error_on_both_paths(monkeypatch, what, says,
                                                                assign):
    cls = type(f"Bad_{what}", (Bad,), {"what": what})
    setattr(sys.modules[__name__], cls.__name__, cls)
    name = f"{__name__}:{cls.__name__}"
    policy, overrides = ("cegt", [f'drivers.assign=["2={name}"]']) if assign else (name, [])
    errors = []
    for path in ("fused", "numpy"):
        with pytest.raises(DriverError) as err:
            batch("case1", policy, overrides, path, monkeypatch, runs=2)
        errors.append(str(err.value))
    assert errors[0] == errors[1] and errors[0].startswith(f"driver {name!r}: {says}")
    assert "\n" not in errors[0]


def test_every_built_in_driver_has_a_compiled_code_and_the_rest_takes_the_numpy_step():
    pure = resolve_config("case1", "nash")
    codes = {name: fused.drive_of(make_policy(name, pure))
             for name in ("cegt", "egt", "idm", "nash", "stackelberg")}
    assert codes == {"cegt": fused.Drive.CEGT, "egt": fused.Drive.EGT, "idm": fused.Drive.IDM,
                     "nash": fused.Drive.NASH, "stackelberg": fused.Drive.STACKELBERG}
    config = resolve_config("case1", "cegt", overrides=['drivers.assign=["2=stackelberg"]'])
    assert fused.supports(config, make_policy("cegt", config), None)
    assert not fused.supports(pure, make_policy("nash", pure), lambda s: s)  # SUMO's motion
    reading = resolve_config("case1", "nash", overrides=["collision.distance=gap"])
    assert not fused.supports(reading, make_policy("nash", reading), None)


GAMES = [
    ("case1", "nash", []),
    ("case2", "stackelberg", ["lane_change.probability=1"]),
    ("case1", "cegt", ['drivers.assign=["2=nash", "4=stackelberg"]',
                       "collision.d_safe=9", "vehicles.gap_low=1", "vehicles.gap_high=6"]),
    ("highway", "stackelberg", ["vehicles.n_vehicles=30", "drivers.share=0.5",
                                "drivers.background=nash"]),
    ("ring", "nash", ["vehicles.n_vehicles=30", "road.length=500", "drivers.share=0.5",
                      "drivers.background=idm"]),
    ("case1", "nash", [f'drivers.assign=["3-4={EXAMPLE}"]']),  # beside an outside driver
]


@pytest.mark.parametrize(("scenario", "policy", "overrides"), GAMES)
def test_game_drivers_compiled_are_the_numpy_steps(monkeypatch, scenario, policy, overrides):
    compiled = batch(scenario, policy, overrides, "fused", monkeypatch)
    assert_identical(compiled, batch(scenario, policy, overrides, "numpy", monkeypatch))
    kinds = set(np.unique(compiled.trajectories["kind"][1:]))
    assert kinds & {3, 4, 5}  # best response, leader or follower
    games = {"nash_converged", "stackelberg_assumed_safety_weight"} & set(compiled.steps)
    assert games  # the game's per-run diagnostics are recorded as on the numpy step
    for name in games:
        assert np.isfinite(compiled.steps[name][1:]).all()
