"""Policies against the humans of a recorded scene (`cegt compare-human`, docs/real-traffic.md).

For each scene the full replay gives the humans' own trajectories in the road's coordinates;
each policy is run from the same starts. Everything is measured on the vehicles the policy
drives (the controlled ones), at the steps they are present (the `present` mask), with each
vehicle's own recorded length:
  - gap: bumper gap to the nearest present vehicle ahead in the same lane,
    s_leader - s - (L_leader + L) / 2 (m); time headway: gap / v (s, v > 0.1 m/s);
    TTC: gap / (v - v_leader) where closing (s), else none;
  - speed RMSE and spacing (gap) RMSE per vehicle against its recording, over the steps where
    both it and its recording are present (and, for spacing, both have a leader): the usual
    car-following validation measures;
  - time below 4 s TTC (metrics.ttc_threshold), summed over vehicles (s); collisions: pairs that
    come to overlap (gap < 0), counted once per contact; lane changes of the controlled vehicles.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

HEADWAY_MIN_SPEED = 0.1  # m/s: below it a time headway is not defined


def arrays(trajectories: pd.DataFrame, policy: str, steps: int, n: int) -> dict[str, np.ndarray]:
    """One policy's (steps + 1, vehicles) arrays of x, v, lane and present."""
    d = trajectories[trajectories.policy == policy]
    t = d.step.to_numpy()
    k = d.vehicle.to_numpy() - 1
    out = {}
    for name, fill in (("x", np.nan), ("v", np.nan), ("lane", -1), ("present", False)):
        a = np.full((steps + 1, n), fill, dtype=type(fill) if name != "lane" else np.int64)
        a[t, k] = d[name].to_numpy()
        out[name] = a
    return out


def kinematics(x: np.ndarray, v: np.ndarray, lane: np.ndarray, present: np.ndarray,
               length: np.ndarray) -> dict[str, np.ndarray]:
    """Gap, time headway and TTC of every vehicle at every step, (steps + 1, vehicles); NaN
    where there is no present leader in the lane (or, for TTC, no closing)."""
    steps, n = x.shape
    gap = np.full((steps, n), np.nan)
    v_lead = np.full((steps, n), np.nan)
    key_lane = np.where(present, lane, -1)
    for t in range(steps):
        here = np.flatnonzero(present[t])
        if here.size < 2:
            continue
        order = here[np.lexsort((x[t, here], key_lane[t, here]))]
        same = key_lane[t, order[1:]] == key_lane[t, order[:-1]]
        me, ahead = order[:-1][same], order[1:][same]
        gap[t, me] = x[t, ahead] - x[t, me] - 0.5 * (length[ahead] + length[me])
        v_lead[t, me] = v[t, ahead]
    closing = v - v_lead
    with np.errstate(divide="ignore", invalid="ignore"):
        ttc = np.where((closing > 0) & (gap > 0), gap / closing, np.nan)
        headway = np.where(v > HEADWAY_MIN_SPEED, gap / v, np.nan)
    return {"gap": gap, "headway": headway, "ttc": ttc}


def _collisions(gap: np.ndarray, mask: np.ndarray) -> int:
    """Contacts (gap < 0) that begin, counted on the follower."""
    touching = (gap < 0) & mask
    starts = touching[1:] & ~touching[:-1]
    return int(starts.sum() + touching[0].sum())


def _lane_changes(lane: np.ndarray, present: np.ndarray) -> int:
    both = present[1:] & present[:-1]
    return int(((lane[1:] != lane[:-1]) & both).sum())


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    ok = np.isfinite(a) & np.isfinite(b)
    return float(np.sqrt(np.mean((a[ok] - b[ok]) ** 2))) if ok.any() else np.nan


def measures(run: dict[str, np.ndarray], human: dict[str, np.ndarray], length: np.ndarray,
             vehicles: np.ndarray, dt: float, ttc_threshold: float,
             recorded: np.ndarray) -> tuple[dict, pd.DataFrame, dict[str, np.ndarray]]:
    """(one row of the comparison table, the per-vehicle table, the pooled samples) of a run
    against the humans (`human`: the full replay), over `vehicles` (bool (vehicles,), the
    controlled ones); `recorded`: vehicles with a human recording (the ego has none)."""
    kin = kinematics(run["x"], run["v"], run["lane"], run["present"], length)
    hk = kinematics(human["x"], human["v"], human["lane"], human["present"], length)
    mask = run["present"] & vehicles[None, :]
    per = []
    for k in np.flatnonzero(vehicles):
        both = run["present"][:, k] & human["present"][:, k] & recorded[k]
        per.append({
            "vehicle": k + 1,
            "steps": int(run["present"][:, k].sum()),
            "speed_rmse": _rmse(np.where(both, run["v"][:, k], np.nan),
                                np.where(both, human["v"][:, k], np.nan)),
            "spacing_rmse": _rmse(np.where(both, kin["gap"][:, k], np.nan),
                                  np.where(both, hk["gap"][:, k], np.nan)),
            "mean_speed": float(np.nanmean(np.where(run["present"][:, k], run["v"][:, k],
                                                    np.nan))) if run["present"][:, k].any()
            else np.nan,
        })
    table = pd.DataFrame(per)
    samples = {"speed": run["v"][mask], "gap": kin["gap"][mask], "headway": kin["headway"][mask],
               "ttc": kin["ttc"][mask]}
    below = np.nan_to_num(kin["ttc"], nan=np.inf) < ttc_threshold
    row = {
        "vehicles": int(vehicles.sum()),
        "vehicle_seconds": float(mask.sum() * dt),
        "speed_rmse": float(np.nanmean(table.speed_rmse)) if len(table) and
        table.speed_rmse.notna().any() else np.nan,
        "spacing_rmse": float(np.nanmean(table.spacing_rmse)) if len(table) and
        table.spacing_rmse.notna().any() else np.nan,
        "mean_speed": float(np.nanmean(samples["speed"])) if mask.any() else np.nan,
        "median_gap": _median(samples["gap"]),
        "median_headway": _median(samples["headway"]),
        "median_ttc": _median(samples["ttc"]),
        "time_ttc_below_4s": float((below & mask).sum() * dt),
        "collisions": _collisions(kin["gap"], mask),
        "lane_changes": _lane_changes(np.where(mask, run["lane"], -1), mask),
    }
    return row, table, samples


def _median(values: np.ndarray) -> float:
    values = values[np.isfinite(values)]
    return float(np.median(values)) if values.size else np.nan


COLUMNS = ("scene", "policy", "vehicles", "vehicle_seconds", "speed_rmse", "spacing_rmse",
           "mean_speed", "median_gap", "median_headway", "median_ttc", "time_ttc_below_4s",
           "collisions", "lane_changes")
UNITS = {"vehicle_seconds": "s", "speed_rmse": "m/s", "spacing_rmse": "m", "mean_speed": "m/s",
         "median_gap": "m", "median_headway": "s", "median_ttc": "s",
         "time_ttc_below_4s": "s"}


def total_rows(rows: pd.DataFrame, per_vehicle: pd.DataFrame,
               samples: dict[str, dict[str, list[np.ndarray]]]) -> pd.DataFrame:
    """One `total` row per policy over several scenes: RMSE as the mean over every vehicle of
    every scene, medians of the pooled samples, sums of times and counts."""
    out = []
    for policy, group in rows.groupby("policy", sort=False):
        pv = per_vehicle[per_vehicle.policy == policy]
        pooled = {k: np.concatenate(v) if v else np.zeros(0)
                  for k, v in samples[policy].items()}
        speed = pooled["speed"]
        out.append({
            "scene": "total", "policy": policy, "vehicles": int(group.vehicles.sum()),
            "vehicle_seconds": float(group.vehicle_seconds.sum()),
            "speed_rmse": float(pv.speed_rmse.mean()) if pv.speed_rmse.notna().any() else np.nan,
            "spacing_rmse": float(pv.spacing_rmse.mean()) if pv.spacing_rmse.notna().any()
            else np.nan,
            "mean_speed": float(np.nanmean(speed)) if speed.size else np.nan,
            "median_gap": _median(pooled["gap"]), "median_headway": _median(pooled["headway"]),
            "median_ttc": _median(pooled["ttc"]),
            "time_ttc_below_4s": float(group.time_ttc_below_4s.sum()),
            "collisions": int(group.collisions.sum()),
            "lane_changes": int(group.lane_changes.sum())})
    return pd.DataFrame(out, columns=list(COLUMNS))


def markdown(table: pd.DataFrame) -> str:
    """The comparison table as Markdown (units in the header)."""
    cols = list(table.columns)
    head = [f"{c} ({UNITS[c]})" if c in UNITS else c for c in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(cols)]
    for _, r in table.iterrows():
        cells = []
        for c in cols:
            value = r[c]
            if isinstance(value, (float, np.floating)):
                cells.append("—" if np.isnan(value) else f"{value:.3g}")
            else:
                cells.append(str(value))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
