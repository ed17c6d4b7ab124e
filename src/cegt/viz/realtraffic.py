"""Figures and the HTML page of `cegt compare-human`: policies against the recorded humans.

Told what to draw (it imports no experiment and nothing of cegt.realtraffic): per scene the
time series of one vehicle and the means over the compared vehicles, human and each policy; the
pooled samples of speed, gap, time headway and TTC per policy. The page opens with a summary
(what was compared and the headline numbers), then the table, the figures, the sources.
"""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np
import pandas as pd

from ..results import atomic_write, inside
from . import style
from .report import CSS, FigureEntry, _image, table_html

HUMAN_COLOR = "#000000"
QUANTITIES = (("speed", "speed (m/s)"), ("gap", "gap to the leader (m)"),
              ("headway", "time headway (s)"), ("ttc", "TTC (s)"))


def _color(label: str) -> str:
    return HUMAN_COLOR if label == "human" else style.policy_color(label)


def _name(label: str) -> str:
    return "human (recorded)" if label == "human" else style.policy_label(label)


def _save(fig, path: Path) -> Path:
    atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=style.DPI,
                                             metadata={"Software": None}))
    return path


def _order(labels) -> list[str]:
    labels = list(labels)
    return (["human"] if "human" in labels else []) + style.ordered_policies(
        [lab for lab in labels if lab != "human"])


def time_figure(scene: str, series: dict):
    """Speed and gap over time: the longest-present compared vehicle, and the mean over all."""
    fig = style.new_figure(11, 6.5)
    axes = fig.subplots(2, 2, sharex=True)
    t = series["t"]
    for col, (key, mean_key, what) in enumerate((("speed", "mean_speed", "speed (m/s)"),
                                                  ("gap", "mean_gap", "gap (m)"))):
        for label in _order(series[key]):
            kw = dict(color=_color(label), lw=2.2 if label == "human" else 1.4,
                      ls="--" if label == "human" else "-", label=_name(label))
            axes[0, col].plot(t, series[key][label], **kw)
            axes[1, col].plot(t, series[mean_key][label], **kw)
        axes[0, col].set_ylabel(f"vehicle {series['vehicle']}: {what}")
        axes[1, col].set_ylabel(f"mean over compared vehicles: {what}")
        axes[1, col].set_xlabel("t (s)")
        for ax in axes[:, col]:
            style.finish_axes(ax)
    axes[0, 0].legend(fontsize=8, ncols=2)
    fig.suptitle(f"{scene}: humans (dashed) and policies from the same start")
    return fig


def distribution_figure(samples: dict[str, dict[str, list[np.ndarray]]]):
    """Empirical distribution functions of speed, gap, time headway and TTC, pooled over scenes."""
    fig = style.new_figure(11, 6.5)
    axes = fig.subplots(2, 2).reshape(-1)
    for ax, (key, what) in zip(axes, QUANTITIES, strict=True):
        for label in _order(samples):
            values = np.concatenate(samples[label].get(key, [np.zeros(0)]))
            values = np.sort(values[np.isfinite(values)])
            if key == "ttc":
                values = values[values < 30]
            if not values.size:
                continue
            ax.step(values, np.arange(1, values.size + 1) / values.size, where="post",
                    color=_color(label), lw=2.2 if label == "human" else 1.4,
                    ls="--" if label == "human" else "-", label=_name(label))
        if key == "ttc":
            style.threshold_line(ax, 4.0, "4 s")
        ax.set_xlabel(what + (" (below 30 s)" if key == "ttc" else ""))
        ax.set_ylabel("share of vehicle-steps")
        style.finish_axes(ax)
    axes[0].legend(fontsize=8)
    fig.suptitle("Distributions over the compared vehicles' steps (humans dashed)")
    return fig


def render(series: dict[str, dict], samples: dict, folder: Path) -> list[FigureEntry]:
    """Every figure as PNG in `folder`; their entries for the page."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for scene, data in series.items():
        path = _save(time_figure(scene, data), inside(folder, f"time-{scene}.png"))
        out.append(FigureEntry(f"time-{scene}", f"{scene}: speed and gap over time, vehicle "
                               f"{data['vehicle']} and the mean over the compared vehicles",
                               "", path))
    path = _save(distribution_figure(samples), folder / "distributions.png")
    out.append(FigureEntry("distributions", "Distributions of speed, gap, time headway and TTC "
                           "(pooled over scenes)", "", path))
    return out


def _lead(table: pd.DataFrame) -> str:
    rows = table[table.scene == "total"] if (table.scene == "total").any() else table
    scenes = sorted(set(table.scene) - {"total"})
    human = rows[rows.policy == "human"]
    others = rows[rows.policy != "human"]
    parts = [f"{len(scenes)} scene(s): {html.escape(', '.join(scenes))}."]
    if len(others) and others.speed_rmse.notna().any():
        best = others.loc[others.speed_rmse.idxmin()]
        parts.append(f"Closest to the humans in speed: <b>{html.escape(_name(best.policy))}</b> "
                     f"(speed RMSE {best.speed_rmse:.3g} m/s, spacing RMSE "
                     f"{best.spacing_rmse:.3g} m).")
    if len(human):
        h = human.iloc[0]
        parts.append(f"Humans: mean speed {h.mean_speed:.3g} m/s, {h.time_ttc_below_4s:.3g} s "
                     f"below 4 s TTC, {int(h.collisions)} overlap(s).")
    return " ".join(parts)


def page(table: pd.DataFrame, figures: list[FigureEntry], meta: dict, path: Path) -> Path:
    """The self-contained HTML page (images inline, no script)."""
    cols = list(table.columns)
    key = figures[-1]
    body = ["<h1>Policies against the recorded humans</h1>",
            "<section class='summary' id='summary'><h2>Summary</h2>",
            f"<p class='lead'>{_lead(table)}</p>",
            table_html(table[table.scene == "total"] if (table.scene == "total").any()
                       else table, cols),
            f"<figure class='key'><img src='{_image(key.png)}' alt='{html.escape(key.name)}'>"
            f"<figcaption>{html.escape(key.caption)}</figcaption></figure>",
            "<p class='note'>RMSE: per vehicle against its recording, over the steps both are "
            "on the road, then the mean over vehicles; gaps with each vehicle's own recorded "
            "length; collisions: overlaps (gap &lt; 0) that begin. docs/real-traffic.md.</p>",
            "</section>", "<h2>Every scene and policy</h2>", table_html(table, cols)]
    for fig in figures:
        body.append(f"<figure id='{html.escape(fig.name)}'><img src='{_image(fig.png)}' "
                    f"alt='{html.escape(fig.name)}'><figcaption>{html.escape(fig.caption)}"
                    "</figcaption></figure>")
    body.append("<h2>Sources and versions</h2>")
    body.append(f"<pre>{html.escape(json.dumps(meta, indent=2, default=str))}</pre>")
    text = ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            "<title>cegt compare-human</title>"
            f"<style>{CSS}</style></head><body>{''.join(body)}</body></html>\n")
    atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))
    return path
