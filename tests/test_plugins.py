"""Drivers from outside (docs/policies.md): `package.module:Factory` and entry points of group
cegt.policies, for all vehicles and for some; a broken one is one line naming it, exit 2, nothing
written."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import cegt
from cegt import cli
from cegt.config import ConfigError
from cegt.policies import DriverError

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = "examples.slow_follower:SlowFollower"

BROKEN = '''
import numpy as np
from cegt.policies import Decision


class _Base:
    def __init__(self, config):
        self.config, self.name = config, "broken"


class Raises(_Base):
    def decide(self, obs, draws):
        raise ValueError("no speed today")


class WrongShape(_Base):
    def decide(self, obs, draws):
        return Decision(target_speed=obs.v[:, 0])


class NotFinite(_Base):
    def decide(self, obs, draws):
        return Decision(target_speed=np.where(obs.x > obs.x.min(), obs.v, np.nan))


class NotADecision(_Base):
    def decide(self, obs, draws):
        return obs.v


class FactoryRaises:
    def __init__(self, config):
        raise RuntimeError("cannot start")


def no_decide(config):
    return object()


NOT_CALLABLE = 3
'''


@pytest.fixture
def plugins(tmp_path, monkeypatch):
    """A folder on the path with broken drivers, a module that fails on import, and an installed
    distribution (a bare .dist-info, as pip leaves it) declaring entry points of cegt.policies."""
    root = tmp_path / "site"
    root.mkdir()
    (root / "broken_drivers.py").write_text(BROKEN)
    (root / "broken_import.py").write_text("import not_a_module_of_anyone  # noqa\n")
    info = root / "my_drivers-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-drivers\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        f"[cegt.policies]\nslow = {EXAMPLE}\nbroken-ep = broken_import:Driver\n")
    monkeypatch.syspath_prepend(str(root))
    monkeypatch.syspath_prepend(str(REPO))
    return root


def simulate_cli(*args, out):
    return cli.main(["simulate", "--quiet", "--runs", "2", "--duration", "1", *args,
                     "--out", str(out)])


def subprocess_cli(args, pythonpath):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(map(str, pythonpath)))
    return subprocess.run([sys.executable, "-m", "cegt.cli", "simulate", "--quiet", *args],
                          env=env, capture_output=True, text=True, timeout=600, cwd=REPO)


# ---------------------------------------------------------------- working plug-ins


def test_example_driver_through_the_cli(tmp_path):
    out = tmp_path / "out"
    done = subprocess_cli(["--policy", f"{EXAMPLE},cegt", "--runs", "2", "--duration", "2",
                           "--out", str(out)], [REPO / "src", REPO])
    assert done.returncode == 0, done.stderr
    res = cegt.load_results(out)
    mine = res.trajectories.query(f"policy == '{EXAMPLE}'")
    assert set(mine.query("step > 0").decision.astype(str)) == {"external"}
    assert (mine.driver.astype(str) == EXAMPLE).all()
    assert mine.query("step > 0").p_imitation.isna().all() and (mine.a_causal == 0).all()
    # A cautious follower: no collision, and it never exceeds its free speed (0.8 v_max) by more
    # than one step of acceleration.
    assert (res.runs.query(f"policy == '{EXAMPLE}'").collisions == 0).all()
    config = res.config
    assert mine.v.max() <= max(0.8 * config.dynamics.v_max,
                               config.vehicles.speed_high) + 1e-9


def test_example_driver_through_the_api_for_all_and_for_some(plugins):
    every = cegt.simulate("case1", policies=EXAMPLE, runs=2, duration=1.0)
    assert set(every.vehicles.driver.astype(str)) == {EXAMPLE}
    some = cegt.simulate("case1", policies="cegt", runs=2, duration=1.0,
                         overrides=[f'drivers.assign=["3-4={EXAMPLE}"]'])
    drivers = some.vehicles.set_index(["run", "vehicle"]).driver.astype(str)
    assert (drivers.xs(3, level="vehicle") == EXAMPLE).all()
    assert (drivers.xs(1, level="vehicle") == "cegt").all()
    kinds = some.trajectories.query("step > 0").groupby("vehicle").decision.agg(
        lambda d: set(d.astype(str)))
    assert kinds[3] == kinds[4] == {"external"} and kinds[1] <= {"imitation", "mutation"}
    # The same AV 3-4 under the example in a pure run of it start alike (common initial states).
    first = every.trajectories.query("step == 0").v.to_numpy()
    assert np.array_equal(first, some.trajectories.query("step == 0").v.to_numpy())


def test_entry_point_for_all_and_for_some(plugins):
    res = cegt.simulate("case1", policies="slow,idm", runs=2, duration=1.0)
    assert set(res.runs.policy.astype(str)) == {"slow", "idm"}
    direct = cegt.simulate("case1", policies=EXAMPLE, runs=2, duration=1.0)
    a = res.trajectories.query("policy == 'slow'").v.to_numpy()
    assert np.array_equal(a, direct.trajectories.v.to_numpy())  # the same driver by either name
    mixed = cegt.simulate("highway", policies="cegt", runs=1, duration=1.0,
                          overrides=["drivers.share=0.5", "drivers.background=slow"])
    assert (mixed.vehicles.driver.astype(str) == "slow").sum() == 30


def test_entry_point_through_the_cli(plugins, tmp_path):
    out = tmp_path / "out"
    done = subprocess_cli(["--policy", "cegt", "--set", 'drivers.assign=["2=slow"]', "--runs", "2",
                           "--duration", "1", "--out", str(out)], [REPO / "src", REPO, plugins])
    assert done.returncode == 0, done.stderr
    veh = cegt.load_results(out).vehicles
    assert veh.groupby("vehicle").driver.agg(lambda d: set(d.astype(str))).to_dict() == {
        1: {"cegt"}, 2: {"slow"}, 3: {"cegt"}, 4: {"cegt"}}


# ---------------------------------------------------------------- broken plug-ins


BROKEN_CASES = [
    ("broken_drivers:Raises", "decide raised ValueError: no speed today"),
    ("broken_drivers:WrongShape", "target_speed of shape (2,); must be (runs, vehicles) = (2, 4)"),
    ("broken_drivers:NotFinite", "not finite"),
    ("broken_drivers:NotADecision", "not a cegt.policies.Decision"),
    ("broken_drivers:FactoryRaises", "Factory(config) raised RuntimeError: cannot start"),
    ("broken_drivers:no_decide", "has no decide"),
    ("broken_drivers:NOT_CALLABLE", "not callable"),
    ("broken_drivers:Missing", "has no attribute 'Missing'"),
    ("broken_import:Driver", "cannot import broken_import (ModuleNotFoundError"),
    ("no_such_module_anywhere:Driver", "cannot import no_such_module_anywhere"),
    ("broken-ep", "entry point 'broken_import:Driver' of group cegt.policies cannot be loaded"),
]


@pytest.mark.parametrize("name, says", BROKEN_CASES)
@pytest.mark.parametrize("where", ["all", "some"])
def test_broken_driver_is_one_line_exit_2_nothing_written(plugins, tmp_path, capsys, name, says,
                                                         where):
    out = tmp_path / "out"
    args = ["--policy", name] if where == "all" else [
        "--set", f'drivers.assign=["2-3={name}"]']
    assert simulate_cli(*args, out=out) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("cegt simulate: error: ")
    assert f"driver {name!r}" in err and says in err
    assert not out.exists()


def test_broken_driver_leaves_an_existing_folder_as_it_was(plugins, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    assert simulate_cli("--policy", "cegt,broken_drivers:NotFinite", out=out) == 2
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt"]


def test_unknown_name_says_what_is_allowed(plugins, capsys):
    with pytest.raises(ConfigError, match=r"policy 'oracle': unknown driver; allowed: cegt, egt, "
                                          r"nash, stackelberg, idm, scripted, human, "
                                          r"package.module:Factory or an "
                                          r"entry point of group cegt.policies \(.*slow"):
        cegt.simulate("case1", policies="oracle")


def test_broken_driver_through_the_api(plugins, tmp_path):
    with pytest.raises(DriverError, match="driver 'broken_drivers:Raises': decide raised"):
        cegt.simulate("case1", policies="broken_drivers:Raises", runs=1, duration=0.2,
                      out=tmp_path / "out")
    assert not (tmp_path / "out").exists()
    with pytest.raises(DriverError, match="Factory"):
        cegt.simulate("case1", overrides=['drivers.assign=["1=broken_drivers:FactoryRaises"]'])


def test_decisions_of_an_outside_driver_are_checked_field_by_field():
    from cegt.policies import Decision
    from cegt.policies.registry import checked

    v = np.full((2, 3), 10.0)
    full = checked(Decision(target_speed=[[1, 2, 3], [4, 5, 6]], lane_change=True,
                            diagnostics={"mine": 1.0}), (2, 3), "d")
    assert full.target_speed.dtype == np.float64 and full.kind.shape == (2, 3)
    assert np.isnan(full.p_imitation).all() and (full.a_causal == 0).all()
    assert full.lane_change.all() and full.diagnostics["mine"].shape == (2,)
    for bad, says in [
        (Decision(target_speed=v, kind=99), "kind that is not a DecisionKind"),
        (Decision(target_speed=v, kind=300), "not (runs, vehicles)"),
        (Decision(target_speed=v, a_causal=np.inf), "a_causal that is not finite"),
        (Decision(target_speed=v, p_imitation=np.zeros(4)), "not (runs, vehicles) = (2, 3)"),
        (Decision(target_speed=v, lane_change=np.ones((3, 2), bool)), "not (runs, vehicles)"),
        (Decision(target_speed=v.astype(str)), "dtype"),
    ]:
        with pytest.raises(DriverError, match="driver 'd': decide returned .*" + re.escape(says)):
            checked(bad, (2, 3), "d")
