"""The ring road (road.periodic): neighbours, collisions, vicinity and whole runs across the seam.

x stays the distance travelled (an odometer); positions are compared at x mod road.length, which
runs record as `x_road`. Brute-force checks scan every vehicle with explicit wrap-around.
"""

from __future__ import annotations

import numpy as np
import pytest

import cegt
from cegt import dynamics, road
from cegt.config import ConfigError
from cegt.policies import cegt as cegt_policy
from cegt.policies.base import DecisionKind

from . import reference as ref
from .conftest import as_set

# Its module fixtures are built on one xdist worker only (`--dist loadgroup`, pyproject.toml).
pytestmark = pytest.mark.xdist_group("test_ring")

L, LENGTH, D_SAFE, LAT = 200.0, 5.0, 5.0, 3.5
POLICIES = "cegt,egt,nash,stackelberg,idm"


def layout(rng, b, n, lanes, ties=False):
    """Unwrapped positions over three laps, random lanes, some vehicles changing lanes."""
    x = rng.uniform(0, 3 * L, (b, n))
    if ties:
        x = x.round()
    lane = rng.integers(0, lanes, (b, n))
    step = rng.choice([-1, 1], (b, n))
    can = (lane + step >= 0) & (lane + step < lanes)
    target = np.where(can & (rng.random((b, n)) < 0.3), lane + step, lane)
    return x, lane, target


def brute_neighbours(s, lane, target, length, period):
    """Leader/follower by scanning: within a lane vehicles are ordered by (s, index) round the
    ring; the next one is the leader, the lane's first follows its last, across the seam."""
    n = len(s)
    leader, follower = [-1] * n, [-1] * n
    gap, gap_behind = [np.inf] * n, [np.inf] * n
    for i in range(n):
        for li in ref.occupies(i, lane, target):
            others = [j for j in range(n) if j != i and li in ref.occupies(j, lane, target)]
            if not others:
                continue
            key = lambda j: (s[j], j)  # noqa: E731
            ahead = [j for j in others if key(j) > key(i)]
            behind = [j for j in others if key(j) < key(i)]
            j = min(ahead, key=key) if ahead else min(others, key=key)
            d = s[j] - s[i] - length + (0.0 if ahead else period)
            if d < gap[i]:
                leader[i], gap[i] = j, d
            j = max(behind, key=key) if behind else max(others, key=key)
            d = s[i] - s[j] - length + (0.0 if behind else period)
            if d < gap_behind[i]:
                follower[i], gap_behind[i] = j, d
    return leader, follower, gap, gap_behind


@pytest.mark.parametrize("seed", range(4))
def test_ring_neighbours_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    b, lanes = 3, 3
    for n in (1, 2, 3, 7, 25):
        x, lane, target = layout(rng, b, n, lanes)
        nb = road.neighbours(x, lane, target, LENGTH, L)
        s = road.wrap(x, L)
        for r in range(b):
            leader, follower, gap, gap_behind = brute_neighbours(
                s[r].tolist(), lane[r].tolist(), target[r].tolist(), LENGTH, L)
            assert nb.leader[r].tolist() == leader
            assert nb.follower[r].tolist() == follower
            np.testing.assert_allclose(nb.gap[r], gap, atol=1e-9)
            np.testing.assert_allclose(nb.gap_behind[r], gap_behind, atol=1e-9)


def test_ring_neighbours_at_the_seam_and_alone():
    # Lane 0: vehicles at 190 and 3 (= 203 - L) and 100; lane 1: vehicle 3 alone.
    x = np.array([[190.0, 203.0, 100.0, 50.0]])
    lane = np.array([[0, 0, 0, 1]])
    nb = road.neighbours(x, lane, lane, LENGTH, L)
    assert nb.leader[0].tolist() == [1, 2, 0, -1]
    assert nb.follower[0].tolist() == [2, 0, 1, -1]
    assert nb.gap[0, 0] == pytest.approx(3.0 + L - 190.0 - LENGTH)  # across the seam
    assert nb.gap_behind[0, 1] == pytest.approx(3.0 + L - 190.0 - LENGTH)
    assert nb.gap[0, 3] == np.inf and nb.gap_behind[0, 3] == np.inf
    # Two vehicles in a lane: each is the other's leader and follower.
    nb = road.neighbours(np.array([[10.0, 20.0]]), np.array([[0, 0]]), np.array([[0, 0]]),
                         LENGTH, L)
    assert nb.leader[0].tolist() == [1, 0] and nb.follower[0].tolist() == [1, 0]
    np.testing.assert_allclose(nb.gap[0], [5.0, L - 10.0 - LENGTH])


def brute_lane_neighbours(s, lane, target, qlane, q, qself, period):
    """Nearest occupant of qlane at or ahead of q round the ring, and nearest strictly behind."""
    occ = [j for j in range(len(s)) if j != qself and qlane in ref.occupies(j, lane, target)]
    if not occ:
        return -1, -1
    ahead = min(occ, key=lambda j: (s[j] - q) % period)
    behind = min(occ, key=lambda j: (q - s[j]) % period if s[j] != q else period)
    return ahead, behind


@pytest.mark.parametrize("seed", range(4))
def test_ring_lane_neighbours_match_brute_force(seed):
    rng = np.random.default_rng(50 + seed)
    b, lanes, q = 3, 3, 40
    for n in (1, 2, 4, 20):
        x, lane, target = layout(rng, b, n, lanes)
        qlane = rng.integers(0, lanes, (b, q))
        qself = rng.integers(0, n, (b, q))
        qx = np.where(rng.random((b, q)) < 0.5, np.take_along_axis(x, qself, 1),
                      rng.uniform(0, 3 * L, (b, q)))
        ahead, behind = road.lane_neighbours(x, lane, target, qlane, qx, qself, L)
        s, sq = road.wrap(x, L), road.wrap(qx, L)
        for r in range(b):
            for k in range(q):
                expect = brute_lane_neighbours(s[r].tolist(), lane[r].tolist(),
                                               target[r].tolist(), int(qlane[r, k]),
                                               float(sq[r, k]), int(qself[r, k]), L)
                assert (ahead[r, k], behind[r, k]) == expect, (n, r, k)


def test_ring_lane_neighbours_across_the_seam():
    x = np.array([[5.0, 195.0, 100.0]])
    lane = np.array([[1, 1, 0]])
    # Vehicle 2 (lane 0) asks about lane 1 at 198: ahead across the seam is 0, behind is 1.
    ahead, behind = road.lane_neighbours(x, lane, lane, np.array([[1, 1]]),
                                         np.array([[198.0, 398.0 + L]]), np.array([[2, 2]]), L)
    assert ahead.tolist() == [[0, 0]] and behind.tolist() == [[1, 1]]
    # Vehicle 0 asks about its own lane: the only other vehicle is both ahead and behind.
    ahead, behind = road.lane_neighbours(x, lane, lane, np.array([[1]]), np.array([[5.0]]),
                                         np.array([[0]]), L)
    assert ahead.tolist() == [[1]] and behind.tolist() == [[1]]
    # A lane holding only the asker: no neighbours.
    ahead, behind = road.lane_neighbours(x, lane, lane, np.array([[0]]), np.array([[100.0]]),
                                         np.array([[2]]), L)
    assert ahead.tolist() == [[-1]] and behind.tolist() == [[-1]]


def test_collisions_across_the_seam():
    x = np.array([[198.0, 201.0, 100.0, 2.0 + 2 * L]])  # 0 and 1 are 3 m apart across the seam
    y = np.array([[0.0, 0.0, 0.0, 3.5]])  # vehicle 3 is in the next lane
    pairs = dynamics.detect_collisions(x, y, D_SAFE, LAT, L)
    assert as_set(pairs) == {(0, 0, 1)}  # follower 0 (behind the seam), leader 1
    # The same positions on an open road: 198 and 201 are 3 m apart too, but 201 is not near 2.
    assert as_set(dynamics.detect_collisions(road.wrap(x, L), y, D_SAFE, LAT)) == set()


@pytest.mark.parametrize("seed", range(4))
def test_ring_collisions_match_brute_force(seed):
    rng = np.random.default_rng(200 + seed)
    b, n = 3, 40
    x = rng.uniform(0, 3 * L, (b, n))
    y = rng.integers(0, 3, (b, n)) * 3.5 + rng.uniform(-1.5, 1.5, (b, n))
    s = road.wrap(x, L)
    expect = set()
    for r in range(b):
        for i in range(n):
            for j in range(n):
                ahead = (s[r, j] - s[r, i]) % L
                if i != j and ahead < D_SAFE and abs(y[r, i] - y[r, j]) < LAT:
                    expect.add((r, i, j))
    pairs = dynamics.detect_collisions(x, y, D_SAFE, LAT, L)
    assert as_set(pairs) == expect and len(expect) > 0
    assert len(pairs.run) == len(expect)  # each pair once


@pytest.mark.parametrize("n", [10, 90])  # the dense and the sorted path
def test_ring_vicinity_matches_brute_force(engine_paths, n):
    rng = np.random.default_rng(n)
    for _ in range(5):
        x = rng.uniform(0, 3 * L, (2, n))
        reward = rng.integers(-3, 3, (2, n)).astype(float)  # many ties
        with engine_paths.on("numpy"):
            got = cegt_policy.best_in_vicinity(x, reward, 50.0, L)
        s = road.wrap(x, L)
        for r in range(2):
            for i in range(n):
                d = np.abs(s[r] - s[r, i])
                near = [j for j in range(n) if min(d[j], L - d[j]) <= 50.0]
                top = max(reward[r, j] for j in near)
                expect = i if reward[r, i] == top else min(j for j in near
                                                           if reward[r, j] == top)
                assert got[r, i] == expect


# ---------------------------------------------------------------- whole runs


def ring_run(policies=POLICIES, runs=2, duration=4.0, overrides=()):
    return cegt.simulate("ring", policies=policies, runs=runs, seed=2, duration=duration,
                         overrides=list(overrides))


def crowded(changers: bool):
    n, lanes, k = 24, 3, 25.0 if changers else 50.0  # lane changers need gaps to change into
    extra = ("vehicles.lane_changers=[2, 5]", "vehicles.target_lanes=[0, 2]",
             "lane_change.probability=1.0") if changers else ()
    return ring_run(duration=6.0, overrides=(
        f"vehicles.n_vehicles={n}", f"vehicles.density={k}",
        f"road.length={cegt.config.ring_length(n, lanes, k)!r}") + extra)


@pytest.fixture(scope="module")
def dense_ring():
    """A crowded ring, 50 veh/km/lane (8 vehicles in each 160 m lane): every policy, 6 s."""
    return crowded(changers=False)


@pytest.fixture(scope="module")
def changing_ring():
    """A ring at 25 veh/km/lane with two lane changers (gap acceptance, MOBIL on the ring)."""
    return crowded(changers=True)


def test_initial_ring_gaps_have_the_density(dense_ring):
    tr = dense_ring.trajectories
    first = tr[(tr.step == 0) & (tr.policy == "cegt")]
    for (_, _), g in first.groupby(["run", "lane"]):
        assert len(g) == 8
        assert g.gap.mean() == pytest.approx(1000.0 / 50.0 - LENGTH, abs=1e-9)
        assert (g.gap > 0).all()


@pytest.mark.parametrize("which", ["dense_ring", "changing_ring"])
def test_density_is_constant_and_x_road_stays_on_the_ring(request, which):
    res = request.getfixturevalue(which)
    tr = res.trajectories
    ring = res.config.road.length
    assert ((tr.x_road >= 0) & (tr.x_road < ring)).all()
    np.testing.assert_array_equal(tr.x_road.to_numpy(), road.wrap(tr.x.to_numpy(), ring))
    counts = tr.groupby(["policy", "run", "step"], observed=True).size()
    assert (counts == 24).all()  # every vehicle stays on the ring
    if which == "dense_ring":  # nobody changes lanes: 8 per lane, 50 veh/km/lane, throughout
        per_lane = tr.groupby(["policy", "run", "step", "lane"], observed=True).size()
        assert (per_lane == 8).all()
    else:
        assert res.runs.lane_changes.sum() > 0
    assert (tr.groupby(["policy", "run", "vehicle"], observed=True).x.diff().dropna() >= 0).all()


def test_no_vehicle_passes_another_on_the_ring(dense_ring):
    """Within a lane the cyclic order of vehicles never changes: every leader stays the same."""
    tr = dense_ring.trajectories.sort_values(["policy", "run", "step", "vehicle"])
    ring = dense_ring.config.road.length
    for (_, _), g in tr.groupby(["policy", "run"], observed=True):
        steps = g.step.max() + 1
        x = g.x.to_numpy().reshape(steps, -1)
        lane = g.lane.to_numpy().reshape(steps, -1)
        nb = road.neighbours(x, lane, lane, LENGTH, ring)  # one row per step
        assert (nb.leader == nb.leader[0]).all()
        assert (nb.gap > -LENGTH).all()  # never level with or past the leader


def test_every_policy_runs_on_the_ring(changing_ring):
    tr, runs = changing_ring.trajectories, changing_ring.runs
    assert set(runs.policy.astype(str)) == set(POLICIES.split(","))
    assert tr.v.notna().all() and np.isfinite(tr.x).all()
    # Every lane holds several vehicles, so on a ring everyone has a leader at every step.
    assert tr.gap.notna().all()
    sb = tr[(tr.policy == "stackelberg") & (tr.step > 0)]
    assert (sb.decision == DecisionKind.LEADER.name.lower()).all()  # everyone has a follower
    # Each run's mean speed is the mean of its recorded speeds over steps 1..T (the metric sums
    # them across the seam as anywhere else), and the odometer advanced by about that speed.
    moving = tr[tr.step > 0].groupby(["policy", "run"], observed=True).v.mean()
    shown = runs.set_index(["policy", "run"]).mean_speed.loc[moving.index]
    np.testing.assert_allclose(shown.to_numpy(), moving.to_numpy(), rtol=1e-12)
    assert (moving > 1.0).all()  # nobody stood still on a ring with room to drive
    x = tr.sort_values("step").groupby(["policy", "run", "vehicle"], observed=True).x
    travelled = (x.last() - x.first()).groupby(["policy", "run"], observed=True).mean()
    duration = changing_ring.config.n_steps * changing_ring.config.dynamics.dt
    np.testing.assert_allclose(travelled.loc[moving.index] / duration, moving, rtol=0.1)


def test_a_lone_vehicle_has_no_leader_on_the_ring():
    res = ring_run(policies="cegt,idm", duration=1.0, overrides=(
        "vehicles.n_vehicles=3", f"road.length={cegt.config.ring_length(3, 3, 20.0)!r}"))
    assert res.trajectories.gap.isna().all()


def test_coarse_steps_never_pass_through_on_the_ring():
    """dt = 1 s with unbounded braking: the position update alone would jump vehicles."""
    n, k = 12, 150.0
    res = cegt.simulate("ring", policies="cegt,nash", runs=3, seed=4, duration=6.0, overrides=[
        "road.n_lanes=1", f"vehicles.n_vehicles={n}", f"vehicles.density={k}",
        f"road.length={cegt.config.ring_length(n, 1, k)!r}", "dynamics.dt=1.0",
        "dynamics.a_max=inf", "vehicles.speed_low=25", "vehicles.speed_high=30"])
    tr = res.trajectories.sort_values(["policy", "run", "step", "vehicle"])
    for (_, _), g in tr.groupby(["policy", "run"], observed=True):
        x = g.x.to_numpy().reshape(-1, n)
        order = np.argsort(road.wrap(x, res.config.road.length), axis=1)
        # The cyclic order of the single lane is a rotation of the initial one at every step.
        start = order[0].tolist()
        for row in order:
            i = row.tolist().index(start[0])
            assert row.tolist()[i:] + row.tolist()[:i] == start


def test_ring_configuration_errors():
    with pytest.raises(ConfigError, match=r"road.length = 1000.0: .*= 500.0 m"):
        cegt.simulate("ring", overrides=["vehicles.density=40"], runs=1, duration=0.1)
    with pytest.raises(ConfigError, match="multiple of road.n_lanes"):
        cegt.simulate("ring", overrides=["vehicles.n_vehicles=61"], runs=1, duration=0.1)
    with pytest.raises(ConfigError, match="vehicles.density = 250"):
        cegt.simulate("ring", overrides=["vehicles.density=250", "road.length=80"], runs=1,
                      duration=0.1)
    with pytest.raises(ConfigError, match="platoon"):
        cegt.simulate("case1", overrides=["road.periodic=true", "road.length=40"], runs=1)
    res = cegt.simulate("case1", overrides=["road.periodic=true"], runs=1, duration=1.0)
    assert res.trajectories.x_road.max() < 1000.0  # a platoon that fits is fine
