"""Drivers of one's own in the study commands: `cegt sumo`, `cegt density` and `cegt sensitivity`
accept `package.module:Factory` and entry points (docs/policies.md) as `cegt simulate` does, and
a broken or unknown one is one line naming it, exit 2, nothing written."""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd
import pytest

from cegt import sumo
from cegt.cli import main
from cegt.results import load_results

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = "examples.slow_follower:SlowFollower"

needs_sumo = pytest.mark.skipif(
    not sumo.available() and os.environ.get("CEGT_REQUIRE_SUMO") != "1"
    and not os.environ.get("CI"), reason='SUMO extra not installed: pip install "cegt[sumo]"')

# One tiny run of each command; the driver of one's own is named beside a built-in.
COMMANDS = {
    "sumo": ["sumo", "--scenario", "case1", "--runs", "1", "--duration", "1", "--quiet"],
    "density": ["density", "--densities", "30", "--lanes", "1", "--runs", "2", "--duration", "1",
                "--set", "vehicles.n_vehicles=6", "--quiet"],
    "sensitivity": ["sensitivity", "--param", "rewards.safety_base=-100:-50:2", "--scenario",
                    "case1", "--runs", "2", "--duration", "1", "--quiet"],
}
PARAMS = [pytest.param("sumo", marks=needs_sumo), "density", "sensitivity"]


@pytest.fixture
def plugins(tmp_path, monkeypatch):
    """The repository (for examples/) on the path, and an installed distribution (a bare
    .dist-info) declaring the example as entry point `slow` of group cegt.policies."""
    root = tmp_path / "site"
    info = root / "my_drivers-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-drivers\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[cegt.policies]\nslow = {EXAMPLE}\n")
    (root / "broken_import.py").write_text("import not_a_module_of_anyone  # noqa\n")
    monkeypatch.syspath_prepend(str(root))
    monkeypatch.syspath_prepend(str(REPO))
    return root


def policies_run(command: str, out: Path) -> set[str]:
    """The policies whose runs the command's folder holds."""
    if command == "sumo":
        return set(load_results(out).runs.policy.astype(str))
    if command == "density":
        return set(pd.read_csv(out / "density.csv").policy)
    return set(pd.read_csv(out / "sensitivity.csv").policy)


@pytest.mark.parametrize("command", PARAMS)
@pytest.mark.parametrize("name", [EXAMPLE, "slow"])
def test_a_driver_of_ones_own_runs_in_the_command(plugins, tmp_path, command, name):
    built_in = {"sumo": "sumo-krauss", "density": "idm", "sensitivity": "cegt"}[command]
    out = tmp_path / "out"
    assert main([*COMMANDS[command], "--policy", f"{name},{built_in}", "--out", str(out)]) == 0
    assert policies_run(command, out) == {name, built_in}


@pytest.mark.parametrize("command", PARAMS)
@pytest.mark.parametrize("name, says", [
    ("greedy", "greedy"),  # with the ways to name a driver (below)
    ("no_such_module:Driver", "driver 'no_such_module:Driver': cannot import no_such_module"),
    ("examples.slow_follower:Missing", "examples.slow_follower has no attribute 'Missing'"),
    ("broken_import:Driver", "cannot import broken_import (ModuleNotFoundError"),
])
def test_a_broken_or_unknown_driver_is_one_line_exit_2_nothing_written(plugins, tmp_path, capsys,
                                                                       command, name, says):
    out = tmp_path / "out"
    assert main([*COMMANDS[command], "--policy", name, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert says in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert err.startswith(f"cegt {command}: error: ")
    if ":" not in name:
        assert "unknown" in err and "package.module:Factory" in err
    assert not out.exists()


@needs_sumo
def test_the_sumo_bridge_lists_its_own_drivers_and_the_ways_to_name_others(plugins, capsys):
    assert main([*COMMANDS["sumo"], "--policy", "warp-drive", "--out", "unused"]) == 2
    err = capsys.readouterr().err
    assert "--policy warp-drive: unknown" in err
    assert "sumo-krauss" in err and "package.module:Factory" in err and "(slow)" in err
