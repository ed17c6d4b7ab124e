"""Figures of `cegt sensitivity`: metrics against one parameter, heatmaps over two.

One-parameter sweeps: one figure per scenario with a panel per metric (collisions, mean speed,
total reward, time below the 4 s TTC threshold); a line per policy through the point means and a
band for the 95 % bootstrap interval of each mean. Two-parameter grids: one figure per scenario,
a row per metric and a column per policy; within a row every policy shares the colour scale, so
the panels can be compared by colour.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.ticker import NullFormatter

from ..results import atomic_write
from . import style

CI_NOTE = "line: mean over runs; band: 95 % bootstrap CI"


def _short(value: float) -> str:
    """A cell label of at most about four characters: 0.42, 12.5, 38k, -1.2M."""
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(value) >= scale:
            return f"{value / scale:.2g}{suffix}" if abs(value) < 10 * scale \
                else f"{value / scale:.0f}{suffix}"
    return f"{value:.3g}"


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=style.DPI,
                                             metadata={"Software": None}))
    return path


def sweep_figure(table: pd.DataFrame, key: str, policies, title: str, metrics: dict[str, str],
                 log: bool = False):
    """Four panels: each of `metrics` (column: axis label) against the parameter `key`, one line
    and band per policy."""
    metrics, labels = tuple(metrics), metrics
    fig = style.new_figure(8.0, 5.6)
    axes = fig.subplots(2, 2, sharex=True).ravel()
    for ax, m in zip(axes, metrics, strict=True):
        for policy in style.ordered_policies(policies):
            part = table[table.policy == policy].sort_values(key)
            x = part[key].to_numpy(float)
            color = style.policy_color(policy)
            ax.plot(x, part[m], color=color, marker="o", markersize=3, linewidth=1.5,
                    label=style.policy_label(policy), zorder=style.policy_zorder(policy) + 1)
            ax.fill_between(x, part[f"{m}_ci_low"], part[f"{m}_ci_high"], color=color,
                            alpha=0.18, linewidth=0, zorder=style.policy_zorder(policy))
        ax.set_ylabel(labels[m], fontsize=9)
        if log:
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(NullFormatter())
        values = np.sort(table[key].unique())
        if log or len(values) <= 9:  # ticks at the swept values
            ax.set_xticks(values, [f"{v:.3g}" for v in values])
        style.finish_axes(ax)
    for ax in axes[2:]:
        ax.set_xlabel(key, fontsize=9)
    axes[0].legend(fontsize=7.5, title=CI_NOTE, title_fontsize=7, loc="best")
    fig.suptitle(title, fontsize=10)
    return fig


def grid_figure(table: pd.DataFrame, keys: tuple[str, str], policies, title: str,
                metrics: dict[str, str]):
    """Heatmaps of every one of `metrics` (rows; column: label) for every policy (columns) over
    two parameters."""
    metrics, labels = tuple(metrics), metrics
    policies = style.ordered_policies(policies)
    fig = style.new_figure(2.4 * len(policies) + 1.2, 2.1 * len(metrics) + 0.5)
    axes = np.atleast_2d(fig.subplots(len(metrics), len(policies), squeeze=False))
    xs = np.sort(table[keys[1]].unique())
    ys = np.sort(table[keys[0]].unique())
    for row, m in enumerate(metrics):
        grids = {}
        for policy in policies:
            part = table[table.policy == policy].pivot_table(index=keys[0], columns=keys[1],
                                                             values=m)
            grids[policy] = part.reindex(index=ys, columns=xs).to_numpy(float)
        finite = np.concatenate([g[np.isfinite(g)] for g in grids.values()])
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        hi = hi if hi > lo else lo + 1e-9
        for col, policy in enumerate(policies):
            ax = axes[row, col]
            image = ax.imshow(grids[policy], origin="lower", aspect="auto", cmap="viridis",
                              vmin=lo, vmax=hi)
            ax.set_xticks(range(len(xs)), [f"{v:.4g}" for v in xs], fontsize=7, rotation=45)
            ax.set_yticks(range(len(ys)), [f"{v:.4g}" for v in ys], fontsize=7)
            if len(xs) * len(ys) <= 49:
                for (i, j), value in np.ndenumerate(grids[policy]):
                    if np.isfinite(value):
                        ax.text(j, i, _short(value), ha="center", va="center", fontsize=6,
                                color="white" if value < (lo + hi) / 2 else "black")
            if row == 0:
                ax.set_title(style.policy_label(policy), fontsize=9,
                             color=style.policy_color(policy))
            if row == len(metrics) - 1:
                ax.set_xlabel(keys[1], fontsize=8)
            if col == 0:
                ax.set_ylabel(f"{labels[m]}\n{keys[0]}", fontsize=8)
        fig.colorbar(image, ax=list(axes[row]), shrink=0.9, pad=0.01)
    fig.suptitle(title + " (mean over runs)", fontsize=10)
    return fig


def render_sweep(sweep, table: pd.DataFrame, folder: Path, metrics: dict[str, str],
                 scenario_labels: dict[str, str]) -> list[Path]:
    """Every figure of a sweep as PNG under `folder`; returns the files written.

    `sweep` is the experiment's description (params with key and log, scenarios, policies, runs,
    seed), `metrics` the columns drawn with their labels, `scenario_labels` the label of each
    scenario in the table: what to draw is the experiment's to say, so viz imports none of it."""
    written = []
    keys = tuple(p.key for p in sweep.params)
    for scenario in sweep.scenarios:
        label = scenario_labels[scenario]
        part = table[table.scenario == label]
        title = f"{label}: {sweep.runs} runs per point, seed {sweep.seed}, common initial states"
        if len(keys) == 1:
            fig = sweep_figure(part, keys[0], sweep.policies, title, metrics,
                               sweep.params[0].log)
        else:
            fig = grid_figure(part, keys, sweep.policies, title, metrics)
        written.append(_save(fig, Path(folder) / f"{label}_{'_'.join(keys)}.png"))
    return written
