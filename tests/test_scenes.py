"""The dynamic scenes do what they say (docs/stress.md): the cut-in vehicle is in the gap at the
time asked, the braking leader follows its deceleration profile, the oscillating leader its wave,
and the lane drop's vehicles have left the closed lane at its end."""

from __future__ import annotations

import numpy as np
import pytest

import cegt
from cegt.config import ConfigError
from cegt.policies.scripted import profile_time


def frames(res, vehicle, column):
    """(runs, steps + 1) of one vehicle's column."""
    t = res.trajectories[res.trajectories.vehicle == vehicle].sort_values(["run", "step"])
    return t[column].to_numpy().reshape(res.config.run.runs, -1)


@pytest.mark.parametrize("time_gap, relative", [(0.5, -3.0), (1.5, 1.0)])
def test_cut_in_vehicle_is_in_the_gap_at_the_time_asked(time_gap, relative):
    res = cegt.simulate("cutin", policies="idm", runs=3, seed=2,
                        overrides=[f"scripted.time_gap={time_gap}",
                                   f"scripted.relative_speed={relative}"])
    c = res.config
    k = round(c.scripted.start / c.dynamics.dt)  # the step whose speed starts the cut
    x1, x5 = frames(res, 1, "x"), frames(res, 5, "x")
    v1, v5 = frames(res, 1, "v"), frames(res, 5, "v")
    lane5, target5 = frames(res, 5, "lane"), frames(res, 5, "target_lane")
    gap = x5[:, k] - x1[:, k] - c.vehicles.length
    np.testing.assert_allclose(gap / v1[:, k], time_gap, rtol=0.05)
    np.testing.assert_allclose(v5[:, k] - v1[:, k], relative, atol=1.0)
    assert (lane5[:, :k] == 1).all() and (target5[:, :k] == 1).all()  # not before the time asked
    assert (target5[:, k] == 0).all()  # the change starts at the time asked
    done = k + round(c.lane_change.duration / c.dynamics.dt) + 1
    assert (lane5[:, done:] == 0).all()  # and ends in lane 0 ...
    assert (x5[:, done] > x1[:, done]).all()  # ... ahead of AV 1: in its gap
    assert (res.runs.collisions == 0).all()


@pytest.mark.parametrize("decel", [4.0, 8.0])
def test_braking_leader_follows_its_deceleration_profile(decel):
    res = cegt.simulate("braking", policies="idm", runs=2, seed=1,
                        overrides=[f"scripted.deceleration={decel}"])
    c, s = res.config, res.config.scripted
    assert c.dynamics.a_min <= -8.0  # the scene lets the leader brake at 8 m/s^2
    v, a = frames(res, 1, "v"), frames(res, 1, "a")
    t = profile_time(np.arange(c.n_steps + 1), c.dynamics.dt, 1)[:, 0]
    k0 = int(np.argmax(t >= s.start))
    np.testing.assert_allclose(v[:, k0 - 1], s.speed)  # cruising at its speed when it starts
    stopped = s.start + (s.speed - s.low_speed) / decel
    braking = (t >= s.start) & (t < stopped - c.dynamics.dt)
    np.testing.assert_allclose(a[:, braking], -decel, rtol=1e-9)
    hold = (t >= stopped + 1e-9) & (t < stopped + s.hold)
    assert hold.any()
    np.testing.assert_allclose(v[:, hold], s.low_speed, atol=1e-12)
    resume = (t >= stopped + s.hold + 1e-9) & (v[0] < s.speed - s.resume * c.dynamics.dt)
    assert resume.any()
    np.testing.assert_allclose(a[:, resume], s.resume, rtol=1e-9)
    assert (res.runs.collisions == 0).all()


def test_oscillating_leader_follows_its_wave():
    res = cegt.simulate("stopgo", policies="idm", runs=2, seed=3)
    c, s = res.config, res.config.scripted
    v = frames(res, 1, "v")
    t = np.arange(c.n_steps + 1) * c.dynamics.dt
    after = t >= s.start
    want = s.speed + s.amplitude * np.sin(2 * np.pi * (t - s.start) / s.period)
    np.testing.assert_allclose(v[:, after], np.broadcast_to(want[after], v[:, after].shape),
                               atol=1e-9)


def test_lane_drop_vehicles_have_left_the_lane_at_its_end():
    res = cegt.simulate("lanedrop", policies="idm", runs=3, seed=0,
                        overrides=["vehicles.n_vehicles=12", "dynamics.duration=60"])
    tr, c = res.trajectories, res.config
    obstacle = tr[tr.vehicle == 1]
    assert (obstacle.v == 0).all() and (obstacle.lane == c.scene.closed_lane).all()
    end = obstacle[obstacle.step == 0].set_index("run").x
    others = tr[tr.vehicle > 1].copy()
    others["end"] = others.run.map(end)
    start = others[others.step == 0].set_index(["run", "vehicle"]).lane
    # Past the lane's end, no one drives in the closed lane (nor is on the way out of it).
    past = others[others.x >= others.end - c.vehicles.length]
    assert len(past) and (past.lane != c.scene.closed_lane).all()
    last = others[others.step == others.step.max()]
    from_closed = start[start == c.scene.closed_lane].index
    assert len(from_closed) > 0
    last = last.set_index(["run", "vehicle"]).loc[from_closed]
    assert (last.lane != c.scene.closed_lane).all()  # every vehicle of the closed lane merged
    assert (last.x > last.end).all()  # and drove past its end


def test_lane_end_is_placed_ahead_of_the_front_and_scales_with_the_road():
    for n in (12, 200):
        ov = [f"vehicles.n_vehicles={n}"]
        state = cegt.state.initial_state(cegt.api.resolve_config("lanedrop", overrides=ov), 0,
                                         np.arange(2))
        plain = cegt.state.initial_state(cegt.api.resolve_config(
            "lanedrop", overrides=ov + ["scene.obstacle=0", "scene.closed_lane=-1"]), 0,
            np.arange(2))
        np.testing.assert_array_equal(state.x[:, 1:], plain.x[:, 1:])  # the others as placed
        np.testing.assert_allclose(state.x[:, 0], plain.x.max(axis=1) + 150.0)
        assert (state.v[:, 0] == 0).all()
        closed = state.lane[:, 1:] == 0
        assert (state.desired_lane[:, 1:][closed] == 1).all()
        assert (state.desired_lane[:, 1:][~closed] == state.lane[:, 1:][~closed]).all()


@pytest.mark.parametrize("override, field", [
    ("scripted.profile=zigzag", "scripted.profile"),
    ("scripted.deceleration=-1", "scripted.deceleration"),
    ("scene.closed_lane=5", "scene.closed_lane"),
    ("scripted.reference=9", "scripted.reference"),
])
def test_bad_scene_fields_name_the_field(override, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        cegt.api.resolve_config("cutin", overrides=[override])


def test_defaults_add_no_scene():
    """A configuration without [scripted]/[scene] changes has no closed lane nor obstacle: the
    initial state is as before (tests/test_golden.py holds the bits)."""
    config = cegt.preset("highway")
    assert config.scene.closed_lane == -1 and config.scene.obstacle == 0
    state = cegt.state.initial_state(config, 0, np.arange(2))
    np.testing.assert_array_equal(state.desired_lane, state.lane)


def test_the_papers_comparison_keeps_its_five_policies():
    from cegt.config import POLICY_NAMES
    from cegt.experiments.paper import paper_experiments

    five = ("cegt", "egt", "nash", "stackelberg", "idm")
    assert {"scripted", "human"} <= set(POLICY_NAMES)
    for exp in paper_experiments(quick=True):
        assert set(exp.policies) <= set(five)
    assert max((exp.policies for exp in paper_experiments()), key=len) == five
