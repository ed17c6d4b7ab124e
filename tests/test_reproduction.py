"""The reproduction table's rules and the HTML report's self-containment."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import cegt
from cegt.experiments import reproduction as rp
from cegt.viz.report import FigureEntry, build_report

from .browser import render, require_browser


def _data():
    res = cegt.simulate("case1", policies="cegt,egt", runs=12, seed=1, duration=2.0)
    return {"case1": res}


def test_table_has_every_claim_and_is_byte_identical_when_rebuilt():
    data = _data()
    a = rp.to_csv(rp.reproduction_table(data, curve_runs=5))
    b = rp.to_csv(rp.reproduction_table(data, curve_runs=5))
    assert a == b
    table = rp.reproduction_table(data, curve_runs=5)
    assert list(table.columns[:1]) == ["claim"]
    for col in ("claim", "paper", "ours", "ci_low", "ci_high", "verdict"):
        assert col in table.columns
    assert len(table) == len(rp.claims())
    assert set(table.verdict) <= {"reproduced", "not reproduced", "not comparable"}
    # Claims about policies or experiments that are absent are not comparable, never guessed.
    nash_rows = table[table.claim.str.contains("nash", case=False)]
    assert (nash_rows.verdict == "not comparable").all()
    case2 = table[table.experiment.str.startswith("case2")]
    assert (case2.verdict == "not comparable").all()
    row = table[table.claim == "Case 1: mean collisions of CEGT"].iloc[0]
    ours = data["case1"].runs.query("policy == 'cegt'").collisions.mean()
    assert row.ours == ours and row.ci_low <= ours <= row.ci_high


def test_value_rule_and_ranking_rule():
    claim = rp.Claim("x", "x", "Fig. 0", "e", "value", 1.5,
                     lambda res, c: {"samples": np.array([1.4, 1.6, 1.5, 1.5])})
    assert rp.judge(claim, {"e": None} | {"e": object()}, 10)["verdict"] == "reproduced"
    far = rp.Claim("y", "y", "Fig. 0", "e", "value", 1.5,
                   lambda res, c: {"samples": np.array([5.0, 5.2, 4.9])})
    assert rp.judge(far, {"e": object()}, 10)["verdict"] == "not reproduced"
    rng = np.random.default_rng(0)
    b = rng.normal(3.0, 1.0, 40)
    better = rp.Claim("z", "z", "Fig. 0", "e", "ranking", "CEGT < b",
                      lambda res, c: {"a": b - 1.0 + rng.normal(0, 0.1, 40), "b": b}, "less")
    row = rp.judge(better, {"e": object()}, 10)
    assert row["verdict"] == "reproduced" and row["p_value"] < 1e-6 and row["ours"] < 0
    worse = rp.Claim("w", "w", "Fig. 0", "e", "ranking", "CEGT < b",
                     lambda res, c: {"a": b + 1.0, "b": b}, "less")
    assert rp.judge(worse, {"e": object()}, 10)["verdict"] == "not reproduced"
    same = rp.Claim("s", "s", "Fig. 0", "e", "ranking", "CEGT < b",
                    lambda res, c: {"a": b, "b": b}, "less")
    assert rp.judge(same, {"e": object()}, 10)["p_value"] == 1.0


def test_bootstrap_is_seeded():
    x = np.arange(30.0)
    assert rp.bootstrap_ci(x, 5) == rp.bootstrap_ci(x, 5)
    lo, hi = rp.bootstrap_ci(x, 5)
    assert lo < x.mean() < hi


def _png(path):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(3, 2))
    FigureCanvasAgg(fig)
    fig.add_subplot().plot([0, 1], [1, 0])
    fig.savefig(path)
    return path


def test_report_is_self_contained_and_renders_in_chromium(tmp_path):
    require_browser()
    table = rp.reproduction_table(_data(), curve_runs=5)
    figs = [FigureEntry(f"fig{i}", "a caption", "a claim", _png(tmp_path / f"f{i}.png"))
            for i in range(3)]
    page = build_report(table, figs, {"case1": "[scenario]\nname = 'case1'\n"}, "0.0", 1.0,
                        {"case1": pd.DataFrame({"collisions": [1.0]}, index=["cegt"])}, rp.RULES)
    assert "<script" not in page.lower() and "http://" not in page and "https://" not in page
    path = tmp_path / "report.html"
    path.write_text(page)
    seen = render(path, tmp_path / "shot.png")
    assert len(seen["images"]) == 3
    assert all(complete and w > 0 and h > 0 for _, complete, w, h in seen["images"])
    assert seen["errors"] == []
    assert seen["outside_requests"] == []


def test_headline_reads_the_papers_numbers_and_ours_from_the_table():
    table = rp.reproduction_table(_data(), curve_runs=5)
    rows = rp.headline(table)
    cegt = rows[(rows.case == "Case 1") & (rows.policy == "cegt")].set_index("quantity")
    claim = table[table.claim == "Case 1: mean collisions of CEGT"].iloc[0]
    assert cegt.loc["collisions", "paper"] == "1.5" and cegt.loc["collisions", "ours"] == claim.ours
    assert cegt.loc["reward", "paper"] == "93,359 (Fig. 8); 162,388 (Fig. 13)"
    egt = rows[(rows.case == "Case 1") & (rows.policy == "egt")].set_index("quantity")
    ranking = table[table.claim == "Case 1: CEGT has fewer collisions than egt"].iloc[0]
    assert egt.loc["collisions", "cegt_better"] == ranking.verdict
    assert rp.verdict_counts(table) == table.verdict.value_counts().reindex(
        ["reproduced", "not reproduced", "not comparable"], fill_value=0).to_dict()
    with pytest.raises(ValueError, match="other claims"):
        rp.headline(table.iloc[::-1])
