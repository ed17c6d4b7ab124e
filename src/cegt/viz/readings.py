"""Figure and page of `cegt readings`: CEGT against EGT under each reading of the causal module.

The figure has a row per metric and a column per set of constants. In each panel a reading is a
row, and each case a marker: the matched-pairs rank-biserial correlation of the paired
differences CEGT - EGT, with its 95 % bootstrap interval, signed so that right of 0 means CEGT is
better in the paper's direction (fewer collisions, less time below 4 s TTC, more reward). The
rank-biserial correlation is on the same -1..1 scale for every metric, so panels compare at a
glance; the mean differences in their own units are in readings.md. Circles compare CEGT with EGT
under the same switches, diamonds with EGT imitating at CEGT's measured rate (the matched
control). A filled marker is a one-sided Wilcoxon p < 0.05 (either way), a hollow one is not
significant.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np
import pandas as pd

from ..results import atomic_write
from . import style

CASE_COLORS = {"case1": ("#0072B2", "Case 1"), "case2": ("#E69F00", "Case 2")}
AGAINST_MARKERS = {"egt": ("o", "against EGT"),
                   "egt-matched": ("D", "against EGT at CEGT's imitation rate")}


def _save(fig, path: Path, fmt: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda p: fig.savefig(p, format=fmt, dpi=style.DPI,
                                             metadata={"Software": None} if fmt == "png"
                                             else {"Creator": None, "Producer": None,
                                                   "CreationDate": None}))
    return path


def readings_figure(table: pd.DataFrame, labels: dict[str, str]):
    """`labels`: metric -> axis label, in the order of the rows."""
    metrics = list(labels)
    constants = list(dict.fromkeys(table.constants))
    readings = list(dict.fromkeys(table.reading))
    fig = style.new_figure(3.1 * len(constants) + 1.6, 0.25 * len(readings) * len(metrics) + 2.4)
    axes = np.atleast_2d(fig.subplots(len(metrics), len(constants), sharex=True, sharey=True,
                                      squeeze=False))
    y = np.arange(len(readings))[::-1]
    for i, m in enumerate(metrics):
        for j, k in enumerate(constants):
            ax = axes[i, j]
            ax.axvline(0.0, color="#888", linewidth=0.8)
            styles = [(case, against) for against in AGAINST_MARKERS for case in CASE_COLORS]
            offsets = np.linspace(0.3, -0.3, len(styles))
            for offset, (case, against) in zip(offsets, styles, strict=True):
                color, marker = CASE_COLORS[case][0], AGAINST_MARKERS[against][0]
                part = table[(table.metric == m) & (table.constants == k) & (table.case == case)
                             & (table.against == against)]
                if part.empty:
                    continue
                part = part.set_index("reading").reindex(readings)
                sign = -1.0 if (part.direction == "less").any() else 1.0
                r = sign * part.rank_biserial.to_numpy(float)
                lo = sign * part.rb_ci_low.to_numpy(float)
                hi = sign * part.rb_ci_high.to_numpy(float)
                lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
                significant = (part.holds.fillna(False) | part.worse.fillna(False)).to_numpy(bool)
                ax.errorbar(r, y + offset, xerr=[r - lo, hi - r], fmt="none", ecolor=color,
                            elinewidth=0.9, capsize=0)
                for filled in (True, False):
                    pick = significant == filled
                    ax.scatter(r[pick], (y + offset)[pick], marker=marker, s=14,
                               facecolors=color if filled else "white", edgecolors=color,
                               linewidths=0.9, zorder=3)
            ax.set_xlim(-1.05, 1.05)
            ax.grid(axis="x", color="#eee", linewidth=0.6)
            if i == 0:
                ax.set_title(f"{k} constants", fontsize=10)
            if j == 0:
                ax.set_ylabel(labels[m], fontsize=9)
                ax.set_yticks(y, readings, fontsize=7)
            if i == len(metrics) - 1:
                ax.set_xlabel("rank-biserial r (> 0: CEGT better)", fontsize=8)
            ax.tick_params(labelsize=7)
    handles = [axes[0, 0].scatter([], [], marker=AGAINST_MARKERS[a][0], s=14,
                                  color=CASE_COLORS[c][0],
                                  label=f"{CASE_COLORS[c][1]}, {AGAINST_MARKERS[a][1]}")
               for a in AGAINST_MARKERS for c in CASE_COLORS]
    fig.legend(handles=handles, loc="outside lower center", ncols=2, fontsize=8, frameon=False)
    fig.suptitle("CEGT against EGT under each reading: paired effect, 95 % bootstrap CI "
                 "(filled: Wilcoxon p < 0.05)", fontsize=10)
    return fig


def render_readings(table: pd.DataFrame, labels: dict[str, str], folder: Path) -> list[Path]:
    """figures/readings.png and .pdf."""
    fig = readings_figure(table, labels)
    return [_save(fig, folder / "readings.png", "png"), _save(fig, folder / "readings.pdf", "pdf")]


def _markdown_table_html(markdown: str) -> str:
    """The markdown of `cegt readings` as HTML: its table rows, paragraphs and lists."""
    out, rows, items = [], [], []

    def cells(line):
        return [c.strip() for c in line.strip().strip("|").split("|")]

    def inline(text):
        text = html.escape(text)
        parts = text.split("**")
        text = "".join(f"<b>{p}</b>" if k % 2 else p for k, p in enumerate(parts))
        parts = text.split("`")
        return "".join(f"<code>{p}</code>" if k % 2 else p for k, p in enumerate(parts))

    def flush():
        if rows:
            head = "".join(f"<th>{inline(c)}</th>" for c in rows[0])
            body = "".join("<tr>" + "".join(f"<td>{inline(c)}</td>" for c in r) + "</tr>"
                           for r in rows[2:])
            out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
            rows.clear()
        if items:
            out.append("<ul>" + "".join(f"<li>{inline(i)}</li>" for i in items) + "</ul>")
            items.clear()

    for line in markdown.splitlines():
        if line.startswith("|"):
            rows.append(cells(line))
            continue
        if line.startswith("- "):
            items.append(line[2:])
            continue
        flush()
        if line.startswith("# "):
            out.append(f"<h1>{inline(line[2:])}</h1>")
        elif line.strip():
            out.append(f"<p>{inline(line)}</p>")
    flush()
    return "\n".join(out)


def readings_html(table: pd.DataFrame, markdown: str, png: Path) -> str:
    """A self-contained page (inline style, the figure as a data URI): figure, then the table."""
    from .report import CSS, _image

    body = _markdown_table_html(markdown)
    head, _, rest = body.partition("\n")
    return ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            "<title>cegt readings</title>"
            f"<style>{CSS}</style></head><body>{head}\n"
            f"<figure><img alt='effect sizes per reading' src='{_image(png)}'>"
            f"<figcaption>{html.escape(__doc__.split(chr(10) + chr(10))[1].replace(chr(10), ' '))}"
            f"</figcaption></figure>\n{rest}</body></html>\n")


def gaps_projections_figure(history: list[dict], summary: dict, space: tuple, defaults: tuple):
    """`cegt calibrate --objective gaps`: the objective against every searched field; a switch
    (a category, a field with `options`) is drawn at its option's position, jittered."""
    from .calibration import finish_projections, project, projection_panels

    cols = 6
    fig, axes, objective, phases = projection_panels(history, len(space), cols, 2.2)
    jitter = np.random.Generator(np.random.PCG64(0)).uniform(-0.15, 0.15, len(history))
    for ax, dim, default in zip(axes, space, defaults, strict=False):
        if hasattr(dim, "options"):
            def pos(v, dim=dim):
                return float(dim.options.index(v))
            x = np.array([pos(r[dim.key]) for r in history]) + jitter
            ax.set_xticks(range(len(dim.options)), [str(o) for o in dim.options], fontsize=7)
            ax.set_xlim(-0.5, len(dim.options) - 0.5)
        else:
            def pos(v):
                return float(v)
            x = np.array([r[dim.key] for r in history], float)
            if dim.log:
                ax.set_xscale("log")
        project(ax, x, phases, objective, history, pos(default), pos(summary["values"][dim.key]),
                summary["objective"], dim.key, 7)
    finish_projections(fig, axes, len(space), cols, "gaps objective")
    return fig


def render_gaps_calibration(history: list[dict], summary: dict, space: tuple, defaults: tuple,
                            folder: Path) -> list[Path]:
    """figures/convergence.png and figures/projections.png of a gaps calibration."""
    from .calibration import convergence_figure

    return [_save(convergence_figure(history), Path(folder) / "convergence.png", "png"),
            _save(gaps_projections_figure(history, summary, space, defaults),
                  Path(folder) / "projections.png", "png")]
