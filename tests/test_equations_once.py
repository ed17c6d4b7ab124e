"""Each equation of docs/model.md is written once in src/ (issue 14, "One engine").

Three checks: every function docs/model.md's equation table names exists; the formulas that used
to be written again in the compiled step, the kernels and the policies are not there any more
(their code, strings and comments left out, is searched for them); and each equation's array form
(the numpy step) and one-value form (the compiled callers) give the same bits, and the values the
equation says, on its edge cases (no leader, v_avg = 0, a negative gap, contact).
"""

from __future__ import annotations

import importlib
import io
import re
import tokenize
from pathlib import Path

import numpy as np
import pytest

from cegt import causal, dynamics, lanechange, metrics, rewards
from cegt.policies import cegt as cegt_policy

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "cegt"


def _table_rows() -> list[tuple[str, str]]:
    """(paper label, code column) of the rows of docs/model.md's equation table."""
    text = (ROOT / "docs" / "model.md").read_text()
    table = text.split("## Equations and algorithms", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 3 and (cells[0].startswith("eq.") or cells[0].startswith("Algorithm")):
            rows.append((cells[0], cells[-1]))
    return rows


def _resolve(dotted: str):
    """The object `cegt.<dotted>` names: the longest importable module prefix, then attributes."""
    parts = dotted.split(".")
    for cut in range(len(parts) - 1, 0, -1):
        try:
            obj = importlib.import_module("cegt." + ".".join(parts[:cut]))
        except ModuleNotFoundError:
            continue
        for name in parts[cut:]:
            obj = getattr(obj, name)
        return obj
    raise LookupError(dotted)


def test_the_table_names_an_existing_function_for_every_equation():
    rows = _table_rows()
    for k in range(1, 33):  # every equation of the paper has a row
        assert any(_covers(label, k) for label, _ in rows if label.startswith("eq.")), k
    for label, code in rows:
        names = re.findall(r"`([A-Za-z_][\w.]*\.[A-Za-z_]\w*)`", code)
        assert names, label  # the row names its function as module.function
        for name in names:
            if name.split(".")[0] in {"Nash", "Stackelberg"}:
                continue  # a class's method, named beside its module's function
            assert _resolve(name) is not None, (label, name)


def _covers(label: str, k: int) -> bool:
    """Whether a label like "eq. 13-14" or "eq. 29, 31-32" covers equation k."""
    for part in label.removeprefix("eq.").split(","):
        bounds = [int(b) for b in re.findall(r"\d+", part)]
        if bounds and bounds[0] <= k <= bounds[-1]:
            return True
    return False


def _code(path: Path) -> str:
    """The source of a module without its strings and comments, whitespace collapsed."""
    out = []
    for tok in tokenize.generate_tokens(io.StringIO(path.read_text()).readline):
        if tok.type not in (tokenize.STRING, tokenize.COMMENT):
            out.append(tok.string)
    return re.sub(r"\s+", " ", " ".join(out))


# Each formula that was written more than once, as it appeared outside its one home, and the one
# module it may still be written in.
DUPLICATES = {
    "eq. 11 safety, base / max(d, 1)": (r"/ \( ?\w+ if \w+ > 1\.0 else 1\.0|/ max \(.{0,60}?, 1\.0 \)",
                                          "rewards.py"),
    "eq. 12 efficiency, v / v_avg": (r"/ v_avg if v_avg > 0", "rewards.py"),
    "eq. 32 predicted contact, d + length < reach": (r"\+ length < reach", "rewards.py"),
    "eq. 13-14 cooperation": (r"neg_lam \* \(|\* \( - lam \*", "rewards.py"),
    "eq. 16 A_causal, cm N + C_bar": (r"\bcm \* (causal_)?noise", "causal.py"),
    "eq. 3 E_causal numerator": (r"\( (P \. )?cm \+ c_bar", "causal.py"),
    "eq. 6-9 Welford's update": (r"\bd[pr] / (count_after|n)\b", "causal.py"),
    "eq. 5 correlation floor": (r"1e-300", "causal.py"),
    "eq. 17 logit threshold": (r"\( 1\.0 - \w+ \) \)", "causal.py"),
    "eq. 30 TTC": (r"closing (>|!=) 0", "metrics.py"),
    "eq. 28 Horner": (r"c0 \* t\b", "lanechange.py"),
    "eq. 2 acceleration bound": (r"\) / (P \. )?dt , (P \. )?a_min", "dynamics.py"),
    "eq. 1 position": (r"\+ v \* dt\b|\+=? v \[ b , i \] \* (P \. )?dt", "dynamics.py"),
    "Algorithm 2 slowdown": (r"\* (P \. )?slowdown\b|\* factor\b", "dynamics.py"),
}
ENGINE = ["fused.py", "kernels.py", "simulate.py", "rewards.py", "causal.py", "dynamics.py",
          "metrics.py", "lanechange.py", "bench_limit.py", "road.py",
          *(f"policies/{p.name}" for p in (SRC / "policies").glob("*.py"))]


@pytest.mark.parametrize("what", sorted(DUPLICATES))
def test_a_formula_is_written_in_its_module_only(what):
    pattern, home = DUPLICATES[what]
    found = [name for name in ENGINE if re.search(pattern, _code(SRC / name))]
    assert found == [home], (what, found)


def test_the_compiled_step_calls_the_one_value_forms():
    code = _code(SRC / "fused.py")
    for name in ("position_at", "path_at", "cooperation_at", "adjustment_at", "speed_at",
                 "slowdown_at", "safety_at", "efficiency_at", "step_reward_at", "ttc_at",
                 "ttc_signed_at", "welford_at", "influence_at", "effectiveness_at",
                 "mean_total_at", "imitation_target_at"):
        assert re.search(rf"\b{name} \(", code), name
    assert re.search(r"\btrial_score_at \(", _code(SRC / "kernels.py"))
    assert re.search(r"\btrial_score_at \(", _code(SRC / "policies" / "predict.py"))
    assert re.search(r"\btrial_score \(", _code(SRC / "policies" / "cegt.py"))


# ---------------------------------------------------------------- array and one-value forms agree

GAPS = np.array([np.inf, -np.inf, np.nan, -3.0, -0.0, 0.0, 0.5, 1.0, 1.5, 37.25, 1e300])
SPEEDS = np.array([0.0, -0.0, 1e-310, 3.0, 12.5, 30.0])


def _same_bits(a, b):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    assert a.shape == b.shape
    np.testing.assert_array_equal(a.view(np.int64), b.view(np.int64))


def _grid(*axes):
    return [a.ravel() for a in np.meshgrid(*axes, indexing="ij")]


def test_safety_edge_cases():
    d = GAPS
    _same_bits(rewards.safety(d, -100.0), [rewards.safety_at(x, -100.0) for x in d])
    _same_bits(rewards.safety(d, -100.0), [rewards.safety_known_at(x, np.isfinite(x), -100.0)
                                           for x in d])
    # No leader (inf, NaN) scores 0; a gap below 1 m (negative too) scores the base itself.
    assert list(rewards.safety(np.array([np.inf, np.nan, -3.0, 0.5, 4.0]), -100.0)) == \
        [0.0, 0.0, -100.0, -100.0, -25.0]


def test_efficiency_edge_cases():
    v, v_avg = _grid(SPEEDS, np.concatenate([SPEEDS, [-2.0]]))
    _same_bits(rewards.efficiency(v, v_avg, 10.0),
               [rewards.efficiency_at(a, b, 10.0) for a, b in zip(v, v_avg, strict=True)])
    # v_avg <= 0 gives the ratio 1: the base.
    assert list(rewards.efficiency(np.array([7.0, 7.0, 7.0]), np.array([0.0, -0.0, -1.0]),
                                   10.0)) == [10.0] * 3
    _same_bits(rewards.speed_ratio(v, v_avg), rewards.efficiency(v, v_avg, 1.0))


def test_contact_and_trial_score_edge_cases():
    d = GAPS
    _same_bits(rewards.contact_predicted(d, 5.0, 4.5), [rewards.contact_at(x, 5.0, 4.5) for x in d])
    assert list(rewards.contact_predicted(np.array([-3.0, 0.4, 0.5, np.inf]), 5.0, 4.5)) == \
        [True, True, False, False]
    t, g = _grid(np.array([-1.0, 0.0, 10.0, 30.0, 40.0, 41.0]), GAPS[GAPS == GAPS])
    args = (12.0, 0.5, 3.0, -100.0, 10.0, -300.0, 5.0, 4.5, 0.0, 40.0)
    score = rewards.trial_score(t, g, np.isfinite(g), *args)
    _same_bits(score, [rewards.trial_score_at(a, b, np.isfinite(b), *args)
                       for a, b in zip(t, g, strict=True)])
    assert np.all(score[(t < 0) | (t > 40)] == -np.inf)  # eq. 24: infeasible trials
    ratio = 10.0 / ((12.0 + 10.0) / 3.0)  # the trial's speed over the mean with it in place
    at = (t == 10.0) & (g == -3.0)  # contact, a gap below 1 m: base + efficiency + penalty + ex
    assert score[at] == pytest.approx(-100.0 + 10.0 * ratio - 300.0 + 0.5)
    at = (t == 10.0) & (g == 0.5)  # d + length = reach: no contact
    assert score[at] == pytest.approx(-100.0 + 10.0 * ratio + 0.5)


def test_ttc_edge_cases():
    g, vf, vl = _grid(GAPS, SPEEDS, SPEEDS)
    _same_bits(metrics.ttc(g, vf, vl),
               [metrics.ttc_at(a, b, c) for a, b, c in zip(g, vf, vl, strict=True)])
    _same_bits(metrics.ttc_signed(g, vf, vl),
               [metrics.ttc_signed_at(a, b, c) for a, b, c in zip(g, vf, vl, strict=True)])
    gap = np.array([np.nan, -1.0, 10.0, 10.0, 10.0, np.inf])
    faster, slower = np.full(6, 12.0), np.array([10.0, 10.0, 10.0, 12.0, 14.0, 10.0])
    assert list(metrics.ttc(gap, faster, slower)) == [np.inf, 0.0, 5.0, np.inf, np.inf, np.inf]
    signed = metrics.ttc_signed(gap, faster, slower)
    assert list(signed[1:5]) == [0.0, 5.0, np.inf, -5.0] and np.isnan(signed[5])
    assert metrics.ttc_signed(np.array([10.0]), np.array([1e-310]), np.array([0.0]))[0] == np.inf


def test_kinematics_edge_cases():
    v, target = _grid(np.array([0.0, 5.0, 30.0]), np.array([-10.0, 0.0, 5.0, 9.0, 60.0]))
    for a_min, a_max in ((-6.0, 3.0), (-np.inf, np.inf)):
        v_next, a = dynamics.integrate_speed(v, target, 0.1, a_min, a_max, 0.0, 40.0)
        _same_bits(v_next, [dynamics.speed_at(x, y, 0.1, a_min, a_max, 0.0, 40.0)
                            for x, y in zip(v, target, strict=True)])
        assert np.all((v_next >= 0.0) & (v_next <= 40.0))
        assert np.all((a >= a_min - 1e-9) & (a <= a_max + 1e-9))
    _same_bits(dynamics.integrate_position(np.array([1.0, 2.0]), np.array([3.0, 0.5]), 0.1),
               [dynamics.position_at(1.0, 3.0, 0.1), dynamics.position_at(2.0, 0.5, 0.1)])
    vf, vl = _grid(SPEEDS, SPEEDS)
    _same_bits(dynamics._slowdown(vf, vl, 0.8),
               [dynamics.slowdown_at(a, b, 0.8) for a, b in zip(vf, vl, strict=True)])
    assert dynamics.slowdown_at(12.0, 10.0, 0.5) == 5.0  # the follower takes the slower speed


def test_lane_change_path_edge_cases():
    elapsed = np.array([np.nan, -1.0, 0.0, 1.25, 2.5, 5.0, 7.0])
    width = np.array([3.5, 3.5, -3.5, 3.5, -3.5, 3.5, 3.5])
    y, vy, ay = lanechange.lateral_offset(elapsed, 5.0, width)
    coefs = lanechange._unit_path(5.0)
    for out, coef in zip((y, vy, ay), coefs, strict=True):
        _same_bits(out, [lanechange.path_at(coef, e, 5.0, w)
                         for e, w in zip(elapsed, width, strict=True)])
    # Not changing: 0; before the start and after the end: the end points; half way: half.
    assert y[0] == 0.0 and vy[0] == 0.0 and ay[0] == 0.0 and y[1] == 0.0
    assert y[5] == pytest.approx(3.5) and y[6] == y[5] and y[4] == pytest.approx(-1.75)
    assert vy[5] == pytest.approx(0.0, abs=1e-12) and vy[3] > 0 > vy[4]


def test_causal_edge_cases():
    rng = np.random.default_rng(5)
    p, r = np.cumsum(rng.uniform(0, 2, (6, 4)), axis=0) + 1e5, rng.normal(0, 3, (6, 4))
    r[:, 3] = 2.0  # a constant reward: zero variance, no influence
    m = causal.Moments.zeros((1, 4))
    for k in range(6):
        m = causal.update(m, p[k:k + 1], r[k:k + 1], k)
        one = [causal.influence_at(m.n, m.mean_p[0, i], m.mean_r[0, i], m.shift_p[0, i],
                                   m.shift_r[0, i], m.m2_p[0, i], m.m2_r[0, i], m.c_pr[0, i],
                                   0.7, causal.REL_TOL) for i in range(4)]
        if m.n >= 3:
            _same_bits(causal.influence(m, 0.7)[0], one)
        else:
            assert not np.any(causal.influence(m, 0.7))
    c = causal.influence(m, 1.0)[0]
    assert c[3] == 0.0
    np.testing.assert_allclose(c[:3], [np.corrcoef(p[:, i], r[:, i])[0, 1] for i in range(3)],
                               rtol=1e-9)
    u = np.array([0.0, 1e-300, 0.25, 0.5, 0.75, 1 - 2.0 ** -53])
    for beta in (0.0, 1e-310, 5.0):
        _same_bits(causal.imitation_threshold(u, 0.3, beta),
                   [causal.threshold_at(x, 0.3, beta) for x in u])
    assert causal.imitation_threshold(np.array([0.0]), 0.3, 5.0)[0] == -np.inf
    mean_r, c_bar, before = _grid(np.array([-2.0, 0.0, 3.0]), np.array([-0.5, 0.5]),
                                  np.array([0.0, -4.0, 8.0]))
    _same_bits(causal._effectiveness(mean_r, 0.2, c_bar, before),
               [causal.effectiveness_at(a, 0.2, b, d)
                for a, b, d in zip(mean_r, c_bar, before, strict=True)])
    assert list(causal.mean_total_before(np.array([6.0, 6.0]), np.array([0, 3]))) == [0.0, 2.0]


def test_branch_free_forms_are_one_function_for_arrays_and_scalars():
    """A branch-free equation is one Python function: its compiled form is compiled from it."""
    for compiled, function in ((rewards.predicted_gap_at, rewards.predicted_gap),
                               (dynamics.position_at, dynamics.integrate_position),
                               (causal.welford_at, causal.welford),
                               (causal.adjustment_at, causal.adjustment_of),
                               (rewards.collision_at, rewards.collision_term),
                               (cegt_policy.imitation_target_at, cegt_policy.imitation_target)):
        assert getattr(compiled, "py_func", compiled) is function
