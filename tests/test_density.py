"""`cegt density` end to end: a tiny sweep on the ring through the CLI, its outputs, resume, bad
input, and the same sweep on a Dask LocalCluster, bit for bit."""

from __future__ import annotations

import importlib.util

import pandas as pd
import pytest

from cegt.cli import main
from cegt.experiments.density import METRICS, parse_densities

# Its module fixtures are built on one xdist worker only (`--dist loadgroup`, pyproject.toml).
pytestmark = pytest.mark.xdist_group("test_density")

TINY = ["--densities", "20:60:40", "--policy", "cegt,nash,idm", "--runs", "2", "--seed", "3",
        "--duration", "2", "--set", "vehicles.n_vehicles=12", "--quiet"]
FIGURES = ("fundamental_diagram", "speed_density")


def files(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("density") / "out"
    assert main(["density", *TINY, "--out", str(out)]) == 0
    return out


def test_tiny_sweep_writes_every_output(tiny):
    for name in ("density.csv", "density.md", "density_runs.csv", "density.json"):
        assert (tiny / name).is_file(), name
    for name in FIGURES:
        for ext in ("png", "pdf"):
            assert (tiny / "figures" / f"{name}.{ext}").stat().st_size > 1000
    assert sorted(p.name for p in (tiny / "data").iterdir()) == ["density=20", "density=60"]
    table = pd.read_csv(tiny / "density.csv")
    assert set(table.metric) == set(METRICS) and set(table.policy) == {"cegt", "nash", "idm"}
    assert len(table) == 2 * 3 * len(METRICS)
    assert (table.ci_low <= table["mean"] + 1e-12).all()
    assert (table["mean"] <= table.ci_high + 1e-12).all()
    runs = pd.read_csv(tiny / "density_runs.csv")
    assert len(runs) == 2 * 3 * 2
    # On a ring flow is density times the measured mean speed (veh/h/lane).
    pd.testing.assert_series_equal(runs.flow, 3.6 * runs.density * runs.mean_speed,
                                   check_names=False)
    assert (runs.vehicle_km > 0).all()
    text = (tiny / "density.md").read_text()
    assert "| 20 |" in text and "| 60 |" in text


def test_rerun_skips_finished_densities(tiny, capsys):
    before = {p: p.stat().st_mtime_ns for p in (tiny / "data").rglob("*.parquet")}
    outputs = files(tiny)
    assert main(["density", *[a for a in TINY if a != "--quiet"], "--out", str(tiny)]) == 0
    printed = capsys.readouterr().out
    assert printed.count("complete, skipped") == 2 and " done" not in printed
    assert {p: p.stat().st_mtime_ns for p in before} == before
    assert files(tiny) == outputs  # tables and figures rebuilt identically


def test_a_missing_density_is_recomputed_identically(tiny, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(tiny, copy)
    shutil.rmtree(copy / "data" / "density=60")
    assert main(["density", *TINY, "--out", str(copy)]) == 0
    assert files(copy) == files(tiny)


@pytest.mark.parametrize("args, message", [
    (["--densities", "10:80"], "LOW:HIGH:STEP"),
    (["--densities", "ten"], "LOW:HIGH:STEP"),
    (["--densities", "10:80:0"], "STEP > 0"),
    (["--densities", "100:300:100"], "too high for vehicles.length"),
    (["--densities", "20", "--policy", "cegt,bogus"], "--policy bogus"),
    (["--densities", "20", "--set", "vehicles.density=5"], "--set vehicles.density"),
    (["--densities", "20", "--lanes", "0"], "--lanes 0"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, args, message):
    out = tmp_path / "never"
    assert main(["density", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not out.exists()


def test_density_grids():
    assert parse_densities("10:80:10") == (10, 20, 30, 40, 50, 60, 70, 80)
    assert parse_densities("0.1:0.3:0.1") == (0.1, 0.2, 0.3)
    assert parse_densities("5,12.5") == (5.0, 12.5)


@pytest.mark.skipif(importlib.util.find_spec("dask") is None
                    or importlib.util.find_spec("distributed") is None,
                    reason="dask.distributed is not installed (extra cegt[distributed])")
def test_dask_local_cluster_gives_the_same_outputs_bit_for_bit(tiny, tmp_path):
    out = tmp_path / "dask"
    assert main(["density", *TINY, "--scheduler", "local", "--workers", "2",
                 "--out", str(out)]) == 0
    assert files(out) == files(tiny)
