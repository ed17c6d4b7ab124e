"""The compiled scripted driver (fused.Drive.SCRIPTED) gives the bits of the numpy step and of the
same driver decided from outside the compiled step, for every profile (one per scene preset)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import cegt
from cegt import fused, kernels
from cegt.api import resolve_config
from cegt.policies import make_policy
from cegt.policies.scripted import Scripted
from cegt.simulate import start

pytestmark = pytest.mark.skipif(kernels.numba is None, reason="numba is not installed")

# One scene per profile, long enough for its manoeuvre: the brake's stop, hold and resumption
# (3 s + 20/6 s + 2 s), the oscillation's first period after 2 s, the cut-in's change at 8 s.
CASES = [
    ("lanedrop", "constant", ["vehicles.n_vehicles=14"]),
    ("braking", "brake", ["vehicles.n_vehicles=12"]),
    ("braking", "brake", ["vehicles.n_vehicles=12", "scripted.low_speed=5",
                          "scripted.hold=0.5"]),
    ("stopgo", "oscillate", ["vehicles.n_vehicles=12"]),
    ("cutin", "cut_in", []),
]
TABLES = ("trajectories", "runs", "vehicles", "steps")


def _outside(monkeypatch):
    """The scripted driver decided from outside the compiled step, as before Drive.SCRIPTED."""
    monkeypatch.setattr(fused, "_BUILT_IN",
                        {p: d for p, d in fused._BUILT_IN.items() if p is not Scripted})


@pytest.mark.parametrize(("scenario", "profile", "overrides"), CASES)
@pytest.mark.parametrize("policy", ["cegt", "idm"])
def test_compiled_scripted_driver_gives_the_numpy_and_the_outside_bits(
        engine_paths, monkeypatch, scenario, profile, overrides, policy):
    config = resolve_config(scenario, policy, overrides=overrides)
    assert config.scripted.profile == profile
    mix = make_policy(policy, config).for_batch(0, np.arange(2))
    state, _ = start(config, 0, np.arange(2))
    loop = fused.Loop(config, mix, 0, np.arange(2), state)
    assert loop.outside == [] and (loop.codes == int(fused.Drive.SCRIPTED)).sum() == 2
    kwargs = dict(policies=policy, runs=2, seed=4, duration=12.0, overrides=overrides)
    on_numpy, compiled = engine_paths.both(cegt.simulate, scenario, **kwargs)
    _outside(monkeypatch)
    assert fused.Loop(config, mix, 0, np.arange(2), state).outside != []
    with engine_paths.on("numba"):
        outside = cegt.simulate(scenario, **kwargs)
    for name in TABLES:
        pd.testing.assert_frame_equal(getattr(on_numpy, name), getattr(compiled, name),
                                      check_exact=True)
        pd.testing.assert_frame_equal(getattr(outside, name), getattr(compiled, name),
                                      check_exact=True)
    if profile == "cut_in":  # the change starts from `start` on, as the outside decision's
        traj = compiled.trajectories
        lane_changes = traj[traj["vehicle"] == traj["vehicle"].max()]["lane_changes"]
        assert lane_changes.max() >= 1


def test_oscillation_is_made_beyond_the_configured_steps():
    """A clock past n_steps (a restarted RL row) gets its wave made, with numpy's sin."""
    config = resolve_config("stopgo", "idm", overrides=["vehicles.n_vehicles=6"])
    mix = make_policy("idm", config).for_batch(0, np.arange(1))
    state, _ = start(config, 0, np.arange(1))
    loop = fused.Loop(config, mix, 0, np.arange(1), state)
    size = loop.games.script.wave.size
    loop.clock[:] = size + 10
    loop._cover(5)
    wave = loop.games.script.wave
    assert wave.size > size + 16
    t = np.arange(wave.size) * config.dynamics.dt
    s = config.scripted
    expected = np.where(t < s.start, s.speed,
                        np.maximum(0.0, s.speed + s.amplitude
                                   * np.sin(2.0 * np.pi * (t - s.start) / s.period)))
    np.testing.assert_array_equal(wave, expected)
