"""Drivers per vehicle (the [drivers] section, policies.mixed): who drives which vehicle, drawn from
(seed, run) only; each vehicle decided by its own driver; the driver column; defaults unchanged."""

from __future__ import annotations

import math

import numpy as np
import pytest

import cegt
from cegt import fused
from cegt.config import ConfigError, mixes
from cegt.policies import Decision, make_policy
from cegt.policies.mixed import Mixed, assignment, drivers_of
from cegt.random import Draws, Purpose
from cegt.road import neighbours
from cegt.simulate import observe, simulate_batch
from cegt.state import initial_state


def config_of(scenario="highway", *overrides):
    return cegt.api.resolve_config(scenario, overrides=list(overrides))


# ---------------------------------------------------------------- configuration


@pytest.mark.parametrize("overrides, names", [
    (['drivers.assign=["3-x=idm"]'], r"drivers.assign\[0\]"),
    (['drivers.assign=["0=idm"]'], r"drivers.assign\[0\].*1 <= first"),
    (['drivers.assign=["4-3=idm"]'], r"drivers.assign\[0\]"),
    (['drivers.assign=["5=idm"]'], r"drivers.assign\[0\].*n_vehicles = 4"),
    (['drivers.assign=["1-2=idm", "2=egt"]'], r"drivers.assign\[1\].*AV 2 is already assigned"),
    (['drivers.assign=["1=oracle"]'], r"drivers.assign\[0\].*driver 'oracle'.*unknown driver"),
    (["drivers.share=1.5"], "drivers.share"),
    (["drivers.share=-0.1"], "drivers.share"),
    (["drivers.share=0.5", "drivers.background=''"], "drivers.background"),
    (["drivers.share=0.5", "drivers.background=magic"], "drivers.background"),
])
def test_bad_drivers_are_one_error_naming_the_field(overrides, names):
    with pytest.raises(ConfigError, match=names):
        config_of("case1", *overrides)


def test_defaults_do_not_mix_and_keep_the_engine_path():
    config = config_of("case1")
    assert not mixes(config)
    assert type(make_policy("cegt", config)).__name__ == "CEGT"
    mixed = config_of("case1", 'drivers.assign=["3-4=idm"]')
    policy = make_policy("cegt", mixed)
    assert isinstance(policy, Mixed) and policy.drivers == ("cegt", "idm")
    assert fused.supports(config, make_policy("cegt", config), None)
    assert fused.supports(mixed, policy, None)  # a mix of built-ins runs compiled (fused.Loop)
    nash = config_of("case1", 'drivers.assign=["3-4=nash"]')
    assert fused.supports(nash, make_policy("cegt", nash).for_batch(0, np.arange(2)), None)


# ---------------------------------------------------------------- the assignment


@pytest.mark.parametrize("share", [0.0, 0.3, 0.5, 0.77, 1.0])
@pytest.mark.parametrize("assign", [(), ("1-5=egt", "60=nash")])
def test_share_gives_exact_counts_per_run(share, assign):
    overrides = [f"drivers.share={share}", f"drivers.assign={list(assign)!r}".replace("'", '"')]
    config = config_of("highway", *overrides)
    codes = assignment(config, "cegt", 3, np.arange(40))
    names = drivers_of(config, "cegt")
    fixed = 6 if assign else 0
    want = math.floor(share * (60 - fixed) + 0.5)
    assert ((codes == 0).sum(axis=1) == want).all()
    if assign:
        assert (codes[:, :5] == names.index("egt")).all() and (codes[:, 59] == names.index("nash")).all()
    if 0 < want < 60 - fixed:  # the share's vehicles differ between runs
        assert len({tuple(row) for row in (codes == 0)}) > 1


def test_assignment_depends_on_seed_and_run_only():
    config = config_of("highway", "drivers.share=0.3")
    every = assignment(config, "cegt", 7, np.arange(12))
    for runs in (np.arange(5, 12), np.array([11, 0, 4])):
        assert np.array_equal(assignment(config, "cegt", 7, runs), every[runs])
    assert np.array_equal(assignment(config, "nash", 7, np.arange(12)), every)  # any policy
    assert not np.array_equal(assignment(config, "cegt", 8, np.arange(12)), every)
    # The share's vehicles are those with the smallest DRIVER draws of their run.
    u = cegt.random.uniform(7, np.arange(12)[:, None], 0, np.arange(60)[None, :], Purpose.DRIVER)
    assert np.array_equal(every == 0, u <= np.sort(u, axis=1)[:, [17]])


def test_highway_share_drives_the_decisions_and_the_driver_column():
    res = cegt.simulate("highway", policies="cegt,egt", runs=3, seed=2, duration=1.0,
                        overrides=["drivers.share=0.3", "drivers.background=idm"], batch_size=2)
    veh = res.vehicles
    assert list(veh.driver.cat.categories) == ["cegt", "egt", "idm"]
    for policy in ("cegt", "egt"):
        mine = veh[veh.policy == policy]
        counts = (mine.driver.astype(str) == policy).groupby(mine.run).sum()
        assert (counts == 18).all()  # round(0.3 * 60)
        assert set(mine.driver.astype(str)) == {policy, "idm"}
    # The same vehicles are the policy's in both comparisons (common assignment).
    under = veh.driver.astype(str) != "idm"
    assert np.array_equal(under[veh.policy == "cegt"].to_numpy(), under[veh.policy == "egt"].to_numpy())
    traj = res.trajectories.query("step > 0")
    joined = traj.merge(veh[["policy", "run", "vehicle", "driver"]], on=["policy", "run", "vehicle"],
                        suffixes=("", "_v"))
    assert (joined.driver.astype(str) == joined.driver_v.astype(str)).all()
    kind = joined.decision.astype(str)
    idm = joined.driver.astype(str) == "idm"
    assert (kind[idm] == "idm").all() and kind[~idm].isin(["imitation", "mutation"]).all()
    assert (joined.p_imitation[idm].isna()).all() and (joined.a_causal[idm] == 0).all()


def test_case1_assign_gives_the_named_avs_their_driver():
    res = cegt.simulate("case1", policies="cegt", runs=2, duration=1.0,
                        overrides=['drivers.assign=["3-4=idm"]'])
    by_av = res.vehicles.groupby("vehicle").driver.agg(lambda d: set(d.astype(str)))
    assert by_av.to_dict() == {1: {"cegt"}, 2: {"cegt"}, 3: {"idm"}, 4: {"idm"}}
    assert set(res.runs.policy.astype(str)) == {"cegt"}


def test_pure_runs_have_the_policy_as_driver():
    res = cegt.simulate("case1", policies="cegt,idm", runs=2, duration=0.5)
    for table in (res.vehicles, res.trajectories):
        assert (table.driver.astype(str) == table.policy.astype(str)).all()


# ---------------------------------------------------------------- each vehicle its own driver


def _batch(config, policy, runs=4, seed=5):
    return simulate_batch(config, make_policy(policy, config), seed, np.arange(runs)).trajectories


def test_a_mix_of_one_driver_is_that_drivers_pure_run():
    """Every vehicle assigned to IDM (lane changes by MOBIL included): the pure IDM run, bit for
    bit, whichever policy is under test."""
    mixed = config_of("case2", 'drivers.assign=["1-4=idm"]', "dynamics.duration=6")
    pure = config_of("case2", "dynamics.duration=6")
    want, got = _batch(pure, "idm"), _batch(mixed, "cegt")
    assert want["lane_changes"].max() > 0  # the changer did change lanes
    for field in want:
        assert np.array_equal(got[field], want[field], equal_nan=True), field


def test_vehicles_in_front_decide_as_in_the_pure_run():
    """AV 1-2 on IDM in front of CEGT vehicles see what they see in a pure IDM run (IDM looks
    only ahead), so they move identically until a collision involves them."""
    mixed = config_of("case1", 'drivers.assign=["1-2=idm"]')
    pure = config_of("case1")
    got, want = _batch(mixed, "cegt", 6), _batch(pure, "idm", 6)
    hit = np.cumsum(got["in_collision"][:, :, :2] | want["in_collision"][:, :, :2], axis=0) > 0
    same = ~hit  # (steps, runs, 2)
    assert same.sum() > same.size / 2  # most steps are compared
    for field in ("x", "v", "a", "kind"):
        assert np.array_equal(got[field][:, :, :2][same], want[field][:, :, :2][same]), field
    assert not np.array_equal(got["v"][:, :, 2:], want["v"][:, :, 2:])  # the others are CEGT


class Spy:
    """A driver that keeps the draws it was given (a test double)."""

    seen: list[np.ndarray] = []

    def __init__(self, config):
        self.config, self.name = config, "spy"

    def decide(self, obs, draws):
        Spy.seen.append(draws.uniform(Purpose.STRATEGY))
        return Decision(target_speed=obs.v)


def test_a_drivers_draws_are_those_of_its_pure_run():
    name = f"{__name__}:Spy"
    Spy.seen.clear()
    _batch(config_of("case1", f"run.policies=['{name}']", "dynamics.duration=1"), name)
    pure = Spy.seen[:]
    Spy.seen.clear()
    _batch(config_of("case1", 'drivers.assign=["3-4=idm"]', "dynamics.duration=1"), name)
    assert len(pure) == len(Spy.seen) == 10
    for a, b in zip(pure, Spy.seen, strict=True):
        assert np.array_equal(a, b)


def test_lane_changes_are_decided_by_the_driver_that_has_them():
    config = config_of("case2", 'drivers.assign=["3=idm"]')
    policy = make_policy("cegt", config).for_batch(0, np.arange(3))
    state = initial_state(config, 0, np.arange(3))
    nb = neighbours(state.x, state.lane, state.target_lane, 5.0)
    obs = observe(config, state, state.x, state.lane, state.target_lane, nb, np.zeros((3, 4)),
                  np.zeros(3), state.lane * 3.5)
    d = policy.decide(obs, Draws(0, np.arange(3), 4, 1))
    assert d.lane_change is not None and d.lane_change_own is not None
    assert d.lane_change_own[:, 2].all() and not d.lane_change_own[:, [0, 1, 3]].any()
    assert not d.lane_change[:, [0, 1, 3]].any()


def test_streamed_folder_has_the_drivers_of_memory_and_sub_policy_diagnostics(tmp_path):
    args = dict(policies="cegt,egt", runs=3, seed=4, duration=0.5,
                overrides=['drivers.assign=["1-2=nash"]', "drivers.share=0.5"])
    memory = cegt.simulate("case1", **args)
    cegt.simulate("case1", out=tmp_path / "out", batch_size=2, **args)
    folder = cegt.load_results(tmp_path / "out")
    for table in ("trajectories", "vehicles"):
        a, b = getattr(memory, table), getattr(folder, table)
        assert list(a.driver.astype(str)) == list(b.driver.astype(str))
    assert set(memory.vehicles.query("vehicle <= 2").driver.astype(str)) == {"nash"}
    # Of AV 3-4, exactly one per run is the policy's (round(0.5 * 2)), the other IDM's.
    rest = memory.vehicles.query("vehicle > 2").driver.astype(str)
    assert ((rest != "idm").groupby([memory.vehicles.policy, memory.vehicles.run]).sum()
            .dropna() == 1).all()
    assert "nash_converged" in memory.steps.columns  # a driver's diagnostics keep their names
    assert memory.steps.query("step > 0").nash_converged.notna().all()
