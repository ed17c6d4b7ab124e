"""Figures of `cegt calibrate`: the objective over the search, and its projection on every field."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.ticker import NullFormatter

from ..results import atomic_write
from . import style

PHASE_COLORS = {"default": "#000000", "lhs": "#9E9E9E", "poll": "#0072B2"}


def _phase(row: dict) -> str:
    return "poll" if str(row["phase"]).startswith("poll") else str(row["phase"])


def _floor(values: np.ndarray) -> np.ndarray:
    return np.maximum(values, 1e-3)  # log axis: J = 0 drawn at 1e-3


def convergence_figure(history: list[dict]):
    fig = style.new_figure(7.0, 3.6)
    ax = fig.subplots()
    index = np.array([r["index"] for r in history])
    objective = _floor(np.array([r["objective"] for r in history], float))
    for phase, color in PHASE_COLORS.items():
        mask = np.array([_phase(r) == phase for r in history])
        if mask.any():
            ax.scatter(index[mask], objective[mask], s=9 if phase != "default" else 30,
                       color=color, label={"default": "defaults", "lhs": "Latin hypercube",
                                           "poll": "pattern search"}[phase], zorder=3)
    ax.plot(index, np.minimum.accumulate(objective), color="#D55E00", linewidth=1.4,
            label="best so far", zorder=4)
    ax.set_yscale("log")
    ax.set_xlabel("evaluation")
    ax.set_ylabel("objective J (log)")
    ax.legend(fontsize=8)
    style.finish_axes(ax)
    return fig


def projections_figure(history: list[dict], summary: dict,
                       fields: Sequence[tuple[str, float, bool]]):
    """The objective against each searched field; `fields`: (key, default value, log axis) of
    each, in the search's order (the experiment's to say: viz imports none of it)."""
    cols = 5
    fig, axes, objective, phases = projection_panels(history, len(fields), cols, 2.3)
    for ax, (key, default, log) in zip(axes, fields, strict=False):
        x = np.array([r[key] for r in history], float)
        project(ax, x, phases, objective, history, default, summary["values"][key],
                summary["objective"], key, 8)
        if log:
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(NullFormatter())
    finish_projections(fig, axes, len(fields), cols, "objective")
    return fig


def projection_panels(history: list[dict], panels: int, cols: int, width: float):
    """(figure, axes, floored objective, phase) of a projections figure of `panels` panels,
    `cols` a row, each `width` inches wide."""
    rows = int(np.ceil(panels / cols))
    fig = style.new_figure(width * cols, 1.9 * rows + 0.4)
    axes = fig.subplots(rows, cols, sharey=True).ravel()
    objective = _floor(np.array([r["objective"] for r in history], float))
    return fig, axes, objective, np.array([_phase(r) for r in history])


def project(ax, x: np.ndarray, phases: np.ndarray, objective: np.ndarray, history: list[dict],
            default: float, best: float, best_objective: float, title: str, size: int) -> None:
    """One panel of a projections figure: every evaluation's objective against its value `x` of
    one field (by phase), the defaults (x, evaluation 0) and the best point (star)."""
    for phase in ("lhs", "poll"):
        mask = phases == phase
        ax.scatter(x[mask], objective[mask], s=5, color=PHASE_COLORS[phase], alpha=0.7)
    ax.scatter([default], [_floor(np.array([history[0]["objective"]]))[0]], marker="x",
               color="black", s=30, zorder=4)
    ax.scatter([best], [max(best_objective, 1e-3)], marker="*", color="#D55E00", s=70, zorder=5)
    ax.set_yscale("log")
    ax.set_title(title, fontsize=size)
    style.finish_axes(ax)
    ax.tick_params(labelsize=7)


def finish_projections(fig, axes, used: int, cols: int, what: str) -> None:
    """Hide the unused panels, label the rows and title a projections figure."""
    for ax in axes[used:]:
        ax.set_visible(False)
    for ax in axes[::cols]:
        ax.set_ylabel("J (log)", fontsize=8)
    fig.suptitle(f"{what} against each searched field (grey: Latin hypercube, blue: pattern "
                 "search, x: defaults, star: best)", fontsize=9)


def render_calibration(history: list[dict], summary: dict, folder: Path,
                       fields: Sequence[tuple[str, float, bool]]) -> list[Path]:
    """Both figures as PNG under `folder` (`fields`: see projections_figure)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, fig in (("convergence", convergence_figure(history)),
                      ("projections", projections_figure(history, summary, fields))):
        path = folder / f"{name}.png"
        atomic_write(path, lambda p, fig=fig: fig.savefig(p, format="png", dpi=style.DPI,
                                                         metadata={"Software": None}))
        written.append(path)
    return written
