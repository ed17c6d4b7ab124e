"""The SUMO section of `cegt paper`: Case 1 and Case 2 collision counts of every policy judged by
SUMO beside ours, resumable and rebuilt like the rest; one line with the install hint without SUMO.

A small job (4 s of simulated time, 3 runs, 2 of them inside SUMO) keeps this quick; the fault tests
(tests/test_faults.py) check that the section's outputs are the same bytes after an interrupt.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest

from cegt import sumo
from cegt.cli import main
from cegt.experiments.job import Job, load_job
from cegt.results import load_results, verify

# Its module fixtures are built on one xdist worker only (`--dist loadgroup`, pyproject.toml).
pytestmark = pytest.mark.xdist_group("test_paper_sumo")

HAVE_SUMO = sumo.available()
needs_sumo = pytest.mark.skipif(
    not HAVE_SUMO and os.environ.get("CEGT_REQUIRE_SUMO") != "1" and not os.environ.get("CI"),
    reason='SUMO extra not installed (libsumo / eclipse-sumo not importable): '
           'pip install "cegt[sumo]"')

ARGS = ["--quick", "--runs-collisions", "3", "--runs-curves", "2", "--runs-sumo", "2", "--quiet"]
POLICIES = ["cegt", "egt", "nash", "stackelberg", "idm", "sumo-krauss", "sumo-idm"]
SECTION = "Collisions judged by SUMO"


@pytest.fixture(scope="module")
def judged(tmp_path_factory):
    if not HAVE_SUMO:
        pytest.skip("SUMO extra not installed")
    out = tmp_path_factory.mktemp("paper-sumo") / "results"
    assert main(["paper", "--out", str(out), *ARGS]) == 0
    return out


def _section(page: str) -> str:
    """The report's SUMO section, up to the next heading."""
    start = page.index(f"<h2>{SECTION}</h2>")
    return page[start:page.index("<h2>", start + 1)]


@needs_sumo
def test_the_section_has_both_cases_and_every_policy(judged):
    table = pd.read_csv(judged / "sumo_collisions.csv")
    assert list(table.columns) == ["case", "policy", "driven_by", "runs", "sumo_collisions",
                                   "our_collisions", "our_collisions_engine_alone"]
    for case in ("Case 1", "Case 2"):
        rows = table[table.case == case]
        assert list(rows.policy) == POLICIES
        assert (rows.runs == 2).all()
        assert (rows.sumo_collisions >= 0).all() and (rows.our_collisions >= 0).all()
        engine = rows[rows.driven_by == "engine"]
        assert list(engine.policy) == POLICIES[:5]
        # The engines agree: driving the same policy, ours counts the same events in SUMO as alone.
        assert (engine.our_collisions == engine.our_collisions_engine_alone).all()
        assert rows[rows.driven_by == "SUMO"].our_collisions_engine_alone.isna().all()
    section = _section((judged / "report.html").read_text())
    for policy in POLICIES:
        assert f"<td>{policy}</td>" in section
    assert section.count("<tr") == 1 + 2 * len(POLICIES)
    markdown = (judged / "reproduction.md").read_text()
    assert f"## {SECTION}" in markdown and markdown.count("| Case 2 |") == len(POLICIES)
    # The runs are a results folder like any experiment's, with SUMO's verdicts beside ours.
    for name in ("sumo_case1", "sumo_case2"):
        runs = load_results(judged / "data" / name).runs
        assert list(runs.policy.astype(str).unique()) == POLICIES and len(runs) == 2 * 7
        assert "sumo_collisions" in runs.columns
        assert not (judged / "data" / name / "sumo").exists()  # SUMO's own files are not kept
    assert not list((judged / "data").glob(".*"))
    files = verify(judged)["files"]
    assert {"sumo_collisions.csv", "data/sumo_case1/manifest.json",
            "data/sumo_case2/manifest.json"} <= set(files)
    job, _ = load_job(judged)
    assert job == Job(3, 2, 0, True, runs_sumo=2)


@needs_sumo
def test_finished_sumo_runs_are_skipped_and_report_rebuilds_the_same_section(judged, tmp_path):
    from cegt.experiments import paper_sumo

    before = {p: p.stat().st_mtime_ns for p in (judged / "data").glob("sumo_*/*.parquet")}
    assert before
    table = (judged / "sumo_collisions.csv").read_bytes()
    job, _ = load_job(judged)
    skipped = []
    paper_sumo.run_all(job.sumo_experiments(), job.seed, judged / "data",
                       on_done=lambda e, was_skipped: skipped.append((e.name, was_skipped)))
    assert skipped == [("sumo_case1", True), ("sumo_case2", True)]
    assert {p: p.stat().st_mtime_ns for p in before} == before  # nothing simulated again
    copy = tmp_path / "copy"
    shutil.copytree(judged, copy)
    (copy / "sumo_collisions.csv").unlink()
    assert main(["report", str(copy), "--quiet"]) == 0
    assert (copy / "sumo_collisions.csv").read_bytes() == table
    assert _section((copy / "report.html").read_text()) == \
        _section((judged / "report.html").read_text())
    verify(copy)


@needs_sumo
def test_a_job_killed_inside_sumo_resumes_to_the_same_outputs(judged, tmp_path):
    """SIGKILL while Case 2 runs inside SUMO (Case 1 finished): the rerun keeps Case 1 as it was
    and ends with the same bytes as the uninterrupted job (SUMO's logs and timings are kept out of
    the outputs)."""
    out = tmp_path / "results"
    shutil.copytree(judged / "data", out / "data", ignore=shutil.ignore_patterns("sumo_*"))
    cmd = [sys.executable, "-m", "cegt.cli", "paper", "--out", str(out), *ARGS]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    first = out / "data" / "sumo_case1" / "manifest.json"
    end = time.monotonic() + 120
    while not first.exists() and proc.poll() is None and time.monotonic() < end:
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert first.exists(), proc.stderr.read()
    kept = {p: p.stat().st_mtime_ns for p in first.parent.iterdir()}
    assert not (out / "data" / "sumo_case2" / "manifest.json").exists()
    assert main(["paper", "--out", str(out), *ARGS]) == 0
    assert {p: p.stat().st_mtime_ns for p in kept} == kept
    assert not list((out / "data").glob(".*"))  # SUMO's working folder of the killed run is gone
    for path in sorted((judged / "data").glob("sumo_*/*")):
        assert (out / path.relative_to(judged)).read_bytes() == path.read_bytes(), path
    for name in ("sumo_collisions.csv", "reproduction.md"):
        assert (out / name).read_bytes() == (judged / name).read_bytes()
    verify(out)


def test_without_sumo_the_section_is_one_line_with_the_install_hint(tmp_path, monkeypatch,
                                                                     request):
    out = tmp_path / "results"
    if HAVE_SUMO:  # reuse the engine's experiments of the job above: only the outputs are built
        shutil.copytree(request.getfixturevalue("judged") / "data", out / "data",
                        ignore=shutil.ignore_patterns("sumo_*"))
    monkeypatch.setattr(sumo, "available", lambda: False)
    assert main(["paper", "--out", str(out), *ARGS]) == 0
    assert not (out / "sumo_collisions.csv").exists()
    assert not list((out / "data").glob("sumo_*"))
    hint = 'pip install "cegt[sumo]"'
    section = _section((out / "report.html").read_text())
    assert section.count("<p>") == 1 and "<table" not in section
    assert "not installed" in section and hint.replace('"', "&quot;") in section
    markdown = (out / "reproduction.md").read_text()
    tail = markdown[markdown.index(f"## {SECTION}"):].strip().splitlines()
    assert len(tail) == 3 and hint in tail[2]
    assert "sumo_collisions.csv" not in verify(out)["files"]


def test_a_negative_sumo_run_count_is_one_line(tmp_path, capsys):
    assert main(["paper", "--out", str(tmp_path / "r"), "--runs-sumo", "-1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "cegt paper: error: --runs-sumo -1: must be an integer >= 0"
    assert not (tmp_path / "r").exists()
