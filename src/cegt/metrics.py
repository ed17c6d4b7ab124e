"""Measured quantities (docs/model.md D15-D16): time-to-collision (eq. 30), per-run and per-vehicle summaries.

Pure functions of recorded arrays; the simulator calls them, figures and tables read their output.
TTC is one function of single values (`_ttc_py`, `_ttc_signed_py`): compiled for the compiled
step (`ttc_at`), a ufunc over arrays for the numpy step (`ttc`).
"""

from __future__ import annotations

import numpy as np

from . import kernels
from .jit import elementwise, jit

ROW_COUNTS = ("collision_events", "colliding_pairs")  # the integer per-step fields


def _ttc_py(gap, v_follower, v_leader):
    """TTC = gap / (v_f - v_l) when the follower is faster, inf otherwise (eq. 30); 0 in contact
    (a finite gap <= 0), inf without a leader (gap NaN)."""
    if np.isnan(gap):
        return np.inf
    if np.isfinite(gap) and gap <= 0:
        return 0.0
    closing = v_follower - v_leader
    return gap / closing if closing > 0 else np.inf


def _ttc_signed_py(gap, v_follower, v_leader):
    """gap / (v_f - v_l), negative while the gap opens; inf at equal speeds, NaN without a leader
    (gap inf), 0 in contact.

    A closing speed so small that the quotient overflows (subnormal speeds) is a zero closing
    speed: +inf, as at equal speeds, whichever way the gap moves."""
    closing = v_follower - v_leader
    value = gap / closing if closing != 0 else np.inf
    value = np.inf if np.isinf(value) else value
    if np.isfinite(gap) and gap <= 0:
        value = 0.0
    return value if (np.isfinite(gap) or gap <= 0) else np.nan


ttc_at = jit(_ttc_py, _nrt=False, inline="always")
ttc_signed_at = jit(_ttc_signed_py, _nrt=False, inline="always")
ttc = elementwise(_ttc_py, ["float64(float64, float64, float64)"])
ttc_signed = elementwise(_ttc_signed_py, ["float64(float64, float64, float64)"])


def counted(collision_count: str, events: np.ndarray, contact: np.ndarray) -> np.ndarray:
    """What the `collisions` columns add up (`metrics.collision_count`): the entries into contact
    (`events`, the default), or the steps in contact of each pair (`contact`), as eq.
    31's Collision_ij(t) = 1 at every step of contact and eq. 15's sum over steps count them."""
    return contact if collision_count == "contact_steps" else events


class Totals:
    """What the per-run and per-vehicle summaries need, accumulated step by step (steps 1..T).

    The summaries are made from these running totals rather than from stored trajectories, so
    they are exact whatever is recorded (every step, every K-th, or nothing).
    """

    def __init__(self, shape: tuple[int, int], ttc_threshold: float,
                 collision_count: str = "events"):
        b, n = shape
        self.compiled = kernels.enabled()
        self.threshold = ttc_threshold
        self.collision_count = collision_count
        self.causal_sum = np.zeros((b, n))  # sum over steps of A_causal, per vehicle
        self.steps = 0
        self.v_sum = np.zeros((b, n))
        self.min_ttc = np.full((b, n), np.inf)
        self.min_gap = np.full((b, n), np.inf)
        self.below = np.zeros((b, n), dtype=np.int64)  # steps with TTC below the threshold
        self.any_below = np.zeros(b, dtype=np.int64)  # steps with any vehicle of the run below
        self.imitation = np.zeros(b, dtype=np.int64)
        self.evolutionary = np.zeros(b, dtype=np.int64)
        self.events_run = np.zeros(b, dtype=np.int64)
        self.events_vehicle = np.zeros((b, n), dtype=np.int64)
        self.contact = np.zeros(b, dtype=np.int64)
        self.cum_reward = np.zeros((b, n))
        self.lane_changes = np.zeros((b, n), dtype=np.int64)

    def add(self, v, ttc, gap, kind, events, cum_reward, lane_changes,
            rows: dict[str, np.ndarray]) -> None:
        """One step: its speeds, TTC, gaps (NaN without a leader), decision kinds, new collision
        events per vehicle, cumulative rewards, lane changes, and its per-run rows (a block of
        one step, as close_steps takes)."""
        if self.compiled:
            kernels.accumulate(v, ttc, gap, kind, events, self.threshold, self.v_sum,
                               self.min_ttc, self.min_gap, self.below, self.any_below,
                               self.imitation, self.evolutionary, self.events_vehicle)
        else:
            self.v_sum += v
            np.minimum(self.min_ttc, ttc, out=self.min_ttc)
            np.minimum(self.min_gap, np.where(np.isnan(gap), np.inf, gap), out=self.min_gap)
            below = ttc < self.threshold
            self.below += below
            self.any_below += below.any(axis=1)
            self.imitation += (kind == 1).sum(axis=1)
            self.evolutionary += ((kind == 1) | (kind == 2)).sum(axis=1)
            self.events_vehicle += events
        self.close_steps(rows, cum_reward, lane_changes)

    def close_steps(self, rows: dict[str, np.ndarray], cum_reward, lane_changes) -> None:
        """The per-run part of steps whose per-vehicle part is already added (by `add`, or by the
        compiled step): their collision events and colliding pairs (`rows`, arrays shaped (steps,
        runs)), and the cumulative rewards and lane changes after the last of them."""
        self.events_run += counted(self.collision_count, rows["collision_events"],
                                   rows["colliding_pairs"]).sum(axis=0)
        self.contact += rows["colliding_pairs"].sum(axis=0)
        self.steps += len(rows["collision_events"])
        self.cum_reward = np.array(cum_reward)  # the caller may reuse its buffers
        self.lane_changes = np.array(lane_changes)

    def add_causal(self, a_causal: np.ndarray) -> None:
        """One step's A_causal (runs, vehicles), for the reward without it (`run_summary`)."""
        self.causal_sum += a_causal

    def run_summary(self, dt: float) -> dict[str, np.ndarray]:
        """Per-run metrics over steps 1..T, arrays shaped (runs,)."""
        n = self.v_sum.shape[1]
        with np.errstate(invalid="ignore"):
            share = np.where(self.evolutionary > 0,
                             self.imitation / np.maximum(self.evolutionary, 1), np.nan)
        min_gap = self.min_gap.min(axis=1)
        return {
            "collisions": self.events_run.copy(),
            "contact_steps": self.contact.copy(),
            "min_gap": np.where(np.isinf(min_gap), np.nan, min_gap),
            "min_ttc": self.min_ttc.min(axis=1),
            "time_ttc_below_4s": self.any_below * dt,
            "pair_time_ttc_below_4s": self.below.sum(axis=1) * dt,
            "mean_speed": self.v_sum.sum(axis=1) / (max(self.steps, 1) * n),
            "total_reward": self.cum_reward.sum(axis=1),
            # CEGT's realised reward includes A_causal (eq. 10) and EGT's has none, so a reward
            # comparison moves by the sum of A_causal whatever the behaviour: both accountings.
            "total_reward_no_causal": (self.cum_reward - self.causal_sum).sum(axis=1),
            "lane_changes": self.lane_changes.sum(axis=1).astype(np.int64),
            "imitation_share": share,
        }

    def vehicle_summary(self, dt: float) -> dict[str, np.ndarray]:
        """Per-vehicle metrics over steps 1..T, arrays shaped (runs, vehicles)."""
        return {
            "mean_speed": self.v_sum / max(self.steps, 1),
            "total_reward": np.array(self.cum_reward),
            "total_reward_no_causal": self.cum_reward - self.causal_sum,
            "collisions": self.events_vehicle.copy(),
            "min_ttc": self.min_ttc.copy(),
            "time_ttc_below_4s": self.below * dt,
            "lane_changes": np.array(self.lane_changes, dtype=np.int64),
        }
