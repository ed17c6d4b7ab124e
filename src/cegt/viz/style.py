"""Shared look of every figure: one colour per policy, one per AV, the mean-and-band helper.

Nothing here touches matplotlib's global state: figures are `matplotlib.figure.Figure` objects
with an Agg canvas attached (`new_figure`), so importing this module selects no backend and changes
no rcParams.
"""

from __future__ import annotations

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

# Policies in the order they are drawn and listed; colours from the Okabe-Ito / Tableau sets so the
# five policies stay distinguishable side by side and the paper's CEGT stands out in green.
POLICY_ORDER = ("cegt", "egt", "nash", "stackelberg", "idm", "sumo-krauss", "sumo-idm")
POLICY_COLORS = {
    "cegt": "#009E73",         # green
    "egt": "#56B4E9",          # sky blue
    "nash": "#D55E00",         # vermilion
    "stackelberg": "#CC79A7",  # reddish purple
    "idm": "#7F7F7F",          # grey
    "sumo-krauss": "#E69F00",  # orange
    "sumo-idm": "#0072B2",     # blue
    "human": "#000000",        # black: the human drivers of docs/stress.md
}
POLICY_LABELS = {
    "cegt": "CEGT", "egt": "EGT", "nash": "Nash", "stackelberg": "Stackelberg", "idm": "IDM",
    "sumo-krauss": "SUMO Krauss", "sumo-idm": "SUMO IDM", "human": "human",
}
_EXTRA_COLORS = ("#8C564B", "#BCBD22", "#17BECF", "#1F77B4", "#9467BD", "#FF7F0E")

# The paper draws AV 1-4 as green, blue, yellow and purple rectangles (Fig. 6, 15).
AV_COLORS = ("#2CA02C", "#1F77B4", "#E6B800", "#9467BD", "#D62728", "#8C564B", "#17BECF",
             "#7F7F7F", "#BCBD22", "#E377C2")

BAND_NOTE = "line: mean; band: mean ± 1 s.d. across runs"
DPI = 110
COLLISION_EDGE = "#D62728"


def policy_color(name: str) -> str:
    """The colour of a policy, the same in every figure; unknown names get a stable extra colour."""
    if name in POLICY_COLORS:
        return POLICY_COLORS[name]
    return _EXTRA_COLORS[sum(map(ord, name)) % len(_EXTRA_COLORS)]


def policy_label(name: str) -> str:
    return POLICY_LABELS.get(name, name)


def ordered_policies(names) -> list[str]:
    """Present policies in the canonical drawing order, unknown ones after in their given order."""
    names = list(dict.fromkeys(str(n) for n in names))
    known = [p for p in POLICY_ORDER if p in names]
    return known + [p for p in names if p not in POLICY_ORDER]


def av_color(vehicle: int) -> str:
    """Colour of AV `vehicle` (1-based): green, blue, yellow, purple, then a cycle."""
    return AV_COLORS[(int(vehicle) - 1) % len(AV_COLORS)]


def av_label(vehicle: int) -> str:
    return f"AV {int(vehicle)}"


def new_figure(width: float = 7.5, height: float = 4.5) -> Figure:
    """A figure (inches) with its own Agg canvas and constrained layout; no pyplot, no globals."""
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def mean_sd(samples) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, standard deviation (ddof 1; 0 for a single sample) and count over axis 0, NaN-aware.

    Columns without any finite sample give NaN mean and sd, silently.
    """
    values = np.atleast_2d(np.asarray(samples, dtype=float))
    ok = np.isfinite(values)
    count = ok.sum(axis=0)
    filled = np.where(ok, values, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, filled.sum(axis=0) / np.maximum(count, 1), np.nan)
        dev = np.where(ok, values - mean, 0.0)
        var = (dev * dev).sum(axis=0) / np.maximum(count - 1, 1)
    sd = np.where(count > 1, np.sqrt(var), np.where(count == 1, 0.0, np.nan))
    return mean, sd, count


def band(ax, t, samples, color, label, *, alpha: float = 0.18, linewidth: float = 1.6,
         linestyle: str = "-", zorder: float = 2.0):
    """Draw the mean over runs (rows of `samples`, shape (runs, len(t))) and a ±1 s.d. band.

    The band is mean ± one standard deviation across runs (not a confidence interval); figures
    say so with `BAND_NOTE` in their legend title. Returns the mean line.
    """
    mean, sd, _ = mean_sd(samples)
    t = np.asarray(t, dtype=float)
    (line,) = ax.plot(t, mean, color=color, label=label, linewidth=linewidth, linestyle=linestyle,
                      zorder=zorder + 1)
    if np.isfinite(sd).any() and np.nanmax(sd) > 0:
        ax.fill_between(t, mean - sd, mean + sd, color=color, alpha=alpha, linewidth=0,
                        zorder=zorder)
    return line


def policy_zorder(name: str) -> float:
    """Draw order: CEGT's line on top of the baselines when the curves coincide."""
    order = POLICY_ORDER.index(name) if name in POLICY_ORDER else len(POLICY_ORDER)
    return 2.0 + 0.1 * (len(POLICY_ORDER) - order)


def threshold_line(ax, value: float, label: str | None = None) -> None:
    """The TTC safety threshold as a dashed black line."""
    ax.axhline(value, color="black", linestyle="--", linewidth=1.0,
               label=label if label is not None else f"{value:g} s threshold")


def finish_axes(ax, *, grid: bool = True) -> None:
    if grid:
        ax.grid(True, linewidth=0.5, alpha=0.4)
    ax.tick_params(labelsize=8.5)


# ---------------------------------------------------------------- road drawing (data coordinates)

ROAD_FACE = "#EDEDED"
MARKING = "#555555"


def vehicle_outline(x, y, heading, length: float, width: float) -> np.ndarray:
    """Corners (..., 4, 2) of vehicles centred at (x, y), rotated by `heading` (rad), to scale."""
    x, y, heading = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float),
                                        np.asarray(heading, float))
    dx = np.array([-0.5, 0.5, 0.5, -0.5]) * length
    dy = np.array([-0.5, -0.5, 0.5, 0.5]) * width
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    return np.stack([x[..., None] + c * dx - s * dy, y[..., None] + s * dx + c * dy], axis=-1)


def road_edges(n_lanes: int, lane_width: float) -> tuple[float, float]:
    """Lower and upper road edge (m): lane k is centred at y = k * lane_width."""
    return -0.5 * lane_width, (n_lanes - 0.5) * lane_width


def draw_road(ax, x0: float, x1: float, n_lanes: int, lane_width: float,
              offset: float = 0.0) -> None:
    """Road surface, solid edges and dashed lane dividers between x0 and x1, shifted by `offset`."""
    lo, hi = road_edges(n_lanes, lane_width)
    ax.fill_between([x0, x1], lo + offset, hi + offset, color=ROAD_FACE, linewidth=0, zorder=0)
    ax.hlines([lo + offset, hi + offset], x0, x1, colors=MARKING, linewidth=1.0, zorder=1)
    dividers = [(k + 0.5) * lane_width + offset for k in range(n_lanes - 1)]
    if dividers:
        ax.hlines(dividers, x0, x1, colors=MARKING, linewidth=0.8, linestyles=(0, (6, 6)),
                  zorder=1)
