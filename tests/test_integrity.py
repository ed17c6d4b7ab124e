"""Output integrity and safety of inputs: bit-identical results whatever the batching, every file
written through a temporary name and a rename, manifests that catch any change, configuration
that is data only, and names derived from data that cannot leave the output folder."""

from __future__ import annotations

import ast
import json
import os
from pathlib import Path

import pytest

import cegt
import cegt.results
from cegt.cli import main
from cegt.experiments.paper import Experiment, run_all
from cegt.results import ResultsError, inside, verify

from .conftest import file_contents

PACKAGE = Path(cegt.__file__).parent


# ---------------------------------------------------------------- determinism


def test_run_batchings_give_identical_files(tmp_path):
    """`cegt simulate --batch-size` cuts the work, never the numbers: every file is the same
    bytes (manifest included) for one run at a time, uneven batches and all runs together."""
    args = ["simulate", "--scenario", "case2", "--policy", "cegt,egt,nash,stackelberg,idm",
            "--runs", "5", "--seed", "13", "--duration", "2", "--quiet"]
    outputs = []
    for batch in (None, "1", "2", "5"):
        out = tmp_path / f"b{batch}"
        assert main([*args, "--out", str(out), *(["--batch-size", batch] if batch else [])]) == 0
        outputs.append(file_contents(out))
    assert all(o == outputs[0] for o in outputs[1:])
    assert set(outputs[0]) == {"config.toml", "manifest.json", "runs.parquet", "steps.parquet",
                               "trajectories.parquet", "vehicles.parquet"}


# ---------------------------------------------------------------- atomic writes


@pytest.fixture
def renames(monkeypatch):
    """Every rename target of os.replace while the test runs (in order)."""
    seen: list[Path] = []
    original = os.replace

    def recording(src, dst, *args, **kwargs):
        original(src, dst, *args, **kwargs)
        seen.append(Path(dst).resolve())
    monkeypatch.setattr(os, "replace", recording)
    return seen


def test_simulate_and_animate_write_every_file_through_a_rename(tmp_path, renames):
    out = tmp_path / "s"
    assert main(["simulate", "--scenario", "case2", "--runs", "2", "--duration", "2", "--quiet",
                 "--out", str(out)]) == 0
    gif = tmp_path / "gif" / "run.gif"
    assert main(["animate", str(out), "-o", str(gif), "--fps", "5"]) == 0
    written = {p.resolve() for p in out.iterdir()} | {gif.resolve()}
    assert written <= set(renames), written - set(renames)
    assert renames[-2] == (out / "manifest.json").resolve()  # the manifest is the folder's last
    assert not [p for p in tmp_path.rglob("*.tmp")]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "table.txt"
    cegt.results.write_text(path, "old\n")

    def half(tmp):
        tmp.write_text("half a fi")
        raise OSError(28, "No space left on device")
    with pytest.raises(OSError):
        cegt.results.atomic_write(path, half)
    assert path.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["table.txt"]


def test_save_clears_temporaries_a_killed_writer_left(tmp_path):
    res = cegt.simulate("case1", runs=1, duration=0.5)
    out = tmp_path / "s"
    out.mkdir()
    (out / ".trajectories.parquet.abc123.tmp").write_bytes(b"PAR1 half")
    res.save(out)
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*.tmp"))
    verify(out)


# ---------------------------------------------------------------- manifests


def test_manifest_catches_any_change_in_any_file(tmp_path):
    out = tmp_path / "s"
    cegt.simulate("case1", runs=1, duration=0.5).save(out)
    names = json.loads((out / "manifest.json").read_text())["files"]
    assert set(names) == {"config.toml", "runs.parquet", "steps.parquet", "trajectories.parquet",
                          "vehicles.parquet"}
    for name in names:
        original = (out / name).read_bytes()
        flipped = bytearray(original)
        flipped[len(flipped) // 2] ^= 1  # one bit
        (out / name).write_bytes(bytes(flipped))
        with pytest.raises(ResultsError, match=name):
            cegt.load_results(out)
        (out / name).write_bytes(original)
    cegt.load_results(out)


# ---------------------------------------------------------------- safety of inputs


def _source_files():
    return sorted(PACKAGE.rglob("*.py"))


def test_no_pickle_and_no_code_execution_on_stored_data():
    """Configuration is TOML and tables are Parquet: nothing read from disk is unpickled or run.
    (The process pool pickles its own tasks between processes; see experiments/executor.py.)"""
    banned_modules = {"pickle", "cPickle", "dill", "cloudpickle", "marshal", "shelve", "yaml"}
    builtins = {"eval", "exec", "compile", "__import__"}
    methods = {"read_pickle", "to_pickle"}
    found = []
    for path in _source_files():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found += [(path, a.name) for a in node.names if a.name.split(".")[0]
                          in banned_modules]
            elif isinstance(node, ast.ImportFrom) and node.module:
                if node.module.split(".")[0] in banned_modules:
                    found.append((path, node.module))
            elif isinstance(node, ast.Call):
                func = node.func
                if (isinstance(func, ast.Name) and func.id in builtins) or (
                        isinstance(func, ast.Attribute) and func.attr in methods):
                    found.append((path, ast.unparse(func)))
                for kw in node.keywords:
                    if kw.arg == "allow_pickle":
                        found.append((path, "allow_pickle"))
    assert found == []


def test_config_is_read_as_data_only(tmp_path):
    """A TOML file cannot name code to run: a string that looks like code stays a string, and a
    field that would need code is a ConfigError."""
    path = tmp_path / "c.toml"
    path.write_text('[scenario]\nname = "case1"\n'
                    'description = "__import__(\'os\').system(\'touch pwned\')"\n'
                    '[run]\npolicies = "cegt"\n')
    config = cegt.scenarios.resolve(str(path))
    assert config.scenario.description.startswith("__import__")
    assert not (tmp_path / "pwned").exists() and not Path("pwned").exists()
    # A driver named as code (docs/policies.md) is text until a simulation loads it: reading
    # the file imports nothing.
    (tmp_path / "sneaky_driver.py").write_text("open('pwned', 'w').close()\nclass D: pass\n")
    path.write_text('[scenario]\nname = "case1"\n[run]\npolicies = ["sneaky_driver:D"]\n')
    import sys
    sys.path.insert(0, str(tmp_path))
    try:
        config = cegt.scenarios.resolve(str(path))
        assert config.run.policies == ("sneaky_driver:D",) and "sneaky_driver" not in sys.modules
        assert not Path("pwned").exists()
    finally:
        sys.path.remove(str(tmp_path))
    path.write_text('[scenario]\nname = "case1"\n[run]\npolicies = ["__import__(\'os\')"]\n')
    with pytest.raises(cegt.ConfigError, match="run.policies"):
        cegt.scenarios.resolve(str(path))


@pytest.mark.parametrize("name", ["../escape", "/etc/passwd", "a/../../b", "..", ".", "",
                                  "a\\..\\b", "x/./y", "x//y", "x/", "nul\0byte"])
def test_names_from_data_cannot_leave_their_folder(tmp_path, name):
    with pytest.raises(ResultsError):
        inside(tmp_path, name)


def test_an_experiment_named_outside_data_is_refused_before_anything_runs(tmp_path):
    evil = Experiment("../../outside", "case1", ("cegt",), 1, (), 0.5)
    with pytest.raises(ResultsError, match="outside"):
        run_all([evil], 0, tmp_path / "out" / "data")
    assert not (tmp_path / "outside").exists() and not (tmp_path / "out").exists()


def test_a_figure_named_outside_its_folder_is_refused(tmp_path):
    from matplotlib.figure import Figure

    from cegt.viz.figures import save_figure

    with pytest.raises(ResultsError):
        save_figure(Figure(), tmp_path / "figures", "../../evil")
    assert not list(tmp_path.rglob("evil*"))


def test_a_manifest_cannot_make_verify_read_outside_the_folder(tmp_path):
    out = tmp_path / "s"
    cegt.simulate("case1", runs=1, duration=0.5).save(out)
    secret = tmp_path / "secret.txt"
    secret.write_text("x")
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["files"]["../secret.txt"] = cegt.results.sha256(secret)
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ResultsError, match="outside the folder"):
        verify(out)
