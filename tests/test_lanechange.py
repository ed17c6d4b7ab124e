"""Quintic lane-change path (eq. 27-28) and the bicycle-model steering angle along it."""

from __future__ import annotations

import math

import numpy as np
import pytest

import cegt
from cegt import lanechange
from cegt.policies import make_policy
from cegt.simulate import simulate_batch

from .conftest import with_

P = np.polynomial.Polynomial


@pytest.mark.parametrize("duration", [0.5, 3.0, 5.0, 8.14])
@pytest.mark.parametrize("y0, width", [(0.0, 3.5), (3.5, -3.5), (7.0, 2.75), (-1.0, 0.0)])
def test_quintic_meets_its_six_boundary_conditions(duration, y0, width):
    y = P(lanechange.quintic_coefficients(y0, y0 + width, duration))
    dy, ddy = y.deriv(1), y.deriv(2)
    scale = max(1.0, abs(width))
    for value, expect in ((y(0), y0), (dy(0), 0), (ddy(0), 0), (y(duration), y0 + width),
                          (dy(duration), 0), (ddy(duration), 0)):
        assert value == pytest.approx(expect, abs=1e-9 * scale)
    # A lane change moves one way only: the lateral speed keeps the sign of the width.
    t = np.linspace(0, duration, 201)[1:-1]
    if width:
        assert (np.sign(dy(t)) == np.sign(width)).all()


def test_quintic_with_nonzero_end_states():
    c = lanechange.quintic_coefficients(1.0, 4.0, 2.0, dy0=0.5, ddy0=-0.2, dyf=-0.3, ddyf=0.1)
    y = P(c)
    got = [y(0), y.deriv()(0), y.deriv(2)(0), y(2.0), y.deriv()(2.0), y.deriv(2)(2.0)]
    np.testing.assert_allclose(got, [1.0, 0.5, -0.2, 4.0, -0.3, 0.1], atol=1e-12)


@pytest.mark.parametrize("duration, width", [(5.0, 3.5), (8.14, -3.5), (1.0, 2.0)])
def test_lateral_offset_is_the_minimum_jerk_profile(duration, width):
    t = np.linspace(0, duration, 101)
    y, vy, ay = lanechange.lateral_offset(t, duration, width)
    s = t / duration
    np.testing.assert_allclose(y, width * (10 * s**3 - 15 * s**4 + 6 * s**5), atol=1e-12)
    assert (y[0], vy[0], ay[0]) == pytest.approx((0, 0, 0), abs=1e-12)
    assert (y[-1], vy[-1], ay[-1]) == pytest.approx((width, 0, 0), abs=1e-9)
    assert y[50] == pytest.approx(width / 2, abs=1e-12)  # symmetric about the midpoint
    assert np.abs(vy).max() == pytest.approx(1.875 * abs(width) / duration, rel=1e-9)
    # vy and ay are the derivatives of y (central differences).
    h = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(y, h)[1:-1], vy[1:-1], atol=2e-3 * abs(width))
    np.testing.assert_allclose(np.gradient(vy, h)[1:-1], ay[1:-1], atol=2e-2 * abs(width))


def test_lateral_offset_outside_a_change():
    y, vy, ay = lanechange.lateral_offset(np.array([np.nan, 7.0, -1.0]), 5.0, 3.5)
    # Not changing; clipped past the end; before the start.
    assert y.tolist() == pytest.approx([0.0, 3.5, 0.0], abs=1e-12) and y[0] == 0.0
    assert vy.tolist() == pytest.approx([0.0] * 3, abs=1e-12)
    assert ay.tolist() == pytest.approx([0.0] * 3, abs=1e-12)


def test_steering_angle_zero_on_a_straight_path():
    vx = np.array([0.0, 5.0, 20.0, 30.0])
    zero = np.zeros(4)
    assert (lanechange.steering_angle(vx, np.array([0, 1.0, -2.0, 0]), zero, zero, 2.7) == 0).all()


def test_steering_angle_sign_follows_the_turn():
    vx, ax = np.full(3, 15.0), np.zeros(3)
    vy, ay = np.zeros(3), np.array([1.0, -1.0, 0.0])
    delta = lanechange.steering_angle(vx, ax, vy, ay, 2.7)
    assert delta[0] > 0 > delta[1] and delta[2] == 0  # left (toward +y) is positive
    assert delta[0] == pytest.approx(math.atan(2.7 * 1.0 / 15.0**2))
    assert delta[1] == -delta[0]


def test_steering_angle_of_a_circle():
    """On a circle of radius R at any speed and heading, delta = atan(L / R)."""
    radius, speed, wheelbase = 40.0, 12.0, 2.7
    heading = np.linspace(0, 2 * np.pi, 13)
    vx, vy = speed * np.cos(heading), speed * np.sin(heading)
    ax, ay = -speed**2 / radius * np.sin(heading), speed**2 / radius * np.cos(heading)
    delta = lanechange.steering_angle(vx, ax, vy, ay, wheelbase)
    np.testing.assert_allclose(delta, math.atan(wheelbase / radius), rtol=1e-12)


def test_simulated_lane_change_follows_the_quintic():
    """AV 3 of case 2 moves from lane 0's centre to lane 1's along the path, steering left first
    and right at the end, and is straight outside the change."""
    config = with_(cegt.preset("case2"), lane_change=dict(probability=1.0, time_gap=0.0),
                   vehicles=dict(gap_low=30.0, gap_high=40.0), dynamics=dict(duration=7.0))
    tr = simulate_batch(config, make_policy("egt", config), 0, np.array([0])).trajectories
    y, lane, steer = tr["y"][:, 0, 2], tr["lane"][:, 0, 2], tr["steering"][:, 0, 2]
    changing = tr["changing_lane"][:, 0, 2]
    start = int(np.argmax(changing))  # the step at which the change starts
    assert changing[start] and y[start] == 0.0
    steps = int(round(config.lane_change.duration / config.dynamics.dt))
    k = np.arange(1, steps)
    expect, _, _ = lanechange.lateral_offset(k * config.dynamics.dt, 5.0, 3.5)
    np.testing.assert_allclose(y[start + k], expect, atol=1e-9)
    assert y[start + steps] == 3.5 and lane[start + steps] == 1
    assert not changing[start + steps:].any()
    assert steer[start + 1] > 0 and steer[start + steps - 1] < 0
    others = np.delete(tr["steering"][:, 0, :], 2, axis=1)
    assert (others == 0).all() and (steer[: start + 1] == 0).all()
