"""`render_mode="rgb_array"`: the road seen from above around the ego, as viz/animate.py draws it.

A private Agg canvas (no global matplotlib state) of screen_width x screen_height pixels showing
screen_width / scaling metres of road (highway-env's keys), the ego in green, traffic in blue,
vehicles in collision edged red.
"""

from __future__ import annotations

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Polygon

from ..viz import style
from .options import Options
from .world import World

EGO_COLOR, TRAFFIC_COLOR = "#2CA02C", "#1F77B4"
DPI = 100


class Renderer:
    def __init__(self, options: Options):
        self.options = options
        r, config = options.render, options.config
        self.view = r["screen_width"] / r["scaling"]
        self.fig = Figure(figsize=(r["screen_width"] / DPI, r["screen_height"] / DPI), dpi=DPI)
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_axes((0, 0, 1, 1))
        self.ax.set_axis_off()
        lanes, width = config.road.n_lanes, config.road.lane_width
        lo, hi = style.road_edges(lanes, width)
        self.ax.set_facecolor("#6AA84F")
        self.fig.set_facecolor("#6AA84F")
        half_h = 0.5 * self.view * r["screen_height"] / r["screen_width"]
        mid = 0.5 * (lo + hi)
        self.ax.set_ylim(mid - half_h, mid + half_h)
        self.lo, self.hi, self.width, self.lanes = lo, hi, width, lanes
        self.patches: list[Polygon] = []
        self.road = None
        self.marks = []

    def frame(self, world: World, row: int) -> np.ndarray:
        """The (screen_height, screen_width, 3) uint8 image of env `row` now."""
        s, config, ego = world.state, world.config, world.options.ego
        x = s.x[row].copy()
        y, vy = world.lateral()
        centre = x[ego]
        if config.road.periodic:  # draw the ring unrolled around the ego
            period = config.road.length
            x = centre + np.mod(x - centre + 0.5 * period, period) - 0.5 * period
        x0, x1 = centre - 0.4 * self.view, centre + 0.6 * self.view
        ax = self.ax
        if self.road is not None:
            self.road.remove()
            for mark in self.marks:
                mark.remove()
        self.road = ax.fill_between([x0, x1], self.lo, self.hi, color="#555555", linewidth=0,
                                    zorder=0)
        self.marks = [ax.hlines([self.lo, self.hi], x0, x1, colors="white", linewidth=2,
                                zorder=1)]
        if self.lanes > 1:
            self.marks.append(ax.hlines([(k + 0.5) * self.width for k in range(self.lanes - 1)],
                                        x0, x1, colors="white", linewidth=1,
                                        linestyles=(0, (4, 6)), zorder=1))
        heading = np.arctan2(vy[row], np.maximum(s.v[row], 1e-9))
        corners = style.vehicle_outline(x, y[row], heading, config.vehicles.length,
                                        config.vehicles.width)
        while len(self.patches) < len(x):
            patch = Polygon(np.zeros((4, 2)), closed=True, linewidth=1, zorder=3)
            ax.add_patch(patch)
            self.patches.append(patch)
        hit = np.zeros(len(x), bool)
        if s.contact_keys.size:
            n = len(x)
            keys = s.contact_keys[s.contact_keys // (n * n) == row] % (n * n)
            hit[keys // n] = True
            hit[keys % n] = True
        for k, patch in enumerate(self.patches):
            patch.set_xy(corners[k])
            patch.set_facecolor(EGO_COLOR if k == ego else TRAFFIC_COLOR)
            patch.set_edgecolor(style.COLLISION_EDGE if hit[k] else "black")
        ax.set_xlim(x0, x1)
        self.canvas.draw()
        image = np.asarray(self.canvas.buffer_rgba())[..., :3]
        h, w = self.options.render["screen_height"], self.options.render["screen_width"]
        return np.ascontiguousarray(image[:h, :w])
