"""A self-contained HTML report: the reproduction table, every figure with its caption and the paper's
claim, the configurations, package version and run time. No script and no outside resource: images
are embedded as data URIs and the style sheet is inline.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2rem auto;
max-width:1100px;color:#222;line-height:1.45;padding:0 1rem}
h1{font-size:1.6rem}h2{font-size:1.25rem;border-bottom:1px solid #ddd;padding-bottom:.2rem;margin-top:2rem}
table{border-collapse:collapse;font-size:.85rem;width:100%}
th,td{border:1px solid #ddd;padding:.25rem .4rem;text-align:left;vertical-align:top}
th{background:#f4f4f4}td.num{text-align:right;font-variant-numeric:tabular-nums}
.reproduced{background:#e6f4ea}.not-reproduced{background:#fce8e6}.not-comparable{background:#f1f3f4}
figure{margin:1.5rem 0;border:1px solid #eee;padding:.6rem}figure img{max-width:100%;height:auto}
figcaption{font-size:.9rem}.claim{color:#555;font-style:italic}
pre{background:#f7f7f7;padding:.6rem;overflow-x:auto;font-size:.75rem}
.meta{color:#555;font-size:.9rem}
"""


@dataclass(frozen=True)
class FigureEntry:
    name: str
    caption: str
    claim: str
    png: Path


def _cell(value) -> str:
    if isinstance(value, (float, np.floating)):
        return "" if np.isnan(value) else f"{value:.4g}"
    return html.escape(str(value))


def table_html(table: pd.DataFrame, columns: list[str]) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    rows = []
    for _, r in table.iterrows():
        css = str(r.get("verdict", "")).replace(" ", "-")
        cells = "".join(
            f'<td class="num">{_cell(r[c])}</td>' if isinstance(r[c], (float, int, np.number))
            else f"<td>{_cell(r[c])}</td>" for c in columns)
        rows.append(f'<tr class="{css}">{cells}</tr>')
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"


def _image(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f"data:image/png;base64,{data}"


def build_report(table: pd.DataFrame, figures: list[FigureEntry], configs: dict[str, str],
                 version: str, runtime_s: float, summaries: dict[str, pd.DataFrame],
                 rules: dict[str, str], extra_sections: list[tuple[str, str]] = ()) -> str:
    """The report page as one HTML string."""
    counts = table.verdict.value_counts()
    verdicts = ", ".join(f"{counts.get(k, 0)} {k}" for k in
                         ("reproduced", "not reproduced", "not comparable"))
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        "<meta name='viewport' content='width=device-width, initial-scale=1'>",
        "<title>cegt: reproduction of the CEGT paper</title>",
        f"<style>{CSS}</style></head><body>",
        "<h1>Reproduction of <em>Adaptive Evolutionary Framework for Safe, Efficient, and "
        "Cooperative Autonomous Vehicle Interactions</em></h1>",
        f"<p class='meta'>cegt {html.escape(version)} &middot; total run time {runtime_s:.1f} s "
        f"&middot; {len(table)} claims: {verdicts}</p>",
        "<h2>Reproduction table</h2>",
        "<p>One row per quantitative claim of the paper. <em>ours</em> is our mean over runs (for "
        "rankings: the mean paired difference CEGT - other over common initial states) with a 95 % "
        "bootstrap interval.</p>",
        table_html(table, ["claim", "figure", "paper", "ours", "ci_low", "ci_high", "p_value", "n",
                           "verdict"]),
        "<p>Rules:</p><ul>" + "".join(f"<li><b>{html.escape(k)}</b>: {html.escape(v)}</li>"
                                      for k, v in rules.items()) + "</ul>",
        "<h2>Per-policy summary</h2>",
    ]
    for name, summary in summaries.items():
        s = summary.reset_index()
        parts.append(f"<h3>{html.escape(name)}</h3>" + table_html(s, list(s.columns)))
    for title, body in extra_sections:
        parts.append(f"<h2>{html.escape(title)}</h2>{body}")
    parts.append("<h2>Figures</h2>")
    for f in figures:
        parts.append(
            f"<figure id='{html.escape(f.name)}'><img src='{_image(f.png)}' "
            f"alt='{html.escape(f.name)}'><figcaption><b>{html.escape(f.name)}</b>: "
            f"{html.escape(f.caption)}<br><span class='claim'>Paper: {html.escape(f.claim)}"
            "</span></figcaption></figure>")
    parts.append("<h2>Configurations</h2>")
    for name, text in configs.items():
        parts.append(f"<h3>{html.escape(name)}</h3><pre>{html.escape(text)}</pre>")
    parts.append("</body></html>")
    return "\n".join(parts)


def comparison_html(table: pd.DataFrame, labels: list[str], other: Path) -> str:
    """The reproduction table of this folder beside another's (`--beside`), verdicts coloured."""
    head = ["claim", "figure", "paper"] + [f"{w} ({lab})" for lab in labels
                                           for w in ("ours", "verdict")]
    rows = []
    for _, r in table.iterrows():
        cells = [f"<td>{_cell(r[c])}</td>" for c in head[:3]]
        for lab in labels:
            verdict = str(r[f"verdict ({lab})"])
            cells.append(f'<td class="num">{_cell(r[f"ours ({lab})"])}</td>')
            cells.append(f'<td class="{verdict.replace(" ", "-")}">{html.escape(verdict)}</td>')
        rows.append(f"<tr>{''.join(cells)}</tr>")
    counts = "; ".join(
        f"{html.escape(lab)}: " + ", ".join(
            f"{(table[f'verdict ({lab})'] == k).sum()} {k}"
            for k in ("reproduced", "not reproduced", "not comparable")) for lab in labels)
    return (f"<p>The same claims judged by the same rules on the results of this folder and of "
            f"<code>{html.escape(str(other))}</code> ({counts}).</p><table><thead><tr>"
            + "".join(f"<th>{html.escape(c)}</th>" for c in head)
            + f"</tr></thead><tbody>{''.join(rows)}</tbody></table>")


def sumo_html(table: pd.DataFrame | None, note: str) -> str:
    """The SUMO section: the collision counts of every policy judged by SUMO beside ours, or the
    one line saying why the section is left out."""
    if table is None:
        return f"<p>{html.escape(note)}</p>"
    shown = table.astype(object).where(table.notna(), "")  # drivers have no engine-only count
    return f"<p>{html.escape(note)}</p>" + table_html(shown, list(table.columns))
