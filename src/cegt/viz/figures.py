"""The paper's Figs. 5-21 drawn from simulation Results, and saving them as PNG and PDF.

`FIGURES` maps a figure name to its `FigureSpec`: the drawing function, a caption and the claim the
paper makes with it. Every function takes `data` (a dict of Results, keys below) and `curve_runs`
(the first runs used for curves; collision counts use every run) and returns a
`matplotlib.figure.Figure` with an Agg canvas, never touching pyplot or global state.

data keys: "lane_change" (one case-2 run in which AV 3 changes lanes), "case1" (all policies),
"case2_p100", "case2_p200", "case2_p300" (case 2 at collision penalties -100, -200, -300).

Bands are mean ± one standard deviation across runs. TTC curves average the signed TTC clipped to
[-100, 100] s (never an infinity); single-run TTC panels clip the TTC to [0, 60] s.
"""

from __future__ import annotations

import io
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Polygon

from ..results import Results, atomic_write, inside, load_results, sha256
from . import style

DATA_KEYS = ("lane_change", "case1", "case2_p100", "case2_p200", "case2_p300")
TTC_CLIP_SIGNED = 100.0   # s, mean signed TTC curves (Figs. 10-12)
TTC_CLIP_RUN = 60.0       # s, single-run TTC panels (Figs. 6, 15)
SNAPSHOT_EVERY = 2.0      # s, road snapshots (Figs. 6, 15)


@dataclass(frozen=True)
class FigureSpec:
    """One figure of the paper: how to draw it, what it shows and what the paper claims with it."""

    name: str
    paper: str
    function: Callable[..., Figure]
    data: tuple[str, ...]
    caption: str
    claim: str

    def render(self, data: dict[str, Results], curve_runs: int = 10) -> Figure:
        return self.function(data, curve_runs=curve_runs)


# ---------------------------------------------------------------- data helpers


def _need(data: dict[str, Results], key: str) -> Results:
    if key not in data:
        raise KeyError(f"this figure needs data[{key!r}] (a Results); given keys: "
                       f"{', '.join(map(repr, data)) or 'none'}")
    return data[key]


def _policies(results: Results, among: tuple[str, ...] | None = None) -> list[str]:
    present = style.ordered_policies(results.runs["policy"].astype(str).unique())
    return [p for p in present if among is None or p in among]


def _curve_runs(results: Results, curve_runs: int) -> np.ndarray:
    """The first `curve_runs` run indices (smallest first)."""
    return np.sort(results.runs["run"].unique())[:max(int(curve_runs), 1)]


def _vehicles(results: Results) -> list[int]:
    return sorted(int(v) for v in results.trajectories["vehicle"].unique())


def _single_policy(results: Results) -> str:
    """CEGT when present (the paper's single-run figures are CEGT runs), else the first policy."""
    present = _policies(results)
    if not present:
        raise ValueError("these results hold no policy")
    return "cegt" if "cegt" in present else present[0]


def _first_run(results: Results, policy: str) -> int:
    runs = results.runs.loc[results.runs["policy"].astype(str) == policy, "run"]
    return 0 if (runs == 0).any() else int(runs.min())


def _ttc_signed_clipped(values: np.ndarray) -> np.ndarray:
    """Signed TTC clipped to ±TTC_CLIP_SIGNED; inf (equal speeds) becomes the clip, NaN stays."""
    return np.clip(values, -TTC_CLIP_SIGNED, TTC_CLIP_SIGNED)


def _curves(results: Results, column: str, curve_runs: int, *, how: str = "sum",
            by_vehicle: bool = False, vehicles: tuple[int, ...] | None = None,
            transform: Callable[[np.ndarray], np.ndarray] | None = None):
    """Per-run time series of `column`, aggregated over vehicles (`how`) or kept per vehicle.

    Returns (t, {policy: samples}) or, with by_vehicle, (t, {(policy, vehicle): samples}); samples
    are arrays (runs, steps) over the first `curve_runs` runs. NaN values (no leader) are skipped.
    """
    tr = results.trajectories
    mask = tr["run"].isin(_curve_runs(results, curve_runs))
    if vehicles is not None:
        mask &= tr["vehicle"].isin(vehicles)
    frame = tr.loc[mask, ["policy", "run", "step", "vehicle", column]]
    frame["policy"] = frame["policy"].astype(str)
    if transform is not None:
        frame[column] = transform(frame[column].to_numpy(dtype=float))
    keys = ["policy", "vehicle", "run", "step"] if by_vehicle else ["policy", "run", "step"]
    grouped = frame.groupby(keys, sort=True)[column]
    series = grouped.sum(min_count=1) if how == "sum" else grouped.mean()
    wide = series.unstack("step")
    t = wide.columns.to_numpy(dtype=float) * results.config.dynamics.dt
    level = ["policy", "vehicle"] if by_vehicle else "policy"
    out = {key: block.to_numpy(dtype=float)
           for key, block in wide.groupby(level=level, sort=False)}
    return t, out


def _run_arrays(results: Results, policy: str, run: int, columns: list[str]):
    """(t, vehicles, {column: array (steps, vehicles)}) of one run of one policy."""
    tr = results.trajectories
    sub = tr.loc[(tr["policy"].astype(str) == policy) & (tr["run"] == run),
                 ["step", "vehicle", *columns]]
    if sub.empty:
        raise ValueError(f"no run {run} of policy {policy!r} in these results")
    arrays = {}
    for col in columns:
        wide = sub.pivot(index="step", columns="vehicle", values=col)
        arrays[col] = wide.to_numpy(dtype=float)
    if "x" in arrays and results.config.road.periodic:   # a ring: draw the distance travelled
        arrays["x"] = np.unwrap(arrays["x"], period=results.config.road.length, axis=0)
    t = wide.index.to_numpy(dtype=float) * results.config.dynamics.dt
    return t, [int(v) for v in wide.columns], arrays


# ---------------------------------------------------------------- drawing helpers


def _legend(ax, *, title: str | None = None, loc: str = "best", ncols: int = 1, **kw) -> None:
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(loc=loc, fontsize=8, title=title, title_fontsize=7.5, ncols=ncols,
                  framealpha=0.85, **kw)


def _band_title(n_runs: int) -> str:
    return f"{style.BAND_NOTE} ({n_runs} runs)"


def _empty(ax, message: str) -> None:
    ax.text(0.5, 0.5, message, transform=ax.transAxes, ha="center", va="center", fontsize=9,
            color="0.4")


def _draw_vehicles(ax, x, y, heading, vehicles, config, *, offset: float = 0.0,
                   collided=None, alpha: float = 0.95, zorder: float = 3) -> None:
    corners = style.vehicle_outline(x, np.asarray(y) + offset, heading, config.vehicles.length,
                                    config.vehicles.width)
    for k, vehicle in enumerate(vehicles):
        hit = collided is not None and bool(collided[k])
        ax.add_patch(Polygon(corners[k], closed=True, facecolor=style.av_color(vehicle),
                             edgecolor=style.COLLISION_EDGE if hit else "black",
                             linewidth=1.4 if hit else 0.5, alpha=alpha, zorder=zorder))


def _av_handles(vehicles) -> list[Patch]:
    return [Patch(facecolor=style.av_color(v), edgecolor="black", linewidth=0.5,
                  label=style.av_label(v)) for v in vehicles]


def _single_run_overview(results: Results, case: str, fig_no: str) -> Figure:
    """Figs. 6 and 15: road snapshots every 2 s, TTC and speed per AV of one CEGT run."""
    config = results.config
    policy = _single_policy(results)
    run = _first_run(results, policy)
    t, vehicles, arr = _run_arrays(results, policy, run, ["x", "y", "v", "ttc", "gap",
                                                          "in_collision"])
    fig = style.new_figure(7.8, 7.2)
    grid = fig.add_gridspec(2, 2, height_ratios=[1.25, 1.0])
    ax_road = fig.add_subplot(grid[0, :])
    ax_ttc = fig.add_subplot(grid[1, 0])
    ax_v = fig.add_subplot(grid[1, 1])

    # (a) one strip of road per snapshot, top to bottom in time; x and lanes to scale.
    lane_w, n_lanes = config.road.lane_width, config.road.n_lanes
    lo, hi = style.road_edges(n_lanes, lane_w)
    pitch = (hi - lo) + 0.8 * lane_w
    dt = config.dynamics.dt
    every = max(int(round(SNAPSHOT_EVERY / dt)), 1)
    snaps = list(range(0, len(t), every))
    half = 0.5 * config.vehicles.length
    x0 = float(np.nanmin(arr["x"][snaps])) - 3 * half
    x1 = float(np.nanmax(arr["x"][snaps])) + 3 * half
    ticks, labels = [], []
    for row, s in enumerate(snaps):
        offset = -row * pitch
        style.draw_road(ax_road, x0, x1, n_lanes, lane_w, offset)
        _draw_vehicles(ax_road, arr["x"][s], arr["y"][s], 0.0, vehicles, config, offset=offset,
                       collided=arr["in_collision"][s] > 0)
        ticks.append(offset + 0.5 * (lo + hi))
        labels.append(f"t = {t[s]:g} s")
    ax_road.set_yticks(ticks, labels)
    ax_road.set_xlim(x0, x1)
    # headroom above the first strip for the AV legend
    ax_road.set_ylim(lo - (len(snaps) - 1) * pitch - 0.3 * lane_w, hi + 0.3 * lane_w + pitch)
    ax_road.set_xlabel("longitudinal position x [m] (driving left to right)")
    ax_road.set_ylabel(f"snapshot time\n(each strip: {n_lanes} × {lane_w:g} m lane)", fontsize=8.5)
    ax_road.set_title(f"(a) road every {SNAPSHOT_EVERY:g} s, vehicles {config.vehicles.length:g} × "
                      f"{config.vehicles.width:g} m to scale (red edge: in collision)",
                      fontsize=9.5)
    ax_road.legend(handles=_av_handles(vehicles), loc="upper left", fontsize=8,
                   ncols=min(len(vehicles), 8), framealpha=0.85)
    style.finish_axes(ax_road, grid=False)

    # (b) TTC per AV with a leader, clipped so "not closing" (inf) shows as the ceiling.
    ttc = np.where(np.isnan(arr["gap"]), np.nan, np.clip(arr["ttc"], 0.0, TTC_CLIP_RUN))
    for k, vehicle in enumerate(vehicles):
        if np.isfinite(ttc[:, k]).any():
            ax_ttc.plot(t, ttc[:, k], color=style.av_color(vehicle), label=style.av_label(vehicle),
                        linewidth=1.5)
    style.threshold_line(ax_ttc, config.metrics.ttc_threshold)
    ax_ttc.set_ylim(-1, TTC_CLIP_RUN + 3)
    ax_ttc.set_xlabel("time t [s]")
    ax_ttc.set_ylabel(f"TTC to leader [s]\n(clipped to [0, {TTC_CLIP_RUN:g}] s; "
                      f"{TTC_CLIP_RUN:g} = not closing)", fontsize=8.5)
    ax_ttc.set_title("(b) time-to-collision", fontsize=9.5)
    _legend(ax_ttc, loc="lower right", ncols=2)
    style.finish_axes(ax_ttc)

    # (c) speed per AV.
    for k, vehicle in enumerate(vehicles):
        ax_v.plot(t, arr["v"][:, k], color=style.av_color(vehicle), label=style.av_label(vehicle),
                  linewidth=1.5)
    ax_v.set_xlabel("time t [s]")
    ax_v.set_ylabel("speed v [m/s]")
    ax_v.set_title("(c) speed", fontsize=9.5)
    _legend(ax_v, ncols=2)
    style.finish_axes(ax_v)
    fig.suptitle(f"{fig_no}: one {style.policy_label(policy)} run ({case}, run {run})",
                 fontsize=11)
    return fig


def _causal_figure(results: Results, case: str, fig_no: str) -> Figure:
    """Figs. 7 and 16: causal influence C_i(t) of every AV in one CEGT run."""
    policy = _single_policy(results)
    run = _first_run(results, policy)
    t, vehicles, arr = _run_arrays(results, policy, run, ["causal_influence"])
    fig = style.new_figure(7.5, 4.2)
    ax = fig.add_subplot()
    for k, vehicle in enumerate(vehicles):
        ax.plot(t, arr["causal_influence"][:, k], color=style.av_color(vehicle),
                label=style.av_label(vehicle), linewidth=1.5)
    ax.axhline(0.0, color="black", linewidth=0.7)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("causal influence $C_i(t)$ (dimensionless)")
    ax.set_title(f"{fig_no}: causal influence per AV, {style.policy_label(policy)}, {case}, "
                 f"run {run}", fontsize=10.5)
    _legend(ax, ncols=len(vehicles), loc="lower right")
    style.finish_axes(ax)
    return fig


def _reward_total(results: Results, curve_runs: int, among: tuple[str, ...] | None,
                  title: str) -> Figure:
    """Figs. 8 and 13: cumulative total reward (sum over AVs of their cumulative reward)."""
    fig = style.new_figure(7.5, 4.5)
    ax = fig.add_subplot()
    t, curves = _curves(results, "cum_reward", curve_runs, how="sum")
    shown = [p for p in _policies(results, among) if p in curves]
    n_runs = 0
    for p in shown:
        samples = curves[p]
        n_runs = max(n_runs, samples.shape[0])
        final = style.mean_sd(samples[:, -1:])[0][0]
        style.band(ax, t, samples, style.policy_color(p),
                   f"{style.policy_label(p)} (mean {final:,.0f} at t = {t[-1]:g} s)",
                   zorder=style.policy_zorder(p))
    if not shown:
        _empty(ax, "no runs of the policies this figure compares")
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("cumulative total reward (sum over AVs)")
    ax.set_title(title, fontsize=10.5)
    _legend(ax, title=_band_title(n_runs), loc="upper left")
    style.finish_axes(ax)
    return fig


def _collisions_figure(results: Results, case: str, fig_no: str) -> Figure:
    """Figs. 9 and 17: collisions per run, distribution, every run and the mean, per policy."""
    fig = style.new_figure(7.5, 4.6)
    ax = fig.add_subplot()
    runs = results.runs.assign(policy=results.runs["policy"].astype(str))
    shown = _policies(results)
    rng = np.random.default_rng(0)   # fixed jitter: the same data give the same picture
    n_max = 0
    for pos, p in enumerate(shown):
        values = runs.loc[runs["policy"] == p, "collisions"].to_numpy(dtype=float)
        n_max = max(n_max, values.size)
        color = style.policy_color(p)
        if values.size > 1 and np.ptp(values) > 0:
            parts = ax.violinplot([values], positions=[pos], widths=0.75, showextrema=False)
            for body in parts["bodies"]:
                body.set_facecolor(color)
                body.set_edgecolor(color)
                body.set_alpha(0.28)
        ax.scatter(pos + rng.uniform(-0.17, 0.17, values.size), values, s=11, color=color,
                   alpha=0.6, edgecolors="none", zorder=3)
        mean = float(values.mean()) if values.size else np.nan
        ax.scatter([pos], [mean], marker="D", s=46, facecolor="white", edgecolor="black",
                   linewidth=1.2, zorder=4, label="mean" if pos == 0 else None)
        ax.hlines(mean, pos - 0.3, pos + 0.3, color="black", linewidth=1.2, zorder=4)
        top = float(values.max()) if values.size else 0.0
        ax.annotate(f"mean {mean:.2f}", (pos, top), xytext=(0, 6), textcoords="offset points",
                    ha="center", va="bottom", fontsize=8.5, fontweight="bold")
    if not shown:
        _empty(ax, "no runs")
    ax.set_xticks(range(len(shown)), [style.policy_label(p) for p in shown])
    ax.set_xlim(-0.6, max(len(shown), 1) - 0.4)
    ymax = float(runs["collisions"].max()) if len(runs) else 1.0
    ax.set_ylim(-0.5, max(ymax, 1.0) * 1.18 + 0.5)
    ax.set_xlabel("policy")
    ax.set_ylabel("collisions per run (count)")
    ax.set_title(f"{fig_no}: collisions per run, {case}, {n_max} runs per policy\n"
                 "(violin: distribution; dots: one run each, jittered sideways; diamond: mean)",
                 fontsize=10)
    _legend(ax, loc="upper right")
    style.finish_axes(ax)
    return fig


def _ttc_figure(results: Results, curve_runs: int, vehicles: tuple[int, ...] | None,
                title: str, what: str) -> Figure:
    """Figs. 10-12: mean signed TTC over time per policy (clipped to ±100 s before averaging)."""
    fig = style.new_figure(7.5, 4.6)
    ax = fig.add_subplot()
    t, curves = _curves(results, "ttc_signed", curve_runs, how="mean", vehicles=vehicles,
                        transform=_ttc_signed_clipped)
    n_runs = 0
    for p in _policies(results):
        if p in curves:
            n_runs = max(n_runs, curves[p].shape[0])
            style.band(ax, t, curves[p], style.policy_color(p), style.policy_label(p),
                       alpha=0.12, zorder=style.policy_zorder(p))
    style.threshold_line(ax, results.config.metrics.ttc_threshold)
    ax.axhline(0.0, color="0.3", linewidth=0.6)
    ax.set_ylim(-TTC_CLIP_SIGNED * 1.08, TTC_CLIP_SIGNED * 1.08)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(f"mean signed TTC [s], {what}\n(each value clipped to ±{TTC_CLIP_SIGNED:g} s; "
                  "< 0: gap opening)", fontsize=8.5)
    ax.set_title(title, fontsize=10.5)
    _legend(ax, title=_band_title(n_runs), loc="lower right", ncols=2)
    style.finish_axes(ax)
    return fig


def _per_av_figure(results: Results, column: str, curve_runs: int, ylabel: str,
                   title: str) -> Figure:
    """Figs. 14, 18-21: one panel per AV (2 columns), mean and band of `column` per policy."""
    vehicles = _vehicles(results)
    ncols = 2 if len(vehicles) > 1 else 1
    nrows = -(-len(vehicles) // ncols)
    fig = style.new_figure(7.8, 2.35 * nrows + 1.1)
    axes = fig.subplots(nrows, ncols, sharex=True, squeeze=False)
    t, curves = _curves(results, column, curve_runs, by_vehicle=True)
    shown = _policies(results)
    n_runs = 0
    for k, vehicle in enumerate(vehicles):
        ax = axes[k // ncols][k % ncols]
        for p in shown:
            samples = curves.get((p, vehicle))
            if samples is not None:
                n_runs = max(n_runs, samples.shape[0])
                style.band(ax, t, samples, style.policy_color(p), style.policy_label(p),
                           zorder=style.policy_zorder(p))
        ax.set_title(style.av_label(vehicle), fontsize=9.5, color=style.av_color(vehicle),
                     fontweight="bold")
        ax.set_ylabel(ylabel, fontsize=8.5)
        if k // ncols == nrows - 1 or k + ncols >= len(vehicles):
            ax.set_xlabel("time t [s]")
        style.finish_axes(ax)
    for k in range(len(vehicles), nrows * ncols):
        axes[k // ncols][k % ncols].set_visible(False)
    handles, labels = axes[0][0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncols=len(handles), fontsize=8.5,
                   title=_band_title(n_runs), title_fontsize=8)
    fig.suptitle(title, fontsize=10.5)
    return fig


# ---------------------------------------------------------------- the figures


def fig05_lane_change(data: dict[str, Results], curve_runs: int = 10) -> Figure:
    """Fig. 5: the lane change of AV 3 — (a) its path with the vehicle drawn at a few instants,
    (b) Vx, Vy, ax and steering angle against time."""
    results = _need(data, "lane_change")
    config = results.config
    policy = _single_policy(results)
    run = _first_run(results, policy)
    t, vehicles, arr = _run_arrays(results, policy, run,
                                   ["x", "y", "v", "vy", "a", "steering", "changing_lane"])
    changers = [v for v in config.vehicles.lane_changers if v in vehicles]
    moving = [v for k, v in enumerate(vehicles) if (arr["changing_lane"][:, k] > 0).any()]
    # the configured lane changer that did change, else any that did, else AV 3 as configured
    fallback = changers[0] if changers else vehicles[min(2, len(vehicles) - 1)]
    changer = next((v for v in changers if v in moving), moving[0] if moving else fallback)
    k = vehicles.index(changer)
    active = np.flatnonzero(arr["changing_lane"][:, k] > 0)
    if active.size:
        s0 = int(active[0])
        breaks = np.flatnonzero(np.diff(active) > 1)
        s1 = int(active[breaks[0]] if breaks.size else active[-1])
        s1 = min(s1 + 1, len(t) - 1)   # the first step back in a lane ends the manoeuvre
    else:
        s0, s1 = 0, len(t) - 1
    fig = style.new_figure(7.8, 7.4)
    grid = fig.add_gridspec(3, 2, height_ratios=[1.15, 1.0, 1.0])
    ax_path = fig.add_subplot(grid[0, :])
    panels = [fig.add_subplot(grid[1 + i // 2, i % 2]) for i in range(4)]

    # (a) the path in the x-y plane with the vehicle at five instants and its neighbours.
    lane_w, n_lanes = config.road.lane_width, config.road.n_lanes
    margin = 2.5 * config.vehicles.length
    x0, x1 = float(arr["x"][s0, k]) - margin, float(arr["x"][s1, k]) + margin
    style.draw_road(ax_path, x0, x1, n_lanes, lane_w)
    instants = np.unique(np.linspace(s0, s1, 5).round().astype(int))
    # Axis-aligned outlines: x and y scales differ here, so a rotated outline would look sheared;
    # the drawn path shows the heading.
    others = [j for j in range(len(vehicles)) if j != k]
    for s in instants:
        _draw_vehicles(ax_path, arr["x"][s, others], arr["y"][s, others], 0.0,
                       [vehicles[j] for j in others], config, alpha=0.3, zorder=2)
        _draw_vehicles(ax_path, arr["x"][s, [k]], arr["y"][s, [k]], 0.0, [changer], config,
                       zorder=4)
        ax_path.annotate(f"{t[s]:.1f} s", (arr["x"][s, k],
                                           arr["y"][s, k] + 0.5 * config.vehicles.width),
                         xytext=(0, 2), textcoords="offset points", ha="center", va="bottom",
                         fontsize=7.5, zorder=5)
    ax_path.plot(arr["x"][:, k], arr["y"][:, k], color="black", linewidth=1.0, zorder=3,
                 label=f"path of {style.av_label(changer)}")
    lo, hi = style.road_edges(n_lanes, lane_w)
    ax_path.set_xlim(x0, x1)
    ax_path.set_ylim(lo - 0.4, hi + 1.6)
    ax_path.set_xlabel("longitudinal position x [m]")
    ax_path.set_ylabel("lateral position y [m]")
    note = (f"{t[s0]:.1f}-{t[s1]:.1f} s" if active.size else "no lane change in this run")
    ax_path.set_title(f"(a) lane change of {style.av_label(changer)} ({note}); other AVs faded; "
                      "x and y scales differ", fontsize=9.5)
    ax_path.legend(handles=[*ax_path.get_legend_handles_labels()[0], *_av_handles(vehicles)],
                   loc="upper left", fontsize=7.5, ncols=len(vehicles) + 1, framealpha=0.85)
    style.finish_axes(ax_path, grid=False)

    # (b) longitudinal speed, lateral speed, longitudinal acceleration, steering angle.
    series = [("$V_x$ [m/s]", arr["v"][:, k], "longitudinal speed"),
              ("$V_y$ [m/s]", arr["vy"][:, k], "lateral speed"),
              ("$a_x$ [m/s²]", arr["a"][:, k], "longitudinal acceleration"),
              ("steering angle δ [deg]", np.degrees(arr["steering"][:, k]), "steering angle")]
    color = style.av_color(changer)
    for i, (ax, (label, values, name)) in enumerate(zip(panels, series, strict=True)):
        if active.size:
            ax.axvspan(t[s0], t[s1], color="0.85", linewidth=0, zorder=0,
                       label="lane change" if i == 0 else None)
        ax.plot(t, values, color=color, linewidth=1.5, label=style.av_label(changer) if i == 0
                else None)
        ax.set_ylabel(label, fontsize=8.5)
        ax.set_title(f"(b{i + 1}) {name}", fontsize=9)
        if i >= 2:
            ax.set_xlabel("time t [s]")
        style.finish_axes(ax)
    _legend(panels[0], loc="best")
    fig.suptitle(f"Fig. 5: quintic-polynomial lane change, {style.policy_label(policy)}, "
                 f"{config.scenario.name}, run {run}", fontsize=11)
    return fig


def fig06_case1_run(data: dict[str, Results], curve_runs: int = 10) -> Figure:
    """Fig. 6: one CEGT run of case 1 — road snapshots, TTC and speed per AV."""
    return _single_run_overview(_need(data, "case1"), "case 1", "Fig. 6")


def fig07_case1_causal(data: dict[str, Results], curve_runs: int = 10) -> Figure:
    """Fig. 7: causal influence per AV, one CEGT run of case 1."""
    return _causal_figure(_need(data, "case1"), "case 1", "Fig. 7")


def fig08_case1_reward_cegt_egt(data: dict[str, Results], curve_runs: int = 10) -> Figure:
    """Fig. 8: cumulative total reward, CEGT vs EGT, case 1."""
    return _reward_total(_need(data, "case1"), curve_runs, ("cegt", "egt"),
                         "Fig. 8: cumulative total reward, CEGT vs EGT, case 1")


def fig09_case1_collisions(data: dict[str, Results], curve_runs: int = 10) -> Figure:
    """Fig. 9: collisions per run, every policy, case 1 (all runs)."""
    return _collisions_figure(_need(data, "case1"), "case 1", "Fig. 9")


def fig10_case1_ttc_all(data: dict[str, Results], curve_runs: int = 10) -> Figure:
    """Fig. 10: mean signed TTC over all AVs with a leader, case 1."""
    return _ttc_figure(_need(data, "case1"), curve_runs, None,
                       "Fig. 10: mean TTC of all AVs, case 1", "all AVs with a leader")


def fig11_case1_ttc_av1_av2(data: dict[str, Results], curve_runs: int = 10) -> Figure:
    """Fig. 11: mean signed TTC of AV 2 to its leader AV 1, case 1."""
    return _ttc_figure(_need(data, "case1"), curve_runs, (2,),
                       "Fig. 11: mean TTC between AV 1 and AV 2, case 1", "AV 2 to AV 1")


def fig12_case1_ttc_av3_av4(data: dict[str, Results], curve_runs: int = 10) -> Figure:
    """Fig. 12: mean signed TTC of AV 4 to its leader AV 3, case 1."""
    return _ttc_figure(_need(data, "case1"), curve_runs, (4,),
                       "Fig. 12: mean TTC between AV 3 and AV 4, case 1", "AV 4 to AV 3")


def fig13_case1_reward(data: dict[str, Results], curve_runs: int = 10) -> Figure:
    """Fig. 13: cumulative total reward, every policy, case 1."""
    return _reward_total(_need(data, "case1"), curve_runs, None,
                         "Fig. 13: cumulative total reward, all policies, case 1")


def fig14_case1_speed(data: dict[str, Results], curve_runs: int = 10) -> Figure:
    """Fig. 14: speed per AV, every policy, case 1."""
    return _per_av_figure(_need(data, "case1"), "v", curve_runs, "speed v [m/s]",
                          "Fig. 14: speed per AV, case 1")


def fig15_case2_run(data: dict[str, Results], curve_runs: int = 10) -> Figure:
    """Fig. 15: one CEGT run of case 2 (penalty -100) — road snapshots, TTC and speed per AV."""
    return _single_run_overview(_need(data, "case2_p100"), "case 2", "Fig. 15")


def fig16_case2_causal(data: dict[str, Results], curve_runs: int = 10) -> Figure:
    """Fig. 16: causal influence per AV, one CEGT run of case 2."""
    return _causal_figure(_need(data, "case2_p100"), "case 2", "Fig. 16")


def fig17_case2_collisions(data: dict[str, Results], curve_runs: int = 10) -> Figure:
    """Fig. 17: collisions per run, every policy, case 2 (all runs)."""
    return _collisions_figure(_need(data, "case2_p100"), "case 2", "Fig. 17")


def fig18_case2_reward(data: dict[str, Results], curve_runs: int = 10) -> Figure:
    """Fig. 18: cumulative reward per AV, every policy, case 2."""
    return _per_av_figure(_need(data, "case2_p100"), "cum_reward", curve_runs,
                          "cumulative reward", "Fig. 18: cumulative reward per AV, case 2")


def _speed_case2(key: str, penalty: int, fig_no: str):
    def draw(data: dict[str, Results], curve_runs: int = 10) -> Figure:
        return _per_av_figure(_need(data, key), "v", curve_runs, "speed v [m/s]",
                              f"{fig_no}: speed per AV, case 2, collision penalty {penalty}")

    draw.__name__ = f"{fig_no.lower().replace('. ', '')}_case2_speed_p{-penalty}"
    draw.__doc__ = f"{fig_no}: speed per AV, every policy, case 2 at collision penalty {penalty}."
    return draw


fig19_case2_speed_p100 = _speed_case2("case2_p100", -100, "Fig. 19")
fig20_case2_speed_p200 = _speed_case2("case2_p200", -200, "Fig. 20")
fig21_case2_speed_p300 = _speed_case2("case2_p300", -300, "Fig. 21")


_SPEED_CLAIM = ("CEGT keeps AVs 2-4 at about 10-15 m/s; Stackelberg stays below about 10 m/s "
                "and Nash often below 5 m/s")

FIGURES: dict[str, FigureSpec] = {s.name: s for s in (
    FigureSpec("fig05_lane_change", "Fig. 5", fig05_lane_change, ("lane_change",),
               "Quintic-polynomial lane change of AV 3: (a) path in the x-y plane with the "
               "vehicle drawn to scale at five instants, (b) Vx, Vy, ax and steering angle.",
               "The lane-changing vehicle moves smoothly to the target lane and arrives with zero "
               "lateral speed and acceleration; Vy peaks near 1 m/s mid-manoeuvre and the "
               "steering angle swings positive then negative around zero."),
    FigureSpec("fig06_case1_run", "Fig. 6", fig06_case1_run, ("case1",),
               "One CEGT run of case 1: (a) the AVs on the road every 2 s, (b) TTC per AV "
               "(clipped to [0, 60] s), (c) speed per AV.",
               "No collisions occur (same-time blocks do not overlap), every AV's TTC stays well "
               "above twice the 4 s threshold, and speeds rise or stay high without deceleration."),
    FigureSpec("fig07_case1_causal", "Fig. 7", fig07_case1_causal, ("case1",),
               "Causal influence C_i(t) of each AV in one CEGT run of case 1.",
               "Causal influences fluctuate early and settle to positive levels: AV 1 after about "
               "1 s, AVs 2-3 after about 2 s, AV 4 after about 3 s."),
    FigureSpec("fig08_case1_reward_cegt_egt", "Fig. 8", fig08_case1_reward_cegt_egt, ("case1",),
               "Cumulative total reward of CEGT and EGT over time, case 1 (mean ± 1 s.d. across "
               "runs).",
               "CEGT reaches a much higher cumulative reward than EGT at t = 10 s (about 93,359 vs "
               "57,848), rises faster and has a narrower band."),
    FigureSpec("fig09_case1_collisions", "Fig. 9", fig09_case1_collisions, ("case1",),
               "Collisions per run for every policy over all runs of case 1: distribution, every "
               "run and the mean.",
               "CEGT has the fewest collisions on average (about 1.5) vs EGT 2.8, Nash 4.5 and "
               "Stackelberg 3.6, with Nash and Stackelberg showing outliers up to 16-18."),
    FigureSpec("fig10_case1_ttc_all", "Fig. 10", fig10_case1_ttc_all, ("case1",),
               "Mean signed TTC over all AVs with a leader, per policy, case 1 (values clipped to "
               "±100 s before averaging).",
               "CEGT keeps the average TTC above the 4 s threshold, while Nash and Stackelberg "
               "drop below it and go strongly negative, notably around t = 2 s."),
    FigureSpec("fig11_case1_ttc_av1_av2", "Fig. 11", fig11_case1_ttc_av1_av2, ("case1",),
               "Mean signed TTC of AV 2 to AV 1, per policy, case 1 (clipped to ±100 s).",
               "CEGT stays close to or above the threshold between AV 1 and AV 2; Nash drops as "
               "low as -80 s around t = 2 s."),
    FigureSpec("fig12_case1_ttc_av3_av4", "Fig. 12", fig12_case1_ttc_av3_av4, ("case1",),
               "Mean signed TTC of AV 4 to AV 3, per policy, case 1 (clipped to ±100 s).",
               "CEGT stays above the threshold for most of the run and avoids long negative "
               "stretches; Nash and Stackelberg fall below it for extended periods."),
    FigureSpec("fig13_case1_reward", "Fig. 13", fig13_case1_reward, ("case1",),
               "Cumulative total reward of every policy over time, case 1 (mean ± 1 s.d.).",
               "CEGT attains the highest cumulative reward (about 162,388 at t = 10 s) vs Nash "
               "about 49,545 and Stackelberg about -176,039, with the narrowest band."),
    FigureSpec("fig14_case1_speed", "Fig. 14", fig14_case1_speed, ("case1",),
               "Speed per AV of every policy over time, case 1 (mean ± 1 s.d.).",
               _SPEED_CLAIM + "; CEGT's AV 1 is faster than the others after 2 s."),
    FigureSpec("fig15_case2_run", "Fig. 15", fig15_case2_run, ("case2_p100",),
               "One CEGT run of case 2 (AV 3 changes lanes): (a) the AVs on the road every 2 s, "
               "(b) TTC per AV (clipped to [0, 60] s), (c) speed per AV.",
               "No collisions during stable driving or the lane change; AV 4's TTC fluctuates "
               "while its leader changes lanes but stays above twice the threshold; all speeds "
               "increase."),
    FigureSpec("fig16_case2_causal", "Fig. 16", fig16_case2_causal, ("case2_p100",),
               "Causal influence C_i(t) of each AV in one CEGT run of case 2.",
               "After an adaptation phase every AV settles at a positive causal influence, AV 4 "
               "highest and AV 2 moderate; AV 1 turns positive near t = 2 s."),
    FigureSpec("fig17_case2_collisions", "Fig. 17", fig17_case2_collisions, ("case2_p100",),
               "Collisions per run for every policy over all runs of case 2: distribution, every "
               "run and the mean.",
               "CEGT has the fewest collisions on average (about 0.4) vs EGT 2.5, Nash 3 and "
               "Stackelberg 0.7."),
    FigureSpec("fig18_case2_reward", "Fig. 18", fig18_case2_reward, ("case2_p100",),
               "Cumulative reward per AV of every policy over time, case 2 (mean ± 1 s.d.).",
               "CEGT's AV 1 reaches about 0.7e5 at t = 10 s, sacrificing its own reward; for AVs "
               "2-4 CEGT matches or beats the others with a narrower band."),
    FigureSpec("fig19_case2_speed_p100", "Fig. 19", fig19_case2_speed_p100, ("case2_p100",),
               "Speed per AV of every policy, case 2, collision penalty -100 (mean ± 1 s.d.).",
               _SPEED_CLAIM + "; CEGT's AV 1 is slower than under Nash and Stackelberg."),
    FigureSpec("fig20_case2_speed_p200", "Fig. 20", fig20_case2_speed_p200, ("case2_p200",),
               "Speed per AV of every policy, case 2, collision penalty -200 (mean ± 1 s.d.).",
               _SPEED_CLAIM + "; CEGT's AV 1 is slower than under Nash and Stackelberg."),
    FigureSpec("fig21_case2_speed_p300", "Fig. 21", fig21_case2_speed_p300, ("case2_p300",),
               "Speed per AV of every policy, case 2, collision penalty -300 (mean ± 1 s.d.).",
               "CEGT keeps AV 1 at 8-12 m/s and AVs 2-4 at 10-15 m/s; Nash falls to near zero "
               "and Stackelberg is intermediate with wider bands."),
)}


# ---------------------------------------------------------------- saving


def figure_files(fig: Figure, dpi: int = style.DPI) -> tuple[bytes, bytes]:
    """The PNG (at `dpi`) and the PDF of `fig`, as the bytes `save_figure` writes."""
    png, pdf = io.BytesIO(), io.BytesIO()
    fig.savefig(png, format="png", dpi=dpi, metadata={"Software": None})
    # The layout is in figure-relative units, so the PNG's layout fits the PDF too: freezing it
    # saves a second constrained-layout pass (a third of the time of a figure).
    engine = fig.get_layout_engine()
    fig.set_layout_engine("none")
    fig.savefig(pdf, format="pdf", metadata={"Creator": None, "Producer": None,
                                             "CreationDate": None})
    fig.set_layout_engine(engine if engine is not None else "none")
    return png.getvalue(), pdf.getvalue()


def write_figure(files: tuple[bytes, bytes], folder: str | Path, name: str) -> list[Path]:
    """Write `folder/name.png` and `folder/name.pdf` from `figure_files`; returns both paths.

    Each file goes through a temporary name and a rename, so a killed run never leaves a
    truncated figure under its final name.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = [inside(folder, f"{name}.png"), inside(folder, f"{name}.pdf")]
    for path, content in zip(paths, files, strict=True):
        atomic_write(path, lambda p, content=content: p.write_bytes(content))
    return paths


def save_figure(fig: Figure, folder: str | Path, name: str, dpi: int = style.DPI) -> list[Path]:
    """Write `folder/name.png` (at `dpi`) and `folder/name.pdf`; returns both paths."""
    inside(Path(folder), f"{name}.png")  # a bad name fails before anything is drawn
    return write_figure(figure_files(fig, dpi), folder, name)


# What a drawing process has read: data folder -> (its manifest's SHA-256, its Results). A process
# draws several figures of the same experiments; each folder is read once, and again only if its
# manifest (the SHA-256 of each of its files) changed.
_READ: dict[str, tuple[str, Results]] = {}


def draw_files(name: str, folders: dict[str, str], curve_runs: int = 10) -> tuple[bytes, bytes]:
    """Figure `name` drawn from the results folders of its data keys (`folders`: key -> path),
    as (PNG, PDF) bytes: the task of a drawing process, whose parent writes the files."""
    data = {}
    for key, folder in folders.items():
        digest = sha256(Path(folder) / "manifest.json")
        if _READ.get(folder, ("",))[0] != digest:
            _READ[folder] = (digest, load_results(Path(folder)))
        data[key] = _READ[folder][1]
    return figure_files(FIGURES[name].render(data, curve_runs))


def render_all(data: dict[str, Results], folder: str | Path, curve_runs: int = 10,
               progress: Callable[[str, float], None] | None = None,
               names: list[str] | tuple[str, ...] | None = None) -> list[Path]:
    """Draw and save every figure of `FIGURES` (or only `names`); returns the files written.

    `progress`, if given, is called after each figure with its name and the seconds it took.
    Missing data keys are reported before anything is drawn.
    """
    selected = list(FIGURES) if names is None else list(names)
    unknown = [n for n in selected if n not in FIGURES]
    if unknown:
        raise KeyError(f"unknown figure(s) {', '.join(unknown)}; known: {', '.join(FIGURES)}")
    missing = sorted({k for n in selected for k in FIGURES[n].data if k not in data})
    if missing:
        raise KeyError(f"data lacks {', '.join(map(repr, missing))} needed by the requested "
                       f"figures; given keys: {', '.join(map(repr, data)) or 'none'}")
    written: list[Path] = []
    for name in selected:
        start = time.perf_counter()
        fig = FIGURES[name].render(data, curve_runs)
        written += save_figure(fig, folder, name)
        if progress is not None:
            progress(name, time.perf_counter() - start)
    return written


def figure_table() -> pd.DataFrame:
    """Name, paper figure, data keys, caption and claim of every figure (for reports)."""
    return pd.DataFrame([{"name": s.name, "paper": s.paper, "data": ", ".join(s.data),
                          "caption": s.caption, "claim": s.claim} for s in FIGURES.values()])
