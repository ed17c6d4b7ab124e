"""`cegt paper` end to end on a small job: every output, resume, rebuild of only what changed,
workers and Dask, the top-level manifest, the report page and its summary.

The finished folder `paper_dir` (the session's, shared with test_faults and test_bad_input) is
never changed: a test that reruns, rebuilds or breaks something works on its own copy, so the
tests pass in any order."""

from __future__ import annotations

import os
import re
import shutil

import numpy as np
import pandas as pd
import pytest

from cegt.cli import main
from cegt.experiments.job import BUILD, KEY_FIGURES, Job, load_job
from cegt.results import load_results, verify
from cegt.viz.figures import FIGURES

from .browser import render, require_browser
from .conftest import PAPER_ARGS as SMALL


@pytest.fixture(scope="module")
def paper_dir(paper_folder):
    """The session's finished folder of the job SMALL (conftest: built once, shared)."""
    return paper_folder


@pytest.fixture
def copy(paper_dir, tmp_path):
    """A copy of the finished folder, for a test that changes it."""
    out = tmp_path / "results"
    shutil.copytree(paper_dir, out)
    return out


@pytest.fixture
def renamed(monkeypatch):
    """The files written (through a temporary name and os.replace) while the test runs, as paths
    relative to the folder they land in's `results` root."""
    names: list[str] = []
    replace = os.replace

    def recording(src, dst, *args, **kwargs):
        replace(src, dst, *args, **kwargs)
        parts = os.path.normpath(dst).split(os.sep)
        names.append("/".join(parts[parts.index("results") + 1:]))
    monkeypatch.setattr(os, "replace", recording)
    return names


def test_every_output_is_written(paper_dir):
    for name in FIGURES:
        for ext in ("png", "pdf"):
            path = paper_dir / "figures" / f"{name}.{ext}"
            assert path.is_file() and path.stat().st_size > 1000, path
    for name in ("reproduction.csv", "reproduction.md", "report.html", "job.json"):
        assert (paper_dir / name).is_file()
    job, data = load_job(paper_dir)
    assert job == Job(4, 2, 0, True)
    assert set(data) == {"lane_change", "case1", "case2_p100", "case2_p200", "case2_p300"}
    for name in ("case1", "case2_p100"):
        assert set(data[name].runs.policy.astype(str)) == {"cegt", "egt", "nash", "stackelberg",
                                                           "idm"}
        assert len(data[name].runs) == 5 * 4
    header = (paper_dir / "reproduction.csv").read_text().splitlines()[0]
    for col in ("claim", "paper", "ours", "ci_low", "ci_high", "verdict"):
        assert col in header.split(",")


def test_rerun_on_a_finished_folder_rewrites_no_output(copy, renamed):
    """Nothing changed: no experiment is simulated, no figure, table or page is written again;
    only the job's parameters and the top-level manifest are (with the same bytes)."""
    before = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    assert main(["paper", "--out", str(copy), *SMALL]) == 0
    assert set(renamed) == {"job.json", "manifest.json"}
    assert {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()} == before
    verify(copy)


def test_a_changed_experiment_redraws_only_what_draws_on_it(copy, renamed):
    """New data in one experiment's folder (re-signed, so it counts as finished): the one figure
    that draws it, the table and the page are rebuilt; every other figure is left alone."""
    folder = copy / "data" / "case2_p300"
    results = load_results(folder)
    faster = results.trajectories.assign(v=results.trajectories.v + 1.0)
    results.__class__(results.config, faster, results.runs, results.vehicles, results.steps,
                      results.version).save(folder)
    figures = {p.name: p.read_bytes() for p in (copy / "figures").glob("*.p*")}
    renamed.clear()
    assert main(["paper", "--out", str(copy), *SMALL]) == 0
    drawn = {n for n in renamed if n.startswith("figures/")}
    assert drawn == {"figures/fig21_case2_speed_p300.png", "figures/fig21_case2_speed_p300.pdf"}
    assert {"reproduction.csv", "reproduction.md", "report.html", BUILD} <= set(renamed)
    assert not any(n.startswith("data/") for n in renamed)  # nothing simulated again
    for path in (copy / "figures").glob("*.p*"):
        assert (path.read_bytes() == figures[path.name]) == ("fig21" not in path.name), path
    verify(copy)


@pytest.mark.parametrize("damage", ["delete", "corrupt", "stamps"])
def test_a_missing_or_corrupt_output_is_rebuilt_to_the_same_bytes(copy, renamed, damage):
    png = copy / "figures" / "fig10_case1_ttc_all.png"
    original = png.read_bytes()
    if damage == "delete":
        png.unlink()
    elif damage == "corrupt":
        png.write_bytes(original[:100])
    else:  # an unreadable build.json: every output is rebuilt, to the same bytes
        (copy / BUILD).write_text("{not json")
    assert main(["paper", "--out", str(copy), *SMALL]) == 0
    assert png.read_bytes() == original
    drawn = {n for n in renamed if n.startswith("figures/")}
    if damage == "stamps":
        assert len(drawn) == 2 * len(FIGURES)
    else:
        assert drawn == {"figures/fig10_case1_ttc_all.png", "figures/fig10_case1_ttc_all.pdf"}
    verify(copy)


def _without_data(paper_dir, out):
    """A copy of the finished folder whose experiments are all gone: a rerun simulates every one
    again, and redraws a figure only if its data come out different."""
    shutil.copytree(paper_dir, out)
    shutil.rmtree(out / "data")
    return out


def test_workers_give_identical_data(paper_dir, tmp_path):
    out = _without_data(paper_dir, tmp_path / "two")
    assert main(["paper", "--out", str(out), "--workers", "2", *SMALL]) == 0
    for path in (paper_dir / "data").rglob("*.parquet"):
        twin = out / "data" / path.relative_to(paper_dir / "data")
        assert twin.read_bytes() == path.read_bytes(), path
    assert (out / "reproduction.csv").read_bytes() == (paper_dir / "reproduction.csv").read_bytes()


@pytest.mark.parametrize("draw_workers", ["1", "2"])
def test_figures_drawn_here_or_in_workers_are_the_same_bytes(copy, renamed, paper_dir,
                                                             draw_workers):
    """`cegt report` redraws every figure, in this process or in two drawing processes (which
    send the bytes back to be written here, through a rename): the same files as the job's."""
    assert main(["report", str(copy), "--quiet", "--draw-workers", draw_workers]) == 0
    drawn = {n for n in renamed if n.startswith("figures/")}
    assert drawn == {f"figures/{n}.{e}" for n in FIGURES for e in ("png", "pdf")}
    for path in (paper_dir / "figures").glob("*.p*"):
        assert (copy / "figures" / path.name).read_bytes() == path.read_bytes(), path
    assert (copy / "reproduction.csv").read_bytes() == (paper_dir / "reproduction.csv").read_bytes()
    verify(copy)


def test_report_page_renders_in_chromium(paper_dir, tmp_path):
    require_browser()
    page = (paper_dir / "report.html").read_text()
    assert "<script" not in page.lower()
    seen = render(paper_dir / "report.html", tmp_path / "report.png")
    assert len(seen["images"]) == len(FIGURES) + len(KEY_FIGURES)  # the summary's, then all
    assert all(complete and w > 0 for _, complete, w, h in seen["images"])
    assert seen["errors"] == [] and seen["outside_requests"] == []
    assert seen["first_heading"] == "Summary"


# ---------------------------------------------------------------- the summary


def _number(text: str) -> float:
    return np.nan if text == "—" else float(text.replace(",", ""))


def _summary_cells(page: str) -> list[dict]:
    """Each `ours` cell of the summary's headline table: preset, case, policy, quantity, verdict,
    the numbers it prints and the ranking verdict under it."""
    summary = page[page.index("id='summary'"):page.index("id='table'")]
    cells = []
    for case, policy, row in re.findall(r"<tr data-case='(.*?)' data-policy='(.*?)'>(.*?)</tr>",
                                        summary):
        for label, quantity, verdict, body in re.findall(
                r"<td class='ours [^']*' data-label='(.*?)' data-quantity='(.*?)' "
                r"data-verdict='(.*?)'>(.*?)</td>", row):
            text = re.sub(r"</?span[^>]*>", "", body.split("<div", 1)[0])
            value, _, interval = text.partition(" [")
            ranking = re.search(r"data-ranking='(.*?)'", body)
            cells.append({"label": label, "case": case, "policy": policy, "quantity": quantity,
                          "verdict": verdict, "ours": _number(value),
                          "ci": [_number(x) for x in interval.rstrip("]").split(", ")
                                 if interval],
                          "ranking": ranking.group(1) if ranking else None})
    return cells


def _close(printed: float, value: float) -> bool:
    """`printed` is `value` as the summary prints it (3 significant digits, whole thousands)."""
    return abs(printed - value) <= (0.5 if abs(value) >= 1000 else 0.005 * abs(value) + 1e-12)


NAMES = {"cegt": "CEGT", "egt": "EGT", "nash": "Nash", "stackelberg": "Stackelberg"}


def _check_summary(page: str, tables: dict[str, pd.DataFrame]) -> None:
    """The summary's counts and headline numbers are those of each preset's reproduction.csv."""
    summary = page[page.index("id='summary'"):page.index("id='table'")]
    for label, table in tables.items():
        row = re.search(rf"<tr data-label='{label}'>(.*?)</tr>", summary).group(1)
        shown = dict(re.findall(r"data-verdict='(.*?)'>(\d+)</td>", row))
        assert {k: int(v) for k, v in shown.items()} == {
            k: int((table.verdict == k).sum())
            for k in ("reproduced", "not reproduced", "not comparable")}
    cells = _summary_cells(page)
    assert {c["label"] for c in cells} == set(tables)
    for label, table in tables.items():
        mine = [c for c in cells if c["label"] == label]
        assert {(c["case"], c["quantity"]) for c in mine} == {
            ("Case 1", "collisions"), ("Case 1", "reward"), ("Case 2", "collisions"),
            ("Case 2", "reward")}
        for c in mine:
            name = NAMES[c["policy"]]
            if c["quantity"] == "collisions":
                claim = f"{c['case']}: mean collisions of {name}"
                ranking = f"{c['case']}: CEGT has fewer collisions than {c['policy']}"
            else:
                claim = f"Case 1: cumulative total reward of {c['policy']} at t = 10 s"
                ranking = f"{c['case']}: CEGT's cumulative reward exceeds {c['policy']}'s"
            rows = table[table.claim == claim]
            if c["quantity"] == "reward" and c["case"] == "Case 2":  # the paper ranks only
                assert np.isnan(c["ours"]) and c["ci"] == [] and c["verdict"] == ""
            else:
                expected = rows.iloc[0]
                assert c["verdict"] == expected.verdict, c
                assert _close(c["ours"], expected.ours), (c, expected.ours)
                assert _close(c["ci"][0], expected.ci_low) and _close(c["ci"][1], expected.ci_high)
            others = table[table.claim == ranking]
            assert c["ranking"] == (others.iloc[0].verdict if len(others) else None), c


def test_report_opens_with_a_summary_of_the_reproduction_table(paper_dir):
    page = (paper_dir / "report.html").read_text()
    assert page.index("id='summary'") < page.index("id='table'") < page.index("<h2>Figures")
    _check_summary(page, {"default": pd.read_csv(paper_dir / "reproduction.csv")})
    summary = page[page.index("id='summary'"):page.index("id='table'")]
    for name in KEY_FIGURES:
        assert f"alt='{name} (default)'" in summary and f"href='#{name}'" in summary


def test_changed_configuration_is_redone_not_reused(paper_dir, tmp_path):
    """A finished folder rerun with other run counts: every experiment is simulated again."""
    out = tmp_path / "other"
    shutil.copytree(paper_dir, out)
    assert main(["paper", "--out", str(out), "--quick", "--runs-collisions", "3", "--runs-curves",
                 "2", "--quiet"]) == 0
    job, data = load_job(out)
    assert job.runs_collisions == 3 and len(data["case1"].runs) == 5 * 3


def test_dask_local_cluster_gives_identical_data(paper_dir, tmp_path):
    """`--scheduler local` (a Dask LocalCluster) computes the same bytes as one process."""
    try:
        import dask.distributed  # noqa: F401
    except ImportError:
        if os.environ.get("CI"):  # CI installs the extra: the test must run there
            raise
        pytest.skip("the extra cegt[distributed] is not installed")
    out = _without_data(paper_dir, tmp_path / "dask")
    assert main(["paper", "--out", str(out), "--scheduler", "local", "--workers", "2",
                 *SMALL]) == 0
    for path in (paper_dir / "data").rglob("*"):
        if path.is_file():
            twin = out / path.relative_to(paper_dir)
            assert twin.read_bytes() == path.read_bytes(), path
    for name in ("reproduction.csv", "reproduction.md"):
        assert (out / name).read_bytes() == (paper_dir / name).read_bytes()


def test_top_level_manifest_covers_every_output_and_report_writes_it_last(copy, renamed,
                                                                          paper_dir):
    """`cegt paper` ends with a manifest of its outputs (and of each experiment's manifest);
    `cegt report` rewrites every output through a temporary name and a rename, whether or not it
    is up to date, the manifest last, so a folder with a manifest is complete and checks. The
    table and page it rebuilds without simulating (here deleted first) are the job's own."""
    names = set(verify(copy)["files"])
    expected = {"job.json", "reproduction.csv", "reproduction.md", "report.html"}
    expected |= {f"figures/{n}.{ext}" for n in FIGURES for ext in ("png", "pdf")}
    expected |= {f"data/{n}/manifest.json" for n in ("lane_change", "case1", "case2_p100",
                                                     "case2_p200", "case2_p300")}
    assert expected <= names
    (copy / "reproduction.csv").unlink()
    (copy / "report.html").unlink()
    assert main(["report", str(copy), "--quiet"]) == 0
    assert not any(n.startswith("data/") for n in renamed)  # nothing simulated
    rebuilt = {n for n in names if not n.startswith("data/") and n != "job.json"} | {BUILD}
    assert rebuilt <= set(renamed), rebuilt - set(renamed)
    assert renamed[-1] == "manifest.json"
    for name in ("reproduction.csv", "reproduction.md"):
        assert (copy / name).read_bytes() == (paper_dir / name).read_bytes(), name
    assert (copy / "report.html").is_file()
    verify(copy)


def test_beside_shows_both_presets_in_the_summary(paper_dir, tmp_path):
    """`--beside`: the summary counts and headline numbers of both folders, each from its own
    reproduction.csv, and the key figures of both side by side."""
    out = tmp_path / "results"
    assert main(["paper", "--out", str(out), "--preset", "paper", "--beside", str(paper_dir),
                 *SMALL]) == 0
    page = (out / "report.html").read_text()
    _check_summary(page, {"default": pd.read_csv(paper_dir / "reproduction.csv"),
                          "paper": pd.read_csv(out / "reproduction.csv")})
    summary = page[page.index("id='summary'"):page.index("id='table'")]
    assert summary.index("<div class='label'>default</div>") < \
        summary.index("<div class='label'>paper</div>")
    for name in KEY_FIGURES:
        assert f"alt='{name} (default)'" in summary and f"alt='{name} (paper)'" in summary
        assert f"href='#{name}'" in summary  # this folder's own figures link to their full size
    assert (out / "comparison.csv").is_file()
    require_browser()
    seen = render(out / "report.html", tmp_path / "beside.png")
    assert len(seen["images"]) == len(FIGURES) + 2 * len(KEY_FIGURES)
    assert all(complete and w > 0 for _, complete, w, h in seen["images"])
    assert seen["errors"] == [] and seen["outside_requests"] == []


def test_beside_twice_shows_default_literal_and_calibrated(paper_dir, tmp_path):
    """`--beside A --beside B`: three presets side by side (issue: default, literal and
    calibrated), in the summary and in comparison.csv, default first."""
    literal = tmp_path / "literal"
    assert main(["paper", "--out", str(literal), "--preset", "literal", *SMALL]) == 0
    out = tmp_path / "calibrated"
    assert main(["paper", "--out", str(out), "--preset", "calibrated", "--beside",
                 str(paper_dir), "--beside", str(literal), *SMALL]) == 0
    page = (out / "report.html").read_text()
    _check_summary(page, {"default": pd.read_csv(paper_dir / "reproduction.csv"),
                          "calibrated": pd.read_csv(out / "reproduction.csv"),
                          "literal": pd.read_csv(literal / "reproduction.csv")})
    summary = page[page.index("id='summary'"):page.index("id='table'")]
    at = [summary.index(f"<div class='label'>{lab}</div>")
          for lab in ("default", "calibrated", "literal")]
    assert at == sorted(at)
    both = pd.read_csv(out / "comparison.csv")
    for lab in ("default", "calibrated", "literal"):
        assert f"verdict ({lab})" in both.columns
    mine = pd.read_csv(literal / "reproduction.csv")
    assert both["verdict (literal)"].tolist() == mine["verdict"].tolist()
    assert main(["paper", "--out", str(out), "--preset", "calibrated", "--beside",
                 str(literal), "--beside", str(literal), *SMALL]) == 2  # named twice
