"""Bad input, systematically: every malformed command line, TOML file, `--set` override and results
folder gets one line naming what is wrong, exit code 2, no traceback, and nothing written.

The table below is the contract; `test_malformed_input` runs each row through `cegt.cli.main` with
stderr captured and compares a snapshot of the scratch folder before and after. The property tests
at the end feed mutated valid configurations to `from_dict` and `--set` (Config or ConfigError,
never anything else), and simulate whatever they accept.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cegt
from cegt import ConfigError
from cegt.cli import main
from cegt.config import SECTIONS, Config, apply_overrides, from_dict, to_dict
from cegt.experiments.job import JOB_FILE
from cegt.results import sha256

from .test_robustness import check_numbers

SIM = ["simulate", "--quiet", "--duration", "1", "--runs", "1", "--out", "{out}"]


def sim(*extra: str) -> list[str]:
    return [*SIM, *extra]


Setup = Callable[[Path, Callable[[str], Path]], None]  # (scratch folder, fixture by name)


def toml(text: str) -> Setup:
    def setup(tmp: Path, fixture) -> None:
        (tmp / "c.toml").write_text(text, encoding="utf-8")
    return setup




# ---------------------------------------------------------------- folders to break


@pytest.fixture(scope="module")
def sim_folder(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "s"
    assert main(["simulate", "--scenario", "case2", "--policy", "cegt,idm", "--runs", "2",
                 "--duration", "1", "--quiet", "--out", str(out)]) == 0
    return out


def _edit_json(path: Path, **changes) -> None:
    data = json.loads(path.read_text())
    data.update(changes)
    path.write_text(json.dumps(data))


def _rewrite_table(folder: Path, name: str, edit) -> None:
    """Change a table and re-sign it, as a folder from another version would look."""
    table = edit(pd.read_parquet(folder / f"{name}.parquet"))
    table.to_parquet(folder / f"{name}.parquet", index=False)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["files"][f"{name}.parquet"] = sha256(folder / f"{name}.parquet")
    (folder / "manifest.json").write_text(json.dumps(manifest))


def broken_paper(mutate: Callable[[Path], None]) -> Setup:
    """A copy of the session's finished `cegt paper` folder (conftest's `paper_folder`, shared with
    test_paper) at tmp/p, then `mutate(tmp/p)`."""
    def setup(tmp: Path, fixture) -> None:
        shutil.copytree(fixture("paper_folder"), tmp / "p")
        mutate(tmp / "p")
    return setup


def unsigned(mutate: Callable[[Path], None]) -> Callable[[Path], None]:
    """`mutate`, in a folder whose top-level manifest is gone (interrupted while building its
    outputs), so that the experiment folder's own check is the one that speaks."""
    def both(p: Path) -> None:
        (p / "manifest.json").unlink()
        mutate(p)
    return both


def broken_sim(mutate: Callable[[Path], None]) -> Setup:
    """A copy of a finished `cegt simulate` folder at tmp/s, then `mutate(tmp/s)`."""
    def setup(tmp: Path, fixture) -> None:
        shutil.copytree(fixture("sim_folder"), tmp / "s")
        mutate(tmp / "s")
    return setup


# ---------------------------------------------------------------- the table


@dataclass(frozen=True)
class Case:
    id: str
    argv: list[str]
    names: str  # a fragment the one-line message must contain (the field, option or file)
    setup: Setup | None = None


def _case(id, argv, names, setup=None):
    return pytest.param(Case(id, argv, names, setup), id=id)


def _toml_case(id, text, names):
    """`cegt simulate --scenario c.toml` with the given file."""
    return _case(id, sim("--scenario", "{tmp}/c.toml"), names, toml(text))


def _unlink(name):
    return lambda folder: (folder / name).unlink()


def _rmtree(name):
    return lambda folder: shutil.rmtree(folder / name)


def _file(tmp, fixture):
    (tmp / "file").write_text("not a folder")


CASES = [
    # ---- command line
    _case("runs-zero", sim("--runs", "0"), "--runs"),
    _case("runs-negative", sim("--runs", "-3"), "--runs"),
    _case("runs-not-a-number", sim("--runs", "ten"), "--runs"),
    _case("seed-negative", sim("--seed", "-1"), "--seed"),
    _case("seed-beyond-64-bits", sim("--seed", str(2**64)), "run.seed"),
    _case("duration-zero", sim("--duration", "0"), "--duration"),
    _case("duration-nan", sim("--duration", "nan"), "--duration"),
    _case("duration-infinite", sim("--duration", "inf"), "dynamics.duration"),
    _case("batch-size-zero", sim("--batch-size", "0"), "--batch-size"),
    _case("unknown-scenario", sim("--scenario", "case9"), "scenario 'case9'"),
    _case("missing-toml", sim("--scenario", "{tmp}/none.toml"), "none.toml"),
    _case("unknown-policy", sim("--policy", "cegt,greedy"), "policy 'greedy'"),
    _case("policy-twice", sim("--policy", "egt,egt"), "named twice"),
    _case("policy-empty", sim("--policy", ""), "policy ''"),
    _case("unknown-option", sim("--frobnicate"), "--frobnicate"),
    _case("out-is-a-file", ["simulate", "--quiet", "--out", "{tmp}/file"], "is a file", _file),
    _case("out-below-a-file", ["simulate", "--quiet", "--out", "{tmp}/file/sub"],
          "is not writable", _file),
    _case("paper-workers-zero", ["paper", "--workers", "0", "--out", "{out}"], "--workers"),
    _case("paper-runs-zero", ["paper", "--runs-collisions", "0", "--out", "{out}"],
          "--runs-collisions"),
    _case("paper-seed-negative", ["paper", "--seed", "-2", "--out", "{out}"], "--seed"),
    _case("paper-out-is-a-file", ["paper", "--out", "{tmp}/file"], "is a file", _file),
    _case("config-unknown-scenario", ["config", "case0"], "scenario 'case0'"),
    _case("config-bad-set", ["config", "case1", "--set", "dynamics.dt=0"], "dynamics.dt"),
    # ---- --set overrides
    _case("set-no-equals", sim("--set", "dynamics.dt"), "section.field=value"),
    _case("set-no-section", sim("--set", "dt=0.1"), "section.field"),
    _case("set-unknown-section", sim("--set", "engine.dt=0.1"), "unknown section"),
    _case("set-unknown-field", sim("--set", "dynamics.step=0.1"), "dynamics.step"),
    _case("set-dt-negative", sim("--set", "dynamics.dt=-0.1"), "dynamics.dt"),
    _case("set-dt-zero", sim("--set", "dynamics.dt=0"), "dynamics.dt"),
    _case("set-dt-nan", sim("--set", "dynamics.dt=nan"), "dynamics.dt"),
    _case("set-dt-infinite", sim("--set", "dynamics.dt=inf"), "dynamics.dt"),
    _case("set-dt-a-word", sim("--set", "dynamics.dt=fast"), "dynamics.dt"),
    _case("set-dt-empty", sim("--set", "dynamics.dt="), "dynamics.dt"),
    _case("set-dt-longer-than-duration", sim("--set", "dynamics.dt=5"), "dynamics.dt"),
    _case("set-v-max-minus-inf", sim("--set", "dynamics.v_max=-inf"), "dynamics.v_max"),
    _case("set-v-min-above-v-max", sim("--set", "dynamics.v_min=40"), "dynamics.v_min"),
    _case("set-a-min-positive", sim("--set", "dynamics.a_min=2"), "dynamics.a_min"),
    _case("set-zero-vehicles", sim("--set", "vehicles.n_vehicles=0"), "vehicles.n_vehicles"),
    _case("set-fractional-vehicles", sim("--set", "vehicles.n_vehicles=2.5"),
          "vehicles.n_vehicles"),
    _case("set-boolean-vehicles", sim("--set", "vehicles.n_vehicles=true"),
          "vehicles.n_vehicles"),
    _case("set-negative-length", sim("--set", "vehicles.length=-5"), "vehicles.length"),
    _case("set-speed-low-above-high", sim("--set", "vehicles.speed_low=25"),
          "vehicles.speed_low"),
    _case("set-lane-out-of-range", sim("--set", "vehicles.initial_lanes=[0,0,3,0]"),
          "vehicles.initial_lanes[2]"),
    _case("set-lane-negative", sim("--set", "vehicles.initial_lanes=[0,-1,0,0]"),
          "vehicles.initial_lanes"),
    _case("set-lanes-one-per-vehicle", sim("--set", "vehicles.initial_lanes=[0,0]"),
          "vehicles.initial_lanes"),
    _case("set-lanes-a-string-inside", sim("--set", "vehicles.initial_lanes=[0,'a',0,0]"),
          "vehicles.initial_lanes[1]"),
    _case("set-zero-lanes", sim("--set", "road.n_lanes=0"), "road.n_lanes"),
    _case("set-one-lane-under-a-changer", sim("--scenario", "case2", "--set", "road.n_lanes=1"),
          "vehicles.target_lanes[0]"),
    _case("set-changer-beyond-the-vehicles",
          sim("--scenario", "case2", "--set", "vehicles.lane_changers=[7]"),
          "vehicles.lane_changers[0]"),
    _case("set-changer-zero", sim("--scenario", "case2", "--set", "vehicles.lane_changers=[0]"),
          "vehicles.lane_changers"),
    _case("set-changer-twice", sim("--scenario", "case2", "--set",
                                   "vehicles.lane_changers=[3,3]", "--set",
                                   "vehicles.target_lanes=[1,1]"), "vehicles.lane_changers"),
    _case("set-changer-without-target",
          sim("--scenario", "case2", "--set", "vehicles.target_lanes=[]"), "vehicles.target_lanes"),
    _case("set-target-lane-out-of-range",
          sim("--scenario", "case2", "--set", "vehicles.target_lanes=[5]"),
          "vehicles.target_lanes[0]"),
    _case("set-density-too-high-for-the-length",
          sim("--scenario", "highway", "--set", "vehicles.density=400"), "vehicles.density"),
    _case("set-unknown-placement", sim("--set", "vehicles.placement=grid"), "vehicles.placement"),
    _case("set-no-policies", sim("--set", "run.policies=[]"), "run.policies"),
    _case("set-gamma-one", sim("--set", "rewards.gamma=1"), "rewards.gamma"),
    _case("set-positive-collision-penalty", sim("--set", "rewards.collision_penalty=50"),
          "rewards.collision_penalty"),
    _case("set-probability-above-one", sim("--set", "lane_change.probability=1.5"),
          "lane_change.probability"),
    _case("set-negative-window", sim("--set", "causal.window=-1"), "causal.window"),
    _case("set-slowdown-nan", sim("--set", "collision.slowdown=nan"), "collision.slowdown"),
    _case("set-zero-iterations", sim("--set", "nash.max_iterations=0"), "nash.max_iterations"),
    # ---- TOML files
    _toml_case("toml-malformed", "[dynamics\ndt = 0.1\n", "malformed TOML"),
    _toml_case("toml-duplicate-key", "[dynamics]\ndt = 0.1\ndt = 0.2\n", "'dt = 0.2'"),
    _toml_case("toml-duplicate-section", "[road]\nn_lanes = 2\n[road]\nn_lanes = 3\n",
               "'[road]'"),
    _toml_case("toml-unknown-section", "[engine]\ndt = 0.1\n", "[engine]"),
    _toml_case("toml-unknown-field", "[dynamics]\nstep = 0.1\n", "dynamics.step"),
    _toml_case("toml-string-for-number", '[dynamics]\ndt = "0.1"\n', "dynamics.dt"),
    _toml_case("toml-section-not-a-table", "dynamics = 3\n", "[dynamics]"),
    _toml_case("toml-nan", "[dynamics]\ndt = nan\n", "dynamics.dt"),
    _toml_case("toml-infinite-length", "[vehicles]\nlength = inf\n", "vehicles.length"),
    _toml_case("toml-scenario-name-a-list", "[scenario]\nname = [1]\n", "scenario.name"),
    _toml_case("toml-policy-twice", '[run]\npolicies = ["cegt", "cegt"]\n',
               "run.policies"),
    _toml_case("toml-unknown-policy", '[run]\npolicies = ["cegt", "oracle"]\n',
               "run.policies"),
    _toml_case("toml-zero-vehicles", "[vehicles]\nn_vehicles = 0\n", "vehicles.n_vehicles"),
    _toml_case("toml-too-large-integer", "[vehicles]\nwidth = 1" + "0" * 400 + "\n",
               "vehicles.width"),
    _case("toml-not-utf8", sim("--scenario", "{tmp}/c.toml"), "c.toml",
          lambda tmp, _: (tmp / "c.toml").write_bytes(b"\xff\xfe[dynamics]\n")),
    _case("toml-a-folder-without-config", sim("--scenario", "{tmp}/d"), "no such file",
          lambda tmp, _: (tmp / "d").mkdir()),
    # ---- cegt report on a broken `cegt paper` folder
    _case("report-no-folder", ["report", "{tmp}/none"], "no such folder"),
    _case("report-not-a-paper-folder", ["report", "{tmp}"], "not a `cegt paper` folder"),
    _case("report-other-version", ["report", "{tmp}/p", "--quiet"], "written by cegt 0.0.1",
          broken_paper(lambda p: _edit_json(p / JOB_FILE, cegt_version="0.0.1"))),
    _case("report-job-not-json", ["report", "{tmp}/p", "--quiet"], JOB_FILE,
          broken_paper(lambda p: (p / JOB_FILE).write_text("{runs: 3"))),
    _case("report-job-wrong-type", ["report", "{tmp}/p", "--quiet"], "runs_collisions",
          broken_paper(lambda p: _edit_json(p / JOB_FILE, runs_collisions="many"))),
    _case("report-job-edited", ["report", "{tmp}/p", "--quiet"], "job.json does not match",
          broken_paper(lambda p: _edit_json(p / JOB_FILE, seed=5))),
    _case("report-experiment-deleted", ["report", "{tmp}/p", "--quiet"], "case1",
          broken_paper(_rmtree("data/case1"))),
    _case("report-table-deleted", ["report", "{tmp}/p", "--quiet"], "runs.parquet",
          broken_paper(_unlink("data/case2_p200/runs.parquet"))),
    _case("report-manifest-deleted", ["report", "{tmp}/p", "--quiet"], "manifest.json",
          broken_paper(_unlink("data/lane_change/manifest.json"))),
    _case("report-table-tampered", ["report", "{tmp}/p", "--quiet"], "does not match",
          broken_paper(lambda p: (p / "data/case1/steps.parquet").write_bytes(b"PAR1"))),
    _case("report-manifest-escapes", ["report", "{tmp}/p", "--quiet"], "outside the folder",
          broken_paper(unsigned(lambda p: _edit_json(p / "data/case1/manifest.json",
                                                     files={"../../../etc/passwd": "0" * 64})))),
    _case("report-data-other-version", ["report", "{tmp}/p", "--quiet"], "written by cegt 9.9",
          broken_paper(unsigned(lambda p: _edit_json(p / "data/case2_p300/manifest.json",
                                                     cegt_version="9.9")))),
    # ---- cegt animate on a broken results folder
    _case("animate-no-folder", ["animate", "{tmp}/none", "-o", "{tmp}/a.gif"], "no such"),
    _case("animate-not-gif", ["animate", "{tmp}/s", "-o", "{tmp}/a.png"], "-o",
          broken_sim(lambda s: None)),
    _case("animate-output-a-folder", ["animate", "{tmp}/s", "-o", "{tmp}/s.gif"], "is a folder",
          broken_sim(lambda s: (s.parent / "s.gif").mkdir())),
    _case("animate-fps-zero", ["animate", "{tmp}/s", "-o", "{tmp}/a.gif", "--fps", "0"],
          "--fps", broken_sim(lambda s: None)),
    _case("animate-unknown-run", ["animate", "{tmp}/s", "-o", "{tmp}/a.gif", "--run", "9"],
          "--run 9", broken_sim(lambda s: None)),
    _case("animate-unknown-policy", ["animate", "{tmp}/s", "-o", "{tmp}/a.gif", "--policy",
                                     "nash"], "--policy nash", broken_sim(lambda s: None)),
    _case("animate-half-deleted", ["animate", "{tmp}/s", "-o", "{tmp}/a.gif"],
          "trajectories.parquet", broken_sim(_unlink("trajectories.parquet"))),
    _case("animate-no-manifest", ["animate", "{tmp}/s", "-o", "{tmp}/a.gif"], "manifest.json",
          broken_sim(_unlink("manifest.json"))),
    _case("animate-other-version", ["animate", "{tmp}/s", "-o", "{tmp}/a.gif"],
          "written by cegt 0.0.1",
          broken_sim(lambda s: _edit_json(s / "manifest.json", cegt_version="0.0.1"))),
    _case("animate-table-lacks-a-column", ["animate", "{tmp}/s", "-o", "{tmp}/a.gif"],
          "lacks column(s) y", broken_sim(lambda s: _rewrite_table(
              s, "trajectories", lambda t: t.drop(columns=["y"])))),
    _case("animate-config-edited", ["animate", "{tmp}/s", "-o", "{tmp}/a.gif"], "config.toml",
          broken_sim(lambda s: (s / "config.toml").write_text("[dynamics]\ndt = 0\n"))),
]


def snapshot(folder: Path) -> dict[str, str]:
    """Every path below `folder` with a digest of its content (folders: 'dir')."""
    out = {}
    for path in sorted(folder.rglob("*")):
        rel = str(path.relative_to(folder))
        out[rel] = "dir" if path.is_dir() else hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    try:
        rc = main(argv)
    except SystemExit as exit_:  # argparse's own errors
        rc = exit_.code
    return rc, capsys.readouterr().err


def test_the_table_is_large_and_its_ids_unique():
    ids = [p.values[0].id for p in CASES]
    assert len(ids) == len(set(ids)) and len(ids) >= 30
    assert {p.values[0].argv[0] for p in CASES} >= {"simulate", "paper", "report", "animate",
                                                    "config"}


@pytest.mark.parametrize("case", CASES)
def test_malformed_input(case: Case, tmp_path, capsys, request):
    if case.setup is not None:
        case.setup(tmp_path, request.getfixturevalue)
    argv = [a.format(tmp=tmp_path, out=tmp_path / "out") for a in case.argv]
    before = snapshot(tmp_path)
    rc, err = run_cli(argv, capsys)
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and "error:" in lines[0]
    assert case.names in lines[0], lines[0]
    assert not (tmp_path / "out").exists()
    assert snapshot(tmp_path) == before  # nothing written, nothing changed


def test_the_real_program_prints_one_line(tmp_path):
    """The installed entry point (not only `main`) ends a bad run with one line and exit 2."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "cegt.cli", "simulate", "--runs", "many",
                           "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "--runs" in proc.stderr
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------- mutations of valid configs


NASTY = (st.sampled_from([math.nan, math.inf, -math.inf, 0, -1, 0.0, -0.0, 1e-300, 1e300, 2**63,
                          -2**63, 2**64, 10**30, True, False, "", "nan", "0.1", "cegt",
                          [], [0], [1, 1], [-1], [0, 1, 2, 3], {}, {"x": 1}, [[1]]])
         | st.integers() | st.floats() | st.text(max_size=4)
         | st.lists(st.integers(-3, 8), max_size=5))
FIELDS = [(s, f.name) for s, cls in SECTIONS.items() for f in dataclasses.fields(cls)]


def plausible(value):
    """A value near the current one, often still valid: scaled numbers, small integers and lists,
    flipped booleans, the known words of a choice."""
    if isinstance(value, bool):
        return st.booleans()
    if isinstance(value, int):
        return st.integers(0, 6) | st.integers(-1, 3).map(lambda k: value + k)
    if isinstance(value, float):
        return st.floats(0, 3).map(lambda k: value * k) | st.floats(-1, 40, allow_nan=False)
    if isinstance(value, tuple):
        return st.lists(st.integers(0, 4), max_size=5)
    return st.sampled_from(["platoon", "density", "cegt", "case2", "x"])


@st.composite
def mutated(draw):
    """A preset's full configuration with a few fields replaced, deleted or added."""
    data = to_dict(cegt.preset(draw(st.sampled_from(sorted(cegt.PRESETS)))))
    for _ in range(draw(st.integers(1, 3))):
        section, name = draw(st.sampled_from(FIELDS))
        action = draw(st.sampled_from(["replace", "replace", "replace", "delete", "add"]))
        if action == "replace":
            data[section][name] = draw(NASTY | plausible(data[section].get(name)))
        elif action == "delete":
            data[section].pop(name, None)
        else:
            data[section][draw(st.text(min_size=1, max_size=5))] = draw(NASTY)
    return data


def _small_enough(config: Config) -> bool:
    return (config.vehicles.n_vehicles <= 40 and config.road.n_lanes <= 200
            and config.n_steps * config.vehicles.n_vehicles <= 40_000
            and config.evolution.trial_range / config.evolution.trial_step <= 400
            and config.causal.window <= 10_000 and config.nash.max_iterations <= 100)


MUTATIONS = settings(max_examples=int(os.environ.get("CEGT_EXAMPLES", 150)), deadline=None,
                     database=None, suppress_health_check=[HealthCheck.too_slow])


@MUTATIONS
@given(data=mutated())
def test_mutated_config_is_a_valid_config_or_config_error(data):
    try:
        config = from_dict(data)
    except ConfigError as err:
        assert str(err)
        return
    assert isinstance(config, Config) and from_dict(to_dict(config)) == config


@MUTATIONS
@given(base=st.sampled_from(sorted(cegt.PRESETS)), field=st.sampled_from(FIELDS),
       text=st.sampled_from(["nan", "inf", "-inf", "0", "-1", "1e400", "[]", "[1,2]", "true",
                             "\"\"", "{a=1}", "1_000", "0x10", "2.5", "'x'", "[[0]]", "="])
       | st.text(max_size=6))
def test_any_set_override_is_a_valid_config_or_config_error(base, field, text):
    section, name = field
    try:
        config = apply_overrides(cegt.preset(base), [f"{section}.{name}={text}"])
    except ConfigError as err:
        assert str(err)
        return
    assert isinstance(config, Config)


@settings(max_examples=int(os.environ.get("CEGT_EXAMPLES", 60)), deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(data=mutated(), policy=st.sampled_from(["cegt", "egt", "nash", "stackelberg", "idm"]))
def test_an_accepted_config_simulates_without_error(data, policy):
    """Whatever validation lets through runs: a few steps, every recorded number as documented."""
    try:
        config = from_dict(data)
    except ConfigError:
        return
    try:
        config = config.replace(dynamics=dataclasses.replace(config.dynamics,
                                                             duration=3 * config.dynamics.dt))
    except ConfigError:
        return
    if not _small_enough(config):
        return
    res = cegt.simulate(config, policies=[policy], runs=2, seed=1)
    check_numbers(res)
    v = res.trajectories.v
    assert (v >= config.dynamics.v_min).all() and (v <= config.dynamics.v_max).all()
