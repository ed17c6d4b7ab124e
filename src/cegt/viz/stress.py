"""Figures and page of `cegt stress`: one panel per scene, the policies as lines over the scene's
parameter with their 95 % bootstrap intervals of the mean as bands, and a self-contained HTML page
(summary first, then every figure and the table; images embedded, no outside resource).

Told what to draw (viz imports no experiment): the summary table (scene, level, policy, metric,
mean, ci_low, ci_high), the scenes, policies, metrics and their labels.
"""

from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..results import write_text
from . import style
from .figures import save_figure
from .report import CSS

CI_NOTE = "line: mean over runs; band: 95 % bootstrap CI of the mean"


def stress_figure(table: pd.DataFrame, scenes, policies, metric: str, ylabel: str,
                  labels: dict[str, str], parameters: dict[str, str]):
    """`metric` against each scene's parameter, one panel per scene."""
    cols = min(4, len(scenes))
    rows = math.ceil(len(scenes) / cols)
    fig = style.new_figure(3.2 * cols, 2.7 * rows + 0.6)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    part = table[table.metric == metric]
    for ax, scene in zip(axes, scenes, strict=False):
        here = part[part.scene == scene]
        ax.set_title(labels.get(scene, scene), fontsize=8)
        if not np.isfinite(here["mean"].to_numpy(float)).any():
            ax.text(0.5, 0.5, "not measured in this scene", ha="center", va="center",
                    transform=ax.transAxes, fontsize=8, color="#777777")
            ax.set_xticks([])
            ax.set_yticks([])
            continue
        for policy in style.ordered_policies(policies):
            line = here[here.policy == policy].sort_values("level")
            if line.empty:
                continue
            x = line.level.to_numpy(float)
            color = style.policy_color(policy)
            dashed = "+" in policy  # a variant of a built-in
            ax.plot(x, line["mean"], color=color, label=style.policy_label(policy),
                    marker="o", markersize=3, linewidth=1.4, linestyle="--" if dashed else "-",
                    zorder=style.policy_zorder(policy.split("+")[0]) + 1)
            ax.fill_between(x, line.ci_low, line.ci_high, color=color, alpha=0.15, linewidth=0)
        ax.set_xlabel(parameters.get(scene, ""), fontsize=8)
        style.finish_axes(ax)
    for ax in axes[len(scenes):]:
        ax.set_visible(False)
    axes[0].set_ylabel(ylabel, fontsize=8)
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside lower center", ncols=min(8, len(names)), fontsize=7.5,
               title=CI_NOTE, title_fontsize=7)
    fig.suptitle(ylabel, fontsize=10)
    return fig


def render(table: pd.DataFrame, scenes, policies, folder: Path, metrics, metric_labels,
           labels: dict[str, str], parameters: dict[str, str]) -> list[Path]:
    """Every metric's figure (PNG and PDF) into `folder`; returns the files written."""
    written: list[Path] = []
    for metric in metrics:
        fig = stress_figure(table, scenes, policies, metric, metric_labels[metric], labels,
                            parameters)
        written += save_figure(fig, folder, metric)
    return written


def _fmt(v) -> str:
    return "" if not np.isfinite(v) else f"{v:.3g}"


def write_page(path: Path, table: pd.DataFrame, findings: list[str], figures: list[Path],
               info: dict, metrics, metric_labels) -> Path:
    """The page: summary (the findings), the figures, then the whole table and the study."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>cegt stress</title>"
             f"<style>{CSS}</style></head><body><h1>cegt stress: dynamic scenes</h1>",
             "<div class='summary'><h2>Summary</h2><p class='lead'>"
             f"{len(info['scenes'])} scenes x {len(info['policies'])} policies, {info['runs']} "
             f"runs per cell on common random numbers (seed {info['seed']}), cegt "
             f"{html.escape(info['cegt_version'])}.</p><ul>"]
    parts += [f"<li>{html.escape(f)}</li>" for f in findings]
    parts.append("</ul>")
    if info.get("unavailable"):
        parts.append("<p class='note'>Variants not in this build: " + html.escape(
            ", ".join(info["unavailable"])) + ".</p>")
    parts.append("</div>")
    for png in (f for f in figures if f.suffix == ".png"):
        data = base64.b64encode(png.read_bytes()).decode()
        caption = metric_labels.get(png.stem, png.stem)
        parts.append(f"<figure><img alt='{html.escape(caption)}' src='data:image/png;base64,"
                     f"{data}'><figcaption>{html.escape(caption)}</figcaption></figure>")
    parts.append("<h2>Table</h2><table><tr><th>scene</th><th>parameter</th><th>level</th>"
                 "<th>policy</th>" + "".join(f"<th>{html.escape(metric_labels[m])}</th>"
                                            for m in metrics) + "</tr>")
    wide = table.pivot_table(index=["scene", "parameter", "level", "policy"], columns="metric",
                             values="mean", sort=False)
    for (scene, parameter, level, policy), row in wide.iterrows():
        parts.append(f"<tr><td>{html.escape(scene)}</td><td>{html.escape(parameter)}</td>"
                     f"<td class='num'>{level:g}</td><td>{html.escape(policy)}</td>"
                     + "".join(f"<td class='num'>{_fmt(row.get(m, np.nan))}</td>"
                               for m in metrics) + "</tr>")
    parts.append("</table><h2>Study</h2><pre>" + html.escape(
        json.dumps(info, indent=2, sort_keys=True)) + "</pre></body></html>")
    write_text(path, "".join(parts))
    return path
