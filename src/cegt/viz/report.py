"""A self-contained HTML report: a summary first (verdict counts per preset, the paper's headline
numbers beside ours, the key figures), then the reproduction table, every figure with its caption and
the paper's claim, the configurations, package version and run time. No script and no outside
resource: images are embedded as data URIs and the style sheet is inline.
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
.summary{background:#fafbfc;border:1px solid #e3e6ea;border-radius:6px;padding:.4rem 1.2rem 1rem}
.summary h2{margin-top:.8rem}.summary h3{font-size:1.05rem;margin:1.2rem 0 .4rem}
.lead{font-size:1.05rem}.note{color:#555;font-size:.85rem}
table.counts{width:auto}table.counts td,table.counts th{padding:.3rem .7rem}
.bar{display:flex;width:22rem;height:.9rem;border:1px solid #ccc}.bar span{display:block}
.bar .reproduced{background:#34a853}.bar .not-reproduced{background:#ea4335}
.bar .not-comparable{background:#bdc1c6}
table.headline td,table.headline th{text-align:center}table.headline td.case,
table.headline td.policy{text-align:left;font-weight:600}
table.headline .rank{font-size:.78rem;color:#444;white-space:nowrap}
table.headline .ci{white-space:nowrap;color:#444}
.keyfigs{display:grid;gap:.6rem;margin-top:.4rem}.keyfigs figure{margin:0}
.keyfigs .label{font-weight:600;text-align:center}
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


VERDICTS = ("reproduced", "not reproduced", "not comparable")
POLICY_NAMES = {"cegt": "CEGT", "egt": "EGT", "nash": "Nash", "stackelberg": "Stackelberg"}
QUANTITIES = {"collisions": ("Collisions per run (mean)", "fewer"),
              "reward": ("Cumulative total reward at the end of a run (mean; paper: t = 10 s)",
                         "higher")}


def _short(value) -> str:
    """A number as the summary prints it: thousands grouped, else three significant digits."""
    if value is None or (isinstance(value, (float, np.floating)) and np.isnan(value)):
        return "—"
    return f"{value:,.0f}" if abs(value) >= 1000 else f"{value:.3g}"


def _css(verdict: str) -> str:
    return str(verdict).replace(" ", "-")


def _counts_html(counts: dict[str, tuple[dict[str, int], object]]) -> str:
    """One row per preset: the verdict counts and a bar of their shares."""
    rows = []
    for label, (count, _) in counts.items():
        total = sum(count.values()) or 1
        bar = "".join(f"<span class='{_css(k)}' style='width:{100 * count[k] / total:.1f}%' "
                      f"title='{count[k]} {k}'></span>" for k in VERDICTS)
        rows.append(f"<tr data-label='{html.escape(label)}'><th>{html.escape(label)}</th>"
                    + "".join(f"<td class='num {_css(k)}' data-verdict='{k}'>{count[k]}</td>"
                              for k in VERDICTS)
                    + f"<td><div class='bar'>{bar}</div></td></tr>")
    head = "".join(f"<th>{k}</th>" for k in VERDICTS)
    return (f"<table class='counts'><thead><tr><th>constants</th>{head}<th>share</th></tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table>")


def _headline_html(counts: dict[str, tuple[dict[str, int], pd.DataFrame | None]]) -> str:
    """The paper's collisions and rewards per case and policy, ours beside them for each preset."""
    labels = list(counts)
    frames = {label: h for label, (_, h) in counts.items() if h is not None}
    if not frames:
        return "<p>These reproduction tables hold other claims than this version's.</p>"
    first = next(iter(frames.values()))
    keys = list(dict.fromkeys(zip(first.case, first.policy, strict=True)))
    head1 = "<th rowspan='2'>case</th><th rowspan='2'>policy</th>" + "".join(
        f"<th colspan='{1 + len(labels)}'>{title}</th>" for title, _ in QUANTITIES.values())
    head2 = "".join("<th>paper</th>" + "".join(f"<th>ours ({html.escape(lab)})</th>"
                                               for lab in labels) for _ in QUANTITIES)
    rows = []
    for i, (case, policy) in enumerate(keys):
        span = sum(1 for c, _ in keys if c == case)
        cells = ([f"<td class='case' rowspan='{span}'>{html.escape(case)}</td>"]
                 if i == 0 or keys[i - 1][0] != case else [])
        cells.append(f"<td class='policy'>{POLICY_NAMES.get(policy, html.escape(policy))}</td>")
        for quantity, (_, better) in QUANTITIES.items():
            found = {lab: h[(h.case == case) & (h.policy == policy) & (h.quantity == quantity)]
                     for lab, h in frames.items()}
            ref = next((f.iloc[0] for f in found.values() if len(f)), None)
            if ref is None:
                cells.append("<td>—</td>" + "<td>—</td>" * len(labels))
                continue
            rank = (f"<div class='rank'>CEGT {better} than "
                    f"{POLICY_NAMES.get(policy, policy)}</div>" if ref.ranking else "")
            cells.append(f"<td class='paper'>{html.escape(ref.paper) or '—'}{rank}</td>")
            for lab in labels:
                f = found.get(lab)
                if f is None or not len(f):
                    cells.append("<td>—</td>")
                    continue
                r = f.iloc[0]
                value = _short(r.ours) + ("" if np.isnan(r.ci_low) else
                                          f" <span class='ci'>[{_short(r.ci_low)}, "
                                          f"{_short(r.ci_high)}]</span>")
                if r.cegt_better:
                    answer = {"reproduced": "yes", "not reproduced": "no"}.get(r.cegt_better,
                                                                               "n/a")
                    value += (f"<div class='rank {_css(r.cegt_better)}' data-ranking="
                              f"'{html.escape(r.cegt_better)}'>CEGT {better}: {answer}</div>")
                cells.append(f"<td class='ours {_css(r.verdict)}' data-label='{html.escape(lab)}'"
                             f" data-quantity='{quantity}' data-verdict='{html.escape(r.verdict)}'"
                             f">{value}</td>")
        rows.append(f"<tr data-case='{html.escape(case)}' data-policy='{html.escape(policy)}'>"
                    f"{''.join(cells)}</tr>")
    return (f"<table class='headline'><thead><tr>{head1}</tr><tr>{head2}</tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table>")


def summary_html(counts: dict[str, tuple[dict[str, int], pd.DataFrame | None]],
                 key_figures: dict[str, dict[str, Path]], captions: dict[str, str],
                 own: str | None = None) -> str:
    """The summary that opens the report: for each preset (label, in order) its verdict counts
    and its headline rows (`reproduction.headline`, None when its table holds other claims), and
    the key figures of each preset side by side (`key_figures[label][name]`: a PNG). The figures
    of label `own` are the report's own and link to their full size below."""
    labels = list(counts)
    total = sum(next(iter(counts.values()))[0].values())
    said = "; ".join(f"at the {html.escape(lab)} constants <b>{c['reproduced']} reproduced</b>, "
                     f"{c['not reproduced']} not reproduced, {c['not comparable']} not comparable"
                     for lab, (c, _) in counts.items())
    parts = ["<section class='summary' id='summary'><h2>Summary</h2>",
             f"<p class='lead'>Of the paper's {total} quantitative claims, {said}.</p>",
             _counts_html(counts),
             "<h3>The paper's headline numbers beside ours</h3>", _headline_html(counts),
             "<p class='note'>ours: mean over runs [95 % bootstrap interval]; a cell's colour is "
             "the verdict of its claim (green reproduced, red not reproduced, grey not "
             "comparable: absolute rewards depend on constants the paper does not publish). "
             "<i>CEGT fewer / higher</i>: whether the paired one-sided Wilcoxon test over the "
             "same runs finds CEGT better than that policy (p &lt; 0.05). Rewards are over the "
             "runs of the curves; the paper gives Case 2's rewards only as a ranking.</p>"]
    names = list(dict.fromkeys(n for figs in key_figures.values() for n in figs))
    if names:
        parts.append("<h3>Key figures</h3>")
        if len(labels) == 1:
            cells = [_key_figure(n, key_figures[labels[0]][n], captions.get(n, n), labels[0],
                                 labels[0] == own) for n in names]
            parts.append("<div class='keyfigs' style='grid-template-columns:1fr 1fr'>"
                         + "".join(cells) + "</div>")
        else:
            cells = [f"<div class='label'>{html.escape(lab)}</div>" for lab in labels]
            for n in names:
                for lab in labels:
                    path = key_figures.get(lab, {}).get(n)
                    cells.append(_key_figure(n, path, captions.get(n, n), lab, lab == own)
                                 if path is not None else "<div>—</div>")
            parts.append(f"<div class='keyfigs' style='grid-template-columns:"
                         f"{' '.join(['1fr'] * len(labels))}'>" + "".join(cells) + "</div>")
    parts.append("</section>")
    return "\n".join(parts)


def _key_figure(name: str, png: Path, caption: str, label: str, own: bool) -> str:
    image = f"<img src='{_image(png)}' alt='{html.escape(name)} ({html.escape(label)})'>"
    if own:  # a link to the figure in full below
        image = f"<a href='#{html.escape(name)}'>{image}</a>"
    return (f"<figure class='key'>{image}<figcaption>{html.escape(caption)}</figcaption>"
            "</figure>")


def build_report(table: pd.DataFrame, figures: list[FigureEntry], configs: dict[str, str],
                 version: str, runtime_s: float, summaries: dict[str, pd.DataFrame],
                 rules: dict[str, str], extra_sections: list[tuple[str, str]] = (),
                 summary: str = "") -> str:
    """The report page as one HTML string; `summary` (`summary_html`) opens it."""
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
        summary,
        "<h2 id='table'>Reproduction table</h2>",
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


def comparison_html(table: pd.DataFrame, labels: list[str], others: list[Path]) -> str:
    """The reproduction table of this folder beside others' (`--beside`), verdicts coloured."""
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
    return ("<p>The same claims judged by the same rules on the results of this folder and of "
            + ", ".join(f"<code>{html.escape(str(o))}</code>" for o in others)
            + f" ({counts}).</p><table><thead><tr>"
            + "".join(f"<th>{html.escape(c)}</th>" for c in head)
            + f"</tr></thead><tbody>{''.join(rows)}</tbody></table>")


def sumo_html(table: pd.DataFrame | None, note: str) -> str:
    """The SUMO section: the collision counts of every policy judged by SUMO beside ours, or the
    one line saying why the section is left out."""
    if table is None:
        return f"<p>{html.escape(note)}</p>"
    shown = table.astype(object).where(table.notna(), "")  # drivers have no engine-only count
    return f"<p>{html.escape(note)}</p>" + table_html(shown, list(table.columns))
