"""The compiled kernels give the same results as the numpy path, bit for bit."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import cegt
from cegt import causal, kernels, road
from cegt.random import Draws, Purpose, normal, uniform

pytestmark = pytest.mark.skipif(kernels.numba is None, reason="numba is not installed")


def test_mutation_kernel_equals_numpy_scoring(engine_paths):
    from cegt.config import Config
    from cegt.policies import cegt as cegt_policy
    from cegt.policies.base import Observation

    rng = np.random.default_rng(0)
    config = Config()
    for _ in range(30):
        b, n = rng.integers(1, 6), rng.integers(1, 9)
        v = rng.choice([0.0, 30.0, 0.05, 29.95, 15.0], (b, n)) * (rng.random((b, n)) < 0.3) \
            + rng.uniform(0, 30, (b, n)) * (rng.random((b, n)) >= 0.3)
        gap = rng.uniform(-6, 40, (b, n))
        gap[rng.random((b, n)) < 0.2] = np.inf
        v_leader = np.where(np.isfinite(gap), rng.uniform(0, 30, (b, n)), 0.0)
        z = np.zeros((b, n))
        obs = Observation(x=z, v=v, y=z, lane=z.astype(int), target_lane=z.astype(int),
                          desired_lane=z.astype(int), leader=z.astype(int), follower=z.astype(int),
                          gap=gap, gap_behind=z, v_leader=v_leader, previous_reward=z,
                          c_bar=np.zeros(b), cooperation=rng.normal(0, 5, (b, n)),
                          style=np.zeros(b))
        a = rng.normal(0, 0.1, (b, n))
        expected, got = engine_paths.both(cegt_policy.mutate, obs, config, a)
        assert np.array_equal(got, expected)


def test_neighbour_kernel_equals_numpy_with_ties_and_lane_changes(engine_paths):
    rng = np.random.default_rng(1)
    for _ in range(200):
        b, n, lanes = rng.integers(1, 4), rng.integers(1, 25), rng.integers(1, 4)
        x = rng.uniform(0, 150, (b, n))
        if rng.random() < 0.5:
            x = x.round()  # exact ties
        lane = rng.integers(0, lanes, (b, n))
        step = rng.choice([-1, 1], (b, n))
        target = np.where(rng.random((b, n)) < 0.3, np.clip(lane + step, 0, lanes - 1), lane)
        a, c = engine_paths.both(road.neighbours, x, lane, target, 5.0)
        for name in ("leader", "follower", "gap", "gap_behind"):
            assert np.array_equal(getattr(a, name), getattr(c, name)), name


def test_random_kernel_equals_the_hash():
    runs = np.array([0, 3, 99, 2**20 + 5])
    draws = Draws(11, runs, 7, 13)
    for purpose in Purpose:
        grid = uniform(11, runs[:, None], 13, np.arange(7)[None, :], purpose)
        assert np.array_equal(draws.uniform(purpose), grid)
        assert np.array_equal(draws.normal(purpose),
                              normal(11, runs[:, None], 13, np.arange(7)[None, :], purpose))



def test_compiled_unit_of_the_bits_is_numpys():
    """random._unit builds the float from bits and exact sums: numpy's conversion, bit for bit,
    at the ends of the range and on every pattern of the low bits it keeps."""
    edges = [0, 1, (1 << 11) - 1, 1 << 11, 1 << 12, (1 << 12) | (1 << 11), (1 << 63) | (1 << 11),
             (1 << 64) - 1, (1 << 64) - (1 << 11), 1 << 63, ((1 << 53) - 1) << 11]
    z = np.concatenate([np.array(edges, dtype=np.uint64),
                        np.random.default_rng(3).integers(0, 2**63, 100_000, dtype=np.uint64)
                        * np.uint64(2) + np.uint64(1)])

    @kernels.numba.njit
    def units(z):
        out = np.empty(z.size)
        for k in range(z.size):
            out[k] = kernels._unit(z[k])
        return out
    expected = (z >> np.uint64(11)).astype(np.float64) * 2.0 ** -53
    assert np.array_equal(units(z).view(np.uint64), expected.view(np.uint64))


def test_compiled_thresholds_are_causals():
    u = np.concatenate([[0.0, 1e-300, 0.25, 0.5, 0.75, 1 - 2.0 ** -53],
                        np.random.default_rng(4).random(1000)]).reshape(2, 503)
    for beta in (0.0, 1e-310, -3.0, 5.0):
        expected = causal.imitation_threshold(u, 0.3, beta)
        got = kernels.imitation_threshold(u.copy(), 0.3, beta)
        assert np.array_equal(got.view(np.uint64), expected.view(np.uint64))


@pytest.mark.parametrize("scenario", ["case1", "case2", "case2-paper", "highway"])
def test_whole_runs_are_identical_with_and_without_kernels(engine_paths, scenario):
    kwargs = dict(policies="cegt,egt", runs=6, seed=5, duration=3.0)
    if scenario == "highway":
        kwargs["overrides"] = ["vehicles.n_vehicles=90", "vehicles.density=40"]
    a, b = engine_paths.both(cegt.simulate, scenario, **kwargs)
    pd.testing.assert_frame_equal(a.trajectories, b.trajectories, check_exact=True)
    pd.testing.assert_frame_equal(a.runs, b.runs, check_exact=True)


def test_vicinity_kernel_equals_both_numpy_paths(engine_paths):
    from cegt.policies import cegt as cegt_policy

    rng = np.random.default_rng(2)
    for n in (1, 2, 5, 40, 70, 150):
        for _ in range(10):
            x = rng.uniform(0, 400, (3, n))
            reward = rng.integers(-3, 3, (3, n)).astype(float)  # many ties
            expected, got = engine_paths.both(cegt_policy.best_in_vicinity, x, reward, 50.0)
            assert np.array_equal(got, expected)


# ---------------------------------------------------------------- the ring road (road.periodic)


def test_ring_neighbour_kernel_equals_numpy_with_ties_and_lane_changes(engine_paths):
    rng = np.random.default_rng(3)
    for _ in range(200):
        b, n, lanes = rng.integers(1, 4), rng.integers(1, 25), rng.integers(1, 4)
        period = float(rng.choice([60.0, 150.0, 1000.0 / 3]))
        x = rng.uniform(0, 3 * period, (b, n))
        if rng.random() < 0.5:
            x = x.round()  # exact ties, also across laps
        lane = rng.integers(0, lanes, (b, n))
        step = rng.choice([-1, 1], (b, n))
        target = np.where(rng.random((b, n)) < 0.3, np.clip(lane + step, 0, lanes - 1), lane)
        a, c = engine_paths.both(road.neighbours, x, lane, target, 5.0, period)
        for name in ("leader", "follower", "gap", "gap_behind"):
            assert np.array_equal(getattr(a, name), getattr(c, name)), name


def test_ring_vicinity_kernel_equals_both_numpy_paths(monkeypatch, engine_paths):
    from cegt.policies import cegt as cegt_policy

    rng = np.random.default_rng(4)
    for n in (1, 2, 5, 40, 70, 150):
        for period in (90.0, 400.0, 1000.0 / 3):
            x = rng.uniform(0, 3 * period, (3, n))
            if n > 2:
                x[:, :2] = [0.0, period]  # the same road position, a lap apart
            reward = rng.integers(-3, 3, (3, n)).astype(float)  # many ties
            expected, got = engine_paths.both(cegt_policy.best_in_vicinity, x, reward, 50.0, period)
            with engine_paths.on("numpy"), monkeypatch.context() as m:
                m.setattr(cegt_policy, "_DENSE_LIMIT", 0 if n <= 64 else 10**6)
                other = cegt_policy.best_in_vicinity(x, reward, 50.0, period)  # the other path
            assert np.array_equal(other, expected)
            assert np.array_equal(got, expected)


@pytest.mark.parametrize("n", [24, 90])
def test_whole_ring_runs_are_identical_with_and_without_kernels(engine_paths, n):
    from cegt.config import ring_length

    kwargs = dict(policies="cegt,egt,nash,stackelberg,idm", runs=3, seed=5, duration=3.0,
                  overrides=[f"vehicles.n_vehicles={n}", "vehicles.density=45",
                             f"road.length={ring_length(n, 3, 45.0)!r}",
                             "vehicles.lane_changers=[1, 4]", "vehicles.target_lanes=[2, 0]"])
    a, b = engine_paths.both(cegt.simulate, "ring", **kwargs)
    pd.testing.assert_frame_equal(a.trajectories, b.trajectories, check_exact=True)
    pd.testing.assert_frame_equal(a.runs, b.runs, check_exact=True)


def _rough_positions(rng, n):
    """Positions with ties, signed zeros, an inf or a NaN now and then."""
    x = np.round(rng.uniform(0, 50, n), int(rng.integers(0, 2)))
    for value, p in ((np.nan, 0.05), (np.inf, 0.05), (-0.0, 0.1), (0.0, 0.1)):
        if rng.random() < p:
            x[rng.integers(0, n)] = value
    return x


def test_the_order_from_last_step_is_the_stable_sort():
    rng = np.random.default_rng(3)
    for _ in range(2000):
        n = int(rng.integers(1, 120))
        x = _rough_positions(rng, n)
        last = (rng.permutation(n) if rng.random() < 0.3
                else np.argsort(x + rng.normal(0, 0.5, n), kind="stable"))
        order = last.copy()
        resorted = kernels._resort(x, order, 8 * n)
        assert np.array_equal(np.sort(order), np.arange(n))  # a permutation either way
        if resorted:
            assert np.array_equal(order, np.argsort(x, kind="stable"))
        if kernels._in_order(x, last):
            assert np.array_equal(last, np.argsort(x, kind="stable"))


def test_one_lane_chain_equals_entries_and_links():
    rng = np.random.default_rng(4)
    for _ in range(3000):
        n, periodic = int(rng.integers(1, 8)), int(rng.integers(0, 2))
        x = _rough_positions(rng, n)
        lane = np.full(n, int(rng.integers(0, 3)), dtype=np.int64)
        by_x = np.empty(n, dtype=np.int64)
        kernels._insertion_order(x, by_x)
        assert kernels._one_lane(lane, lane)
        made = []
        for chain in (False, True):
            e = [np.full(2 * n, -7, dtype=np.int64), np.full(2 * n, -7, dtype=np.int64),
                 np.full(2 * n, -7.0), np.full(2 * n, -7, dtype=np.int64)]
            out = [np.full(n, -9, dtype=np.int64), np.full(n, -9, dtype=np.int64),
                   np.full(n, -9.0), np.full(n, -9.0)]
            if chain:
                count = kernels._chain(by_x, x, lane, 5.0, periodic, 50.0, *e, *out)
            else:
                count = kernels._entries(by_x, x, lane, lane, np.empty(5, dtype=np.int64), *e)
                kernels._link(e[3], count, e[0], e[1], e[2], lane, 5.0, periodic, 50.0, *out)
            made.append((count, [a.tobytes() for a in e + out]))
        assert made[0] == made[1]
