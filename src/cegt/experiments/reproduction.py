"""The reproduction table: one row per quantitative claim of the paper, judged by a stated rule.

Rules (also printed under the table):
- value claims: reproduced when our 95 % bootstrap interval of the mean over runs overlaps the
  paper's value +- tolerance (25 % of the value, at least 0.25);
- range claims: reproduced when our mean lies inside the paper's range;
- ranking claims: reproduced when the paired one-sided Wilcoxon signed-rank test over the common
  initial states (same run index) gives p < 0.05 in the paper's direction;
- absolute cumulative rewards depend on constants the paper does not publish: not comparable (ours
  is printed beside the paper's for scale).
Every random step (bootstrap) is seeded from the claim's id, so rebuilding the table from the same
data gives the same file byte for byte.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pandas as pd

from ..results import Results

ALPHA = 0.05
BOOTSTRAP = 2000
RULES = {
    "value": "our 95% bootstrap CI overlaps paper +- max(25%, 0.25)",
    "range": "our mean lies in the paper's range",
    "ranking": f"paired one-sided Wilcoxon signed-rank over common runs, p < {ALPHA}",
    "scale": "absolute rewards depend on unpublished constants: not comparable",
}
COLUMNS = ["claim", "experiment", "figure", "kind", "paper", "ours", "ci_low", "ci_high", "p_value",
           "n", "verdict", "rule"]


@dataclass(frozen=True)
class Claim:
    id: str
    text: str
    figure: str
    experiment: str
    kind: str  # value | range | ranking | scale
    paper: float | tuple[float, float] | str
    measure: Callable[[Results, int], dict]  # -> {"samples": array} or {"a": .., "b": ..}
    direction: str = ""  # ranking: "less" (a < b) or "greater"


# ---------------------------------------------------------------- measures over runs


def _runs(res: Results, policy: str, column: str, curve_runs: int | None = None) -> pd.Series:
    table = res.runs[res.runs.policy == policy].set_index("run")[column]
    return table if curve_runs is None else table[table.index < curve_runs]


def _av_speed(res: Results, policy: str, avs=(2, 3, 4), curve_runs: int | None = None):
    v = res.vehicles[(res.vehicles.policy == policy) & res.vehicles.vehicle.isin(avs)]
    series = v.groupby("run").mean_speed.mean()
    return series if curve_runs is None else series[series.index < curve_runs]


def collisions(policy):
    return lambda res, curve: {"samples": _runs(res, policy, "collisions").to_numpy(float)}


def total_reward(policy):
    return lambda res, curve: {"samples": _runs(res, policy, "total_reward", curve).to_numpy()}


def speed_range(policy, avs=(2, 3, 4)):
    return lambda res, curve: {"samples": _av_speed(res, policy, avs, curve).to_numpy()}


def paired(metric: str, a: str, b: str):
    """Paired samples of a per-run metric for policies a and b on the same runs."""
    def measure(res: Results, curve: int) -> dict:
        if metric == "av_speed":
            sa, sb = _av_speed(res, a), _av_speed(res, b)
        else:
            sa, sb = _runs(res, a, metric), _runs(res, b, metric)
        common = sa.index.intersection(sb.index)
        return {"a": sa[common].to_numpy(float), "b": sb[common].to_numpy(float)}
    return measure


def causal_bound(res: Results, curve: int) -> dict:
    t = res.trajectories
    c = t[(t.policy == "cegt") & (t.run < curve) & (t.step > 0)].causal_influence.abs()
    return {"samples": np.array([np.percentile(c, 99)]) if len(c) else np.array([])}


def settling_time(res: Results, curve: int, tolerance: float = 0.02) -> dict:
    """Earliest t after which C_i(t) stays within `tolerance` of its final value, per run and AV."""
    t = res.trajectories
    c = t[(t.policy == "cegt") & (t.run < curve)]
    if c.empty:
        return {"samples": np.array([])}
    wide = c.pivot_table(index=["run", "vehicle"], columns="t", values="causal_influence")
    values = wide.to_numpy()
    off = np.abs(values - values[:, -1:]) > tolerance
    # Index of the last step that is still off; the settling time is the next one's t.
    last_off = np.where(off.any(axis=1), off.shape[1] - 1 - np.argmax(off[:, ::-1], axis=1), -1)
    times = wide.columns.to_numpy(float)
    settle = times[np.minimum(last_off + 1, len(times) - 1)]
    return {"samples": settle}


# ---------------------------------------------------------------- the claims


def claims() -> list[Claim]:
    out: list[Claim] = []
    paper_collisions = {"case1": {"cegt": 1.5, "egt": 2.8, "nash": 4.5, "stackelberg": 3.6},
                        "case2_p100": {"cegt": 0.4, "egt": 2.5, "nash": 3.0, "stackelberg": 0.7}}
    figure = {"case1": "Fig. 9", "case2_p100": "Fig. 17"}
    for exp, values in paper_collisions.items():
        case = "Case 1" if exp == "case1" else "Case 2"
        for policy, value in values.items():
            out.append(Claim(f"{exp}-collisions-{policy}", f"{case}: mean collisions of "
                             f"{policy.upper() if policy in ('cegt', 'egt') else policy.title()}",
                             figure[exp], exp, "value", value, collisions(policy)))
        for other in ("egt", "nash", "stackelberg"):
            out.append(Claim(f"{exp}-fewest-collisions-vs-{other}",
                             f"{case}: CEGT has fewer collisions than {other}", figure[exp], exp,
                             "ranking", "CEGT < " + other, paired("collisions", "cegt", other),
                             "less"))
    for policy, value, fig in (("cegt", 93359.0, "Fig. 8"), ("egt", 57848.0, "Fig. 8"),
                               ("cegt", 162388.0, "Fig. 13"), ("nash", 49545.0, "Fig. 13"),
                               ("stackelberg", -176039.0, "Fig. 13")):
        out.append(Claim(f"case1-reward-{policy}-{fig[-2:].strip()}",
                         f"Case 1: cumulative total reward of {policy} at t = 10 s", fig, "case1",
                         "scale", value, total_reward(policy)))
    for other, fig in (("egt", "Fig. 8"), ("nash", "Fig. 13"), ("stackelberg", "Fig. 13")):
        out.append(Claim(f"case1-reward-cegt-above-{other}",
                         f"Case 1: CEGT's cumulative reward exceeds {other}'s", fig, "case1",
                         "ranking", "CEGT > " + other, paired("total_reward", "cegt", other),
                         "greater"))
    for exp, fig in (("case1", "Fig. 14"), ("case2_p100", "Fig. 19"), ("case2_p200", "Fig. 20"),
                     ("case2_p300", "Fig. 21")):
        case = "Case 1" if exp == "case1" else f"Case 2 (penalty -{exp[-3:]})"
        for policy, rng in (("cegt", (10.0, 15.0)), ("stackelberg", (5.0, 10.0)),
                            ("nash", (0.0, 5.0))):
            out.append(Claim(f"{exp}-speed-{policy}", f"{case}: mean speed of AV 2-4 under "
                             f"{policy} in {rng[0]:g}-{rng[1]:g} m/s", fig, exp, "range", rng,
                             speed_range(policy)))
        for other in ("nash", "stackelberg"):
            out.append(Claim(f"{exp}-speed-cegt-above-{other}",
                             f"{case}: AV 2-4 drive faster under CEGT than under {other}", fig, exp,
                             "ranking", "CEGT > " + other, paired("av_speed", "cegt", other),
                             "greater"))
    for other in ("nash", "stackelberg"):
        out.append(Claim(f"case1-ttc-cegt-vs-{other}",
                         f"Case 1: less time below the 4 s TTC threshold under CEGT than {other}",
                         "Fig. 10", "case1", "ranking", "CEGT < " + other,
                         paired("time_ttc_below_4s", "cegt", other), "less"))
        out.append(Claim(f"case2-reward-cegt-above-{other}",
                         f"Case 2: CEGT's cumulative reward exceeds {other}'s", "Fig. 18",
                         "case2_p100", "ranking", "CEGT > " + other,
                         paired("total_reward", "cegt", other), "greater"))
    for exp, fig in (("case1", "Fig. 7"), ("case2_p100", "Fig. 16")):
        out.append(Claim(f"{exp}-causal-bound", "Causal influences stay within +-0.1 (99th "
                         "percentile of |C_i|)", fig, exp, "range", (0.0, 0.1), causal_bound))
        out.append(Claim(f"{exp}-causal-settling", "Causal influences settle after 1-3 s (median "
                         "time to stay within 0.02 of the final value)", fig, exp, "range",
                         (1.0, 3.0), lambda res, curve: {"samples": np.array(
                             [np.median(settling_time(res, curve)["samples"])])}))
    return out


# ---------------------------------------------------------------- judging


def bootstrap_ci(samples: np.ndarray, seed: int, n: int = BOOTSTRAP) -> tuple[float, float]:
    """95 % percentile bootstrap interval of the mean."""
    if samples.size == 0:
        return (np.nan, np.nan)
    if samples.size == 1:
        return (float(samples[0]), float(samples[0]))
    rng = np.random.Generator(np.random.PCG64(seed))
    means = samples[rng.integers(0, samples.size, size=(n, samples.size))].mean(axis=1)
    return (float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5)))


def wilcoxon_p(diff: np.ndarray, direction: str) -> float:
    # Imported here: scipy.stats takes about a second to import, and a rerun of `cegt paper`
    # whose table is up to date never judges a claim.
    from scipy import stats

    if diff.size == 0 or np.all(diff == 0):
        return 1.0
    return float(stats.wilcoxon(diff, alternative=direction, zero_method="wilcox").pvalue)


def judge(claim: Claim, data: dict[str, Results], curve_runs: int) -> dict:
    row = {"claim": claim.text, "experiment": claim.experiment, "figure": claim.figure,
           "kind": claim.kind, "paper": _paper_text(claim), "ours": np.nan, "ci_low": np.nan,
           "ci_high": np.nan, "p_value": np.nan, "n": 0, "rule": RULES[claim.kind]}
    res = data.get(claim.experiment)
    seed = zlib.crc32(claim.id.encode())
    try:
        measured = claim.measure(res, curve_runs) if res is not None else None
    except KeyError:
        measured = None
    if measured is None or all(np.asarray(v).size == 0 for v in measured.values()):
        return {**row, "verdict": "not comparable", "rule": "no data for this claim in this run"}
    if claim.kind == "ranking":
        diff = measured["a"] - measured["b"]
        lo, hi = bootstrap_ci(diff, seed)
        p = wilcoxon_p(diff, claim.direction)
        holds = (diff.mean() < 0) if claim.direction == "less" else (diff.mean() > 0)
        verdict = "reproduced" if holds and p < ALPHA else "not reproduced"
        return {**row, "ours": float(diff.mean()), "ci_low": lo, "ci_high": hi, "p_value": p,
                "n": int(diff.size), "verdict": verdict,
                "rule": RULES["ranking"] + " (ours: mean paired difference CEGT - other)"}
    samples = measured["samples"]
    mean = float(samples.mean())
    lo, hi = bootstrap_ci(samples, seed)
    if claim.kind == "value":
        tol = max(0.25 * abs(claim.paper), 0.25)
        ok = hi >= claim.paper - tol and lo <= claim.paper + tol
        verdict = "reproduced" if ok else "not reproduced"
    elif claim.kind == "range":
        verdict = "reproduced" if claim.paper[0] <= mean <= claim.paper[1] else "not reproduced"
    else:
        verdict = "not comparable"
    return {**row, "ours": mean, "ci_low": lo, "ci_high": hi, "n": int(samples.size),
            "verdict": verdict}


def _paper_text(claim: Claim) -> str:
    if isinstance(claim.paper, tuple):
        return f"{claim.paper[0]:g}-{claim.paper[1]:g}"
    if isinstance(claim.paper, float):
        return f"{claim.paper:g}"
    return str(claim.paper)


def reproduction_table(data: dict[str, Results], curve_runs: int = 10) -> pd.DataFrame:
    rows = [judge(c, data, curve_runs) for c in claims()]
    return pd.DataFrame(rows, columns=COLUMNS)


def to_csv(table: pd.DataFrame) -> str:
    return table.to_csv(index=False, float_format="%.6g", lineterminator="\n")


def to_markdown(table: pd.DataFrame) -> str:
    """A GitHub-flavoured markdown table, the rules below it."""
    cols = ["claim", "figure", "paper", "ours", "ci_low", "ci_high", "p_value", "verdict"]
    def fmt(v):
        if isinstance(v, float):
            return "" if np.isnan(v) else f"{v:.4g}"
        return str(v)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in table.iterrows():
        lines.append("| " + " | ".join(fmt(r[c]) for c in cols) + " |")
    counts = table.verdict.value_counts()
    lines += ["", "Verdicts: " + ", ".join(f"{k} {counts.get(k, 0)}" for k in
                                           ("reproduced", "not reproduced", "not comparable")), "",
              "Rules:"] + [f"- {k}: {v}" for k, v in RULES.items()]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- the headline numbers

HEADLINE_CASES = {"case1": "Case 1", "case2_p100": "Case 2"}
HEADLINE_POLICIES = ("cegt", "egt", "nash", "stackelberg")
HEADLINE_COLUMNS = ["case", "policy", "quantity", "figure", "paper", "ours", "ci_low", "ci_high",
                    "verdict", "ranking", "cegt_better"]


def headline(table: pd.DataFrame) -> pd.DataFrame:
    """The paper's headline numbers beside ours, read from a reproduction table: for each case and
    each of CEGT, EGT, Nash and Stackelberg, the mean collisions per run (Figs. 9, 17) and the
    cumulative total reward at t = 10 s (Figs. 8, 13; the paper gives Case 2's only as a ranking),
    with the claim's verdict, and in `cegt_better` the verdict of the ranking claim that CEGT does
    better than that policy on the same runs, whose statement is `ranking` (both empty where the
    paper makes none).

    Rows of `table` are matched to `claims()` by position; a table of other claims (another
    version) raises ValueError."""
    known = claims()
    rows = table[["claim", "experiment"]].astype(str).to_numpy().tolist()
    if rows != [[c.text, c.experiment] for c in known]:
        raise ValueError("the reproduction table has other claims than this version's")
    by_id = {c.id: (c, table.iloc[i]) for i, c in enumerate(known)}

    def ranked(claim_id: str) -> dict:
        if claim_id not in by_id:
            return {"ranking": "", "cegt_better": ""}
        claim, row = by_id[claim_id]
        return {"ranking": _paper_text(claim), "cegt_better": str(row.verdict)}

    out = []
    for exp, case in HEADLINE_CASES.items():
        for policy in HEADLINE_POLICIES:
            found = by_id.get(f"{exp}-collisions-{policy}")
            if found is not None:
                claim, row = found
                out.append({"case": case, "policy": policy, "quantity": "collisions",
                            "figure": claim.figure, "paper": _paper_text(claim), "ours": row.ours,
                            "ci_low": row.ci_low, "ci_high": row.ci_high,
                            "verdict": str(row.verdict),
                            **ranked(f"{exp}-fewest-collisions-vs-{policy}")})
            prefix = exp.split("_")[0]  # reward claims are named case1-..., case2-...
            rewards = [by_id[i] for i in (f"{prefix}-reward-{policy}-8",
                                          f"{prefix}-reward-{policy}-13") if i in by_id]
            ranking = f"{prefix}-reward-cegt-above-{policy}"
            if rewards or ranking in by_id:
                _, row = rewards[0] if rewards else (None, None)
                out.append({
                    "case": case, "policy": policy, "quantity": "reward",
                    "figure": ", ".join(c.figure for c, _ in rewards) or by_id[ranking][0].figure,
                    "paper": "; ".join(f"{c.paper:,.0f} ({c.figure})" for c, _ in rewards),
                    "ours": np.nan if row is None else row.ours,
                    "ci_low": np.nan if row is None else row.ci_low,
                    "ci_high": np.nan if row is None else row.ci_high,
                    "verdict": "" if row is None else str(row.verdict),
                    **ranked(ranking)})
    return pd.DataFrame(out, columns=HEADLINE_COLUMNS)


def verdict_counts(table: pd.DataFrame) -> dict[str, int]:
    """How many claims of a reproduction table are reproduced, not reproduced, not comparable."""
    return {k: int((table.verdict == k).sum())
            for k in ("reproduced", "not reproduced", "not comparable")}


def comparison_table(tables: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Reproduction tables of the same claims at different constants, side by side: claim, figure
    and paper once, then `ours (LABEL)` and `verdict (LABEL)` for each table in order."""
    first = next(iter(tables.values()))
    out = first[["claim", "experiment", "figure", "paper"]].reset_index(drop=True).copy()
    for label, table in tables.items():
        table = table.reset_index(drop=True)
        same = (len(table) == len(out)
                and (table[["claim", "experiment", "figure"]].astype(str).to_numpy()
                     == out[["claim", "experiment", "figure"]].astype(str).to_numpy()).all())
        if not same:
            raise ValueError(f"the reproduction table of {label} has other claims; rebuild both "
                             "with the same cegt version")
        out[f"ours ({label})"] = table["ours"].astype(float)
        out[f"verdict ({label})"] = table["verdict"].astype(str)
    return out
