"""The compiled step of CEGT, EGT and IDM/MOBIL: one call advances every run of a batch by up to
BLOCK steps.

`simulate.step` composes numpy functions and the policy's `decide`; each of its few hundred calls
costs microseconds of dispatch, which at a few vehicles per run is most of the step. Here the same
step of Algorithm 2 (eq. 1-2, 10-25, 27-28, 31-32; docs/model.md step 8 for lane-change starts) runs as one
compiled loop over runs, in the same order of IEEE operations as its numpy twin (sums over vehicles
follow numpy's pairwise summation), so a run's results are bit for bit those of `simulate.step`
(tests/test_fused.py). What depends on the draws alone is made for a block of steps beforehand:
the normal draws (kernels.normal_grid, one vectorised loop) and the imitation thresholds on A_causal
(causal.imitation_threshold, the form of eq. 17 both paths decide with); the recorded P_imitation
(numpy's tanh) is made afterwards.

Used for CEGT, EGT and IDM/MOBIL when the kernels are on, the motion is the engine's own (not
SUMO's) and the causal window never wraps within the run, alone or beside scripted vehicles (the
dynamic scenes of docs/stress.md: `_scripted_target` is `policies.scripted.target_speed` in the
same operations; the oscillation's sine is made by numpy for a block beforehand); everything else
takes `simulate.step`.
"""

from __future__ import annotations

import numpy as np

from . import causal, kernels, lanechange
from .config import Config, readings_set
from .kernels import _accumulate_compiled as _accumulate
from .kernels import _jit, _run_stream, _uniform_of, numba
from .policies.base import DecisionKind, trial_offsets
from .policies.cegt import CEGT
from .policies.egt import EGT
from .policies.idm import IDMMobil, _mobil_terms, idm_constants, mobil_constants
from .policies.idm import _acceleration as _idm_acceleration
from .policies.mixed import Mixed
from .policies.scripted import PROFILES
from .random import Purpose
from .storage import POOL

ROW_FIELDS = ("c_bar", "e_causal", "colliding_pairs", "collision_events")
BLOCK = 64  # steps advanced by one compiled call (their draws made in one vectorised call)
IMITATION, MUTATION = int(DecisionKind.IMITATION), int(DecisionKind.MUTATION)
IDM = int(DecisionKind.IDM)
EXTERNAL = int(DecisionKind.EXTERNAL)


COMPILED = (CEGT, EGT, IDMMobil)


def scripted_mix(policy) -> bool:
    """A bound mix of one compiled driver (code 0) and scripted vehicles, nothing else."""
    return (type(policy) is Mixed and policy.masks is not None and len(policy.drivers) == 2
            and policy.drivers[1] == "scripted" and type(policy.policies[0]) in COMPILED)


def supports(config: Config, policy, advance) -> bool:
    """Whether the compiled step reproduces `simulate.step` for this policy and configuration."""
    window = config.causal.window
    return (kernels.enabled() and advance is None
            and (type(policy) in COMPILED or scripted_mix(policy))
            and (window == 0 or window > config.n_steps) and not readings_set(config))


def scripted_params(config: Config) -> np.ndarray:
    """The constants of `_scripted_target`, computed as `policies.scripted.target_speed` does."""
    s, dyn = config.scripted, config.dynamics
    stopped = s.start + max(s.speed - s.low_speed, 0.0) / s.deceleration
    reach = 0.5 * min(dyn.a_max, -dyn.a_min)
    return np.array([PROFILES.index(s.profile), s.speed, s.start, s.deceleration * dyn.dt,
                     s.low_speed, stopped + s.hold, s.resume * dyn.dt, s.reference - 1,
                     config.vehicles.length, s.time_gap, s.relative_speed, s.approach,
                     2.0 * reach], dtype=np.float64)


def _scripted_target_py(sp, t, v, x, x_ref, v_ref, wave):
    """`policies.scripted.target_speed` of one vehicle at time t (s), operation for operation;
    `wave` is the oscillation's speed + amplitude sin(...) at t (made by numpy)."""
    code, speed, start = int(sp[0]), sp[1], sp[2]
    before = t < start
    if code == 0:  # constant
        return speed
    if code == 1:  # brake
        if before:
            return speed
        if t < sp[5]:
            braked = v - sp[3]
            return braked if (braked >= sp[4] or braked != braked) else sp[4]
        resumed = v + sp[6]
        return resumed if (resumed <= speed or resumed != resumed) else speed
    if code == 2:  # oscillate
        if before:
            return speed
        return wave if (wave >= 0.0 or wave != wave) else 0.0
    if not before:  # cut_in, from its start: hold the speed
        return v
    later = start - t
    goal = x_ref + sp[8] + sp[9] * v_ref - sp[10] * (later if later >= 0.0 else 0.0)
    error = goal - x
    size = abs(error)
    linear, bounded = size / sp[11], np.sqrt(sp[12] * size)
    closing = linear if (linear <= bounded or linear != linear) else bounded
    sign = 1.0 if error > 0 else (-1.0 if error < 0 else 0.0)
    steer = (v_ref + sp[10]) + sign * closing
    return steer if (steer >= 0.0 or steer != steer) else 0.0


_scripted_target = _jit(_scripted_target_py, _nrt=False)



def _params(config: Config, n: int) -> np.ndarray:
    """The constants of the step, in the order _step_py unpacks them."""
    dyn, r, c, ev = config.dynamics, config.rewards, config.causal, config.evolution
    lc, col = config.lane_change, config.collision
    period = float(config.road.length) if config.road.periodic else np.inf
    return np.array([
        dyn.dt, dyn.a_min, dyn.a_max, dyn.v_min, dyn.v_max, col.min_spacing, lc.duration,
        config.road.lane_width, config.vehicles.length, (n - 1) * r.gamma, -r.lam, ev.sigma,
        ev.vicinity, r.safety_horizon, r.safety_base, r.efficiency_base, r.collision_penalty,
        col.d_safe, col.lateral_threshold, col.slowdown, c.w_c, c.cm, lc.probability,
        lc.time_gap, period, lc.duration - 1e-9], dtype=np.float64)


# The per-run helpers of the step, compiled without numba's runtime (kernels._jit says why).
_insertion, _entries, _link = kernels._insertion_order, kernels._entries, kernels._link
_vicinity, _best_trial, _pairwise_sum = kernels._vicinity, kernels._best_trial, kernels._pairwise_sum


def _wrap_py(x, period):
    """road.wrap of one value: x mod period in [0, period)."""
    s = x % period
    return 0.0 if s >= period else s


_wrap = _jit(_wrap_py, inline="always")


def _clip_py(value, low, high):
    """np.clip of one value (max, then min, as numpy's clip)."""
    value = value if value > low else low
    return value if value < high else high


_clip = _jit(_clip_py, inline="always")


def _horner_py(coef, t):
    """np.polynomial.polynomial.polyval of one value (Horner, as numpy)."""
    c0 = coef[coef.size - 1] + t * 0.0
    for k in range(coef.size - 2, -1, -1):
        c0 = coef[k] + c0 * t
    return c0


_horner = _jit(_horner_py, _nrt=False)


def _segment_py(e_lane, order, count, lane):
    """[start, stop) of `lane`'s entries among the entries sorted by (lane, x)."""
    lo, hi = 0, count
    while lo < hi:
        mid = (lo + hi) // 2
        if e_lane[order[mid]] < lane:
            lo = mid + 1
        else:
            hi = mid
    start, hi = lo, count
    while lo < hi:
        mid = (lo + hi) // 2
        if e_lane[order[mid]] <= lane:
            lo = mid + 1
        else:
            hi = mid
    return start, lo


_segment = _jit(_segment_py, _nrt=False)


def _scratch_py(n, n_lanes, n_trials):
    """The working arrays of _step for runs of n vehicles (made once per block of steps)."""
    x_new = np.empty(n)
    s = np.empty(n)
    cap = np.empty(n)
    lap = np.zeros(n)
    ln = np.empty(n, dtype=np.int64)
    ldr = np.empty(n, dtype=np.int64)
    flw = np.empty(n, dtype=np.int64)
    gap = np.empty(n)
    gap_b = np.empty(n)
    e_veh = np.empty(2 * n, dtype=np.int64)
    e_lane = np.empty(2 * n, dtype=np.int64)
    e_x = np.empty(2 * n)
    order = np.empty(2 * n, dtype=np.int64)
    by_s = np.empty(n, dtype=np.int64)
    starts = np.empty(n_lanes + 1, dtype=np.int64)
    a_c = np.empty(n)
    imitates = np.empty(n, dtype=np.bool_)
    best_j = np.empty(n, dtype=np.int64)
    coop = np.empty(n)
    v_new = np.empty(n)
    slowed = np.empty(n)
    in_pairs = np.zeros(n, dtype=np.int64)
    rw = np.empty(n)
    infl = np.empty(n)
    score = np.empty(n_trials)
    stack, values = kernels.pairwise_scratch()
    vb = np.empty(n)  # this run's rows, copied (a view per run would be reference-counted)
    tgt = np.empty(n, dtype=np.int64)
    rew = np.empty(n)
    a_idm = np.empty(n)  # IDM: every vehicle's acceleration now
    moves = np.zeros(n, dtype=np.bool_)  # IDM: MOBIL's lane-change starts
    return (x_new, s, cap, lap, ln, ldr, flw, gap, gap_b, e_veh, e_lane, e_x, order, by_s, starts,
            a_c, imitates, best_j, coop, v_new, slowed, in_pairs, rw, infl, score, stack, values,
            vb, tgt, rew, a_idm, moves)


_scratch = _jit(_scratch_py)


def _step_py(P, periodic, n_lanes, is_cegt, p_fixed, is_idm, idm_c, mobil_c, heads, runs, step, x,
             v, lane, target,
             desired, elapsed, lane_changes, reward, cum_reward, leader, mom, c_bar, c_low, c_high,
             total_sum, keys, causal_noise, threshold, imitation_noise, offsets, pos_c, vel_c, acc_c,
             out_f, out_i, out_r, scratch, scripted, sp, wave):
    """One step of every run, in place on the state arrays; returns this step's contact keys.

    Follows simulate.step line for line (see its numbered comments); out_f, out_i, out_r receive the
    recorded fields (simulate.FLOAT_FIELDS, INT_FIELDS; P_imitation of CEGT is left to the caller)
    and per-run rows (ROW_FIELDS); `scratch` is _scratch's working space. CEGT (`is_cegt`):
    A_causal = cm * N + C_bar(t - 1) (eq. 16), N from `causal_noise`, and imitation where
    A_causal > threshold (causal.imitation_threshold); EGT: A_causal = 0 and imitation where
    R < p_fixed. Imitators add `imitation_noise` (eq. 21). IDM (`is_idm`, constants `idm_c`,
    `mobil_c`; p_fixed NaN, the recorded P_imitation): target v + a dt (policies.idm._acceleration)
    and MOBIL's lane-change starts (policies.idm._mobil_terms) in place of the gap-acceptance rule.
    `scripted` (runs, vehicles) marks the vehicles of the scripted driver (`_scripted_target`,
    constants `sp`, this step's oscillation `wave`): their own target, kind EXTERNAL, no A_causal,
    no P_imitation, and their own lane-change start (a cut-in from its start) in place of the rule.
    """
    (dt, a_min, a_max, v_min, v_max, min_spacing, duration, width, length, coop_scale, neg_lam,
     sigma, vicinity, horizon, safety_base, efficiency_base, penalty, d_safe, lateral_threshold,
     slowdown, w_c, cm, lc_probability, lc_time_gap, period, done_at) = (
        P[0], P[1], P[2], P[3], P[4], P[5], P[6], P[7], P[8], P[9], P[10], P[11], P[12], P[13],
        P[14], P[15], P[16], P[17], P[18], P[19], P[20], P[21], P[22], P[23], P[24], P[25])
    b_runs, n = x.shape
    nf = float(n)
    count_after = step + 1
    (x_new, s, cap, lap, ln, ldr, flw, gap, gap_b, e_veh, e_lane, e_x, order, by_s, starts, a_c,
     imitates, best_j, coop, v_new, slowed, in_pairs, rw, infl, score, stack, values, vb, tgt,
     rew, a_idm, moves) = scratch
    # This step's contact keys: appended to a list (rare), as an array grown in the loop would be
    # reference-counted on every run.
    found = numba.typed.List.empty_list(numba.types.int64)
    for b in range(b_runs):
        s_coop = _run_stream(heads[0], runs[b], step + 1)
        s_strategy = _run_stream(heads[1], runs[b], step + 1)
        s_lane = _run_stream(heads[2], runs[b], step + 1)
        # 1. Kinematics (eq. 1), the pass-through net, lane changes and lateral motion (eq. 28).
        has_leader = False
        for i in range(n):
            vb[i], tgt[i], rew[i] = v[b, i], target[b, i], reward[b, i]
            x_new[i] = x[b, i] + vb[i] * dt
            has_leader = has_leader or leader[b, i] >= 0
        if has_leader:
            if periodic:
                for i in range(n):
                    j = leader[b, i]
                    if j >= 0:
                        d = _wrap(x[b, j], period) - _wrap(x[b, i], period)
                        lap[i] = x[b, j] - x[b, i] - (d + period if d < 0 else d)
                    else:
                        lap[i] = 0.0
            for _ in range(n):
                for i in range(n):
                    cap[i] = x_new[max(leader[b, i], 0)] - min_spacing
                    if periodic:
                        cap[i] = cap[i] - lap[i]
                over = False
                for i in range(n):
                    if leader[b, i] >= 0 and x_new[i] > cap[i]:
                        x_new[i] = cap[i]
                        over = True
                if not over:
                    break
        for i in range(n):
            changing = target[b, i] != lane[b, i]
            el = elapsed[b, i] + dt
            done = changing and el >= done_at
            ln[i] = target[b, i] if done else lane[b, i]
            elapsed[b, i] = np.nan if (done or not changing) else el
            s[i] = _wrap(x_new[i], period) if periodic else x_new[i]
        # 2. Neighbours (one sort) and the decision (Algorithm 1).
        if n <= kernels.SMALL_SORT:  # one stable sort by road position serves the whole step
            _insertion(s, by_s)
        else:  # (a call that allocates, so reference-counted: only for large fleets)
            kernels._order_by_x(s, by_s)
        count = _entries(by_s, s, ln, tgt, starts, e_veh, e_lane, e_x, order)
        _link(order, count, e_veh, e_lane, e_x, ln, length, periodic, period, ldr, flw, gap,
              gap_b)
        any_imitating = False
        for i in range(n):
            u = _uniform_of(s_coop, i, 0)
            coop[i] = coop_scale * (neg_lam * (c_low[b] + (c_high[b] - c_low[b]) * u))
            if is_cegt:
                a_c[i] = cm * causal_noise[b, i] + c_bar[b]
                imitates[i] = a_c[i] > threshold[b, i]
            elif is_idm:
                a_c[i] = 0.0
                imitates[i] = False
            else:
                a_c[i] = 0.0
                imitates[i] = _uniform_of(s_strategy, i, 0) < p_fixed
            any_imitating = any_imitating or imitates[i]
        if any_imitating:
            _vicinity(s, by_s, rew, vicinity, period, imitates, best_j)
        v_sum = _pairwise_sum(vb, 0, n, stack, values)
        if is_idm:
            for i in range(n):
                vl = vb[ldr[i]] if ldr[i] >= 0 else 0.0
                a_idm[i] = _idm_acceleration(vb[i], gap[i], vl, idm_c)
            for i in range(n):
                moves[i] = False
                if desired[b, i] != ln[i] and tgt[i] == ln[i]:
                    moves[i] = _mobil_terms(i, s, vb, ln, tgt, desired[b], ldr, flw, gap, a_idm,
                                            period, length, idm_c, mobil_c)[8]
        t_now = float(step + 1) * dt
        for i in range(n):
            if scripted[b, i]:
                ref = int(sp[7])
                tv = _scripted_target(sp, t_now, vb[i], x_new[i], x_new[ref], vb[ref], wave)
                out_i[2, b, i] = EXTERNAL
                a_c[i] = 0.0
            elif is_idm:
                tv = vb[i] + a_idm[i] * dt
                out_i[2, b, i] = IDM
            elif imitates[i]:
                tv = vb[best_j[i]] + sigma * imitation_noise[b, i]
                out_i[2, b, i] = IMITATION
            else:
                vl = vb[ldr[i]] if ldr[i] >= 0 else 0.0
                tv = _best_trial(vb[i], gap[i], vl, v_sum - vb[i], coop[i] + a_c[i],
                                 offsets, nf, horizon, safety_base, efficiency_base, penalty,
                                 d_safe, length, v_min, v_max, score)
                out_i[2, b, i] = MUTATION
            # 3. Speeds (eq. 2).
            acc = _clip((tv - vb[i]) / dt, a_min, a_max)
            v_new[i] = _clip(vb[i] + acc * dt, v_min, v_max)
        # 4. Collisions (eq. 31-32) by one sort of x, and their handling (Algorithm 2).
        for i in range(n):
            offset = (elapsed[b, i] if not np.isnan(elapsed[b, i]) else 0.0)
            tau = offset if offset > 0.0 else 0.0
            tau = tau if tau < duration else duration
            active = not np.isnan(elapsed[b, i])
            move = (target[b, i] - ln[i]) * width
            out_f[1, b, i] = ln[i] * width + (_horner(pos_c, tau) * move if active else 0.0)
            out_f[4, b, i] = _horner(vel_c, tau) * move if active else 0.0
            out_f[5, b, i] = _horner(acc_c, tau) * move if active else 0.0
        for i in range(n):
            slowed[i] = v_new[i]
            in_pairs[i] = 0
            out_i[6, b, i] = 0
        n_pairs, fresh = 0, 0
        for k in range(1, n):  # pass k: each vehicle and the k-th next in x order
            close_any = False
            for p in range(n if periodic else n - k):
                q = p + k - n if p + k >= n else p + k
                f, lead = by_s[p], by_s[q]
                dx = (s[lead] - s[f] + (period if p + k >= n else 0.0) if periodic
                      else s[lead] - s[f])
                if dx < d_safe:
                    close_any = True
                    if abs(out_f[1, b, lead] - out_f[1, b, f]) < lateral_threshold:
                        # A colliding pair (eq. 32): both slow down, the follower to the slower.
                        vf, vl = v_new[f], v_new[lead]
                        slow_f = (vf if vf < vl else vl) * slowdown
                        slowed[f] = slowed[f] if slowed[f] < slow_f else slow_f
                        slow_l = vl * slowdown
                        slowed[lead] = slowed[lead] if slowed[lead] < slow_l else slow_l
                        in_pairs[f] += 1
                        in_pairs[lead] += 1
                        key = (b * n + min(f, lead)) * n + max(f, lead)
                        at = np.searchsorted(keys, key)
                        if not (at < keys.size and keys[at] == key):  # a new contact event
                            fresh += 1
                            out_i[6, b, f] += 1
                            out_i[6, b, lead] += 1
                        found.append(key)
                        n_pairs += 1
            if not close_any:
                break
        for i in range(n):
            v_new[i] = slowed[i] if slowed[i] > v_min else v_min
        # 5. The realised step reward (eq. 10-15) and the causal module (eq. 3-9).
        v_avg = _pairwise_sum(v_new, 0, n, stack, values) / nf
        for i in range(n):
            vl = v_new[ldr[i]] if ldr[i] >= 0 else 0.0
            ahead = gap[i] + (vl - v_new[i]) * horizon
            safety = safety_base / (ahead if ahead > 1.0 else 1.0) if np.isfinite(ahead) else 0.0
            efficiency = efficiency_base * (v_new[i] / v_avg if v_avg > 0 else 1.0)
            collision = penalty * in_pairs[i]
            r = 0.0 + safety
            r = r + efficiency
            r = r + coop[i]
            r = r + a_c[i]
            r = r + collision
            rw[i] = r
            out_f[10, b, i], out_f[11, b, i] = safety, efficiency
            out_f[12, b, i], out_f[13, b, i] = coop[i], collision
            # TTC (eq. 30) of the recorded step, at the speeds applied.
            g = gap[i] if np.isfinite(gap[i]) else np.nan
            closing = v_new[i] - vl
            value = g / closing if closing > 0 else np.inf
            if np.isfinite(g) and g <= 0:
                value = 0.0
            out_f[7, b, i] = np.inf if np.isnan(g) else value
            g = gap[i]
            value = g / closing if closing != 0 else np.inf
            value = np.inf if np.isinf(value) else value  # overflow: as a zero closing speed
            if np.isfinite(g) and g <= 0:
                value = 0.0
            out_f[8, b, i] = value if (np.isfinite(g) or g <= 0) else np.nan
            out_f[6, b, i] = g if np.isfinite(g) else np.nan
            # Welford's update of the (position, reward) co-moments (causal.update).
            if step == 0:
                mom[5, b, i], mom[6, b, i] = x_new[i], r
            pp, rr = x_new[i] - mom[5, b, i], r - mom[6, b, i]
            dp, dr = pp - mom[0, b, i], rr - mom[1, b, i]
            mom[0, b, i] = mom[0, b, i] + dp / count_after
            mom[1, b, i] = mom[1, b, i] + dr / count_after
            mom[2, b, i] = mom[2, b, i] + dp * (pp - mom[0, b, i])
            mom[3, b, i] = mom[3, b, i] + dr * (rr - mom[1, b, i])
            mom[4, b, i] = mom[4, b, i] + dp * (rr - mom[1, b, i])
            corr = 0.0
            if count_after >= 3:
                mp, mr = mom[0, b, i] + mom[5, b, i], mom[1, b, i] + mom[6, b, i]
                floor_p = 1e-12 * count_after * (mp * mp if mp * mp > 1e-300 else 1e-300)
                floor_r = 1e-12 * count_after * (mr * mr if mr * mr > 1e-300 else 1e-300)
                if mom[2, b, i] > floor_p and mom[3, b, i] > floor_r:
                    corr = _clip(mom[4, b, i] / np.sqrt(mom[2, b, i] * mom[3, b, i]), -1.0, 1.0)
            infl[i] = w_c * corr
        c_bar_b = _pairwise_sum(infl, 0, n, stack, values) / nf
        total = _pairwise_sum(rw, 0, n, stack, values)
        mean_before = total_sum[b] / max(step, 1) if step > 0 else 0.0
        numerator = total / nf * (cm + c_bar_b)
        e_causal = numerator / mean_before if mean_before != 0 else 0.0
        colliding = float(n_pairs)
        if step == 0:
            c_low[b], c_high[b] = colliding, colliding
        else:
            c_low[b] = c_low[b] if c_low[b] < colliding else colliding
            c_high[b] = c_high[b] if c_high[b] > colliding else colliding
        total_sum[b] = total_sum[b] + total
        c_bar[b] = c_bar_b
        out_r[0, b], out_r[1, b], out_r[2, b], out_r[3, b] = c_bar_b, e_causal, n_pairs, fresh
        # 6. Lane-change starts (docs/model.md, step 8): both new gaps >= max(d_safe, time_gap * v); MOBIL's.
        for i in range(n):
            if scripted[b, i]:
                if (int(sp[0]) == 3 and t_now >= sp[2] and desired[b, i] != ln[i]
                        and target[b, i] == ln[i]):
                    target[b, i] = ln[i] + (1 if desired[b, i] > ln[i] else -1)
                    elapsed[b, i] = 0.0
                    lane_changes[b, i] += 1
                continue
            if is_idm:
                if moves[i]:
                    target[b, i] = ln[i] + (1 if desired[b, i] > ln[i] else -1)
                    elapsed[b, i] = 0.0
                    lane_changes[b, i] += 1
                continue
            tg = target[b, i]
            if desired[b, i] != ln[i] and tg == ln[i] and (
                    _uniform_of(s_lane, i, 0) < lc_probability):
                step_dir = 1 if desired[b, i] > ln[i] else -1
                start, stop = _segment(e_lane, order, count, ln[i] + step_dir)
                lo, hi = start, stop  # first entry of the lane at or ahead of s[i]
                while lo < hi:
                    mid = (lo + hi) // 2
                    if e_x[order[mid]] < s[i]:
                        lo = mid + 1
                    else:
                        hi = mid
                ahead_at, behind_at = lo, lo - 1
                if periodic and start < stop:
                    ahead_at = start if ahead_at == stop else ahead_at
                    behind_at = stop - 1 if behind_at < start else behind_at
                gap_ahead, gap_behind = np.inf, np.inf
                if ahead_at < stop:
                    d = e_x[order[ahead_at]] - s[i]
                    gap_ahead = (d + period if (periodic and d < 0) else d) - length
                if behind_at >= start:
                    d = s[i] - e_x[order[behind_at]]
                    gap_behind = (d + period if (periodic and d < 0) else d) - length
                need = lc_time_gap * v_new[i]
                need = d_safe if d_safe > need else need
                if gap_ahead >= need and gap_behind >= need:
                    target[b, i] = ln[i] + step_dir
                    elapsed[b, i] = 0.0
                    lane_changes[b, i] += 1
        # The new state, and what is recorded of it.
        for i in range(n):
            out_f[0, b, i], out_f[2, b, i] = x_new[i], v_new[i]
            out_f[3, b, i] = (v_new[i] - vb[i]) / dt
            out_f[9, b, i] = rw[i]
            out_f[14, b, i] = a_c[i]
            cum_reward[b, i] = cum_reward[b, i] + rw[i]
            out_f[15, b, i] = cum_reward[b, i]
            out_f[16, b, i] = infl[i]
            out_f[17, b, i] = np.nan if scripted[b, i] else p_fixed
            out_i[0, b, i], out_i[1, b, i] = ln[i], target[b, i]
            out_i[3, b, i] = in_pairs[i] > 0
            out_i[4, b, i] = target[b, i] != ln[i]
            out_i[5, b, i] = lane_changes[b, i]
            x[b, i], v[b, i] = x_new[i], v_new[i]
            lane[b, i] = ln[i]
            reward[b, i] = rw[i]
            leader[b, i] = ldr[i]
    keys_now = np.empty(len(found), dtype=np.int64)
    for j in range(keys_now.size):
        keys_now[j] = found[j]
    keys_now.sort()
    return keys_now


_step = _jit(_step_py)


def _steps_py(P, periodic, n_lanes, is_cegt, p_fixed, is_idm, idm_c, mobil_c, heads, runs, first, x,
              v, lane, target,
              desired, elapsed, lane_changes, reward, cum_reward, leader, mom, c_bar, c_low, c_high,
              total_sum, keys, causal_noise, threshold, imitation_noise, offsets, pos_c, vel_c,
              acc_c, out_f, out_i, out_r, slots, at, ttc_threshold, v_sum, min_ttc, min_gap, below, any_below,
              imitation, evolutionary, events_vehicle, scripted, sp, waves):
    """Steps first + 1 .. first + len(slots): each written to out_f[slots[k]], out_i[slots[k]] and
    out_r[k], and added to the summaries' totals (metrics.Totals); returns the contact keys.
    `at` holds the positions of v, ttc, gap (floats) and kind, events (ints) in the fields."""
    scratch = _scratch(x.shape[1], n_lanes, offsets.size)
    for k in range(slots.size):
        f, i = out_f[slots[k]], out_i[slots[k]]
        keys = _step(P, periodic, n_lanes, is_cegt, p_fixed, is_idm, idm_c, mobil_c, heads, runs,
                     first + k, x, v, lane,
                     target, desired, elapsed, lane_changes, reward, cum_reward, leader, mom, c_bar,
                     c_low, c_high, total_sum, keys, causal_noise[k], threshold[k],
                     imitation_noise[k], offsets, pos_c, vel_c, acc_c, f, i, out_r[k], scratch,
                     scripted, sp, waves[k])
        _accumulate(f[at[0]], f[at[1]], f[at[2]], i[at[3]], i[at[4]], ttc_threshold, v_sum,
                    min_ttc, min_gap, below, any_below, imitation, evolutionary, events_vehicle)
    return keys


_steps = _jit(_steps_py)


class Loop:
    """The state of a batch as flat arrays, advanced by the compiled step."""

    def __init__(self, config: Config, policy, seed: int, runs: np.ndarray, state):
        self.config, self.seed, self.runs = config, seed, runs
        self.cegt = policy.name == "cegt"
        self.idm = policy.name == "idm"
        b, n = state.shape
        mixed = scripted_mix(policy)
        self.scripted = (np.ascontiguousarray(policy.masks[1]) if mixed
                         else np.zeros((b, n), dtype=bool))
        self.any_scripted = bool(self.scripted.any())
        self.sp = scripted_params(config)
        self.idm_constants = idm_constants(config.idm), mobil_constants(config.mobil)
        b, n = state.shape
        self.params = _params(config, n)
        self.periodic = int(config.road.periodic)
        self.n_lanes = int(config.road.n_lanes)
        self.heads = np.array([kernels.stream_head(seed, p) for p in
                               (Purpose.COOPERATION, Purpose.STRATEGY, Purpose.LANE_CHANGE)])
        ev = config.evolution
        self.offsets = np.ascontiguousarray(trial_offsets(ev.trial_range, ev.trial_step))
        self.path = tuple(np.ascontiguousarray(c) for c in
                          lanechange._unit_path(float(config.lane_change.duration)))
        copy = np.array
        self.x, self.v = copy(state.x, dtype=float), copy(state.v, dtype=float)
        self.lane, self.target = copy(state.lane, dtype=np.int64), copy(state.target_lane,
                                                                          dtype=np.int64)
        self.desired = copy(state.desired_lane, dtype=np.int64)
        self.elapsed = copy(state.lc_elapsed, dtype=float)
        self.lane_changes = copy(state.lane_changes, dtype=np.int64)
        self.reward, self.cum_reward = copy(state.reward, dtype=float), copy(state.cum_reward,
                                                                              dtype=float)
        self.leader = copy(state.leader, dtype=np.int64)
        self.moments = np.zeros((7, b, n))
        self.c_bar, self.c_low, self.c_high = (copy(a, dtype=float) for a in
                                               (state.c_bar, state.c_low, state.c_high))
        self.total_sum = copy(state.total_reward_sum, dtype=float)
        self.keys = np.zeros(0, dtype=np.int64)
        self.step_index = state.step
        self.draws = None

    def advance(self, recorder, count: int) -> None:
        """Advance `count` steps in one compiled call, recording them through `recorder`."""
        c, b, n = self.config, *self.x.shape
        steps = np.arange(self.step_index + 1, self.step_index + count + 1)
        if self.draws is None:  # the draws of a block, made in place (fresh memory costs faults)
            self.draws = POOL.take((3 if self.cegt else 1, BLOCK, b, n))
        imitation_noise = kernels.normal_grid(self.seed, int(Purpose.IMITATION_NOISE), self.runs,
                                              steps, n, out=self.draws[0, :count])
        if self.cegt:
            causal_noise = kernels.normal_grid(self.seed, int(Purpose.CAUSAL_NOISE), self.runs,
                                               steps, n, out=self.draws[1, :count])
            u = kernels.uniform_grid(self.seed, int(Purpose.STRATEGY), self.runs, steps, n,
                                     out=self.draws[2, :count])
            threshold = kernels.imitation_threshold(u, c.causal.alpha, c.causal.beta)
        else:
            causal_noise = threshold = np.zeros((count, 1, 1))
        slots = recorder.reserve(steps)
        rows = np.empty((count, len(ROW_FIELDS), b))
        s = c.scripted
        if self.any_scripted and s.profile == "oscillate":  # numpy's sine, as scripted's
            t = np.asarray(steps, dtype=np.float64) * c.dynamics.dt
            waves = s.speed + s.amplitude * np.sin(2.0 * np.pi * (t - s.start) / s.period)
        else:
            waves = np.zeros(count)
        t = recorder.totals
        self.keys = _steps(self.params, self.periodic, self.n_lanes, self.cegt,
                           np.nan if self.idm else float(c.evolution.p_imitation), self.idm,
                           *self.idm_constants, self.heads, self.runs, self.step_index,
                           self.x, self.v, self.lane, self.target, self.desired, self.elapsed,
                           self.lane_changes, self.reward, self.cum_reward, self.leader,
                           self.moments, self.c_bar, self.c_low, self.c_high, self.total_sum,
                           self.keys, causal_noise, threshold, imitation_noise, self.offsets, *self.path,
                           recorder.floats, recorder.ints, rows, slots, recorder.positions,
                           float(c.metrics.ttc_threshold), t.v_sum, t.min_ttc, t.min_gap, t.below,
                           t.any_below, t.imitation, t.evolutionary, t.events_vehicle,
                           self.scripted, self.sp, waves)
        self.step_index += count
        if self.cegt:  # P_imitation of the kept steps (eq. 17), from their A_causal
            kept = slots[slots < recorder.scratch_slot]  # consecutive (Recorder.reserve)
            if kept.size:
                held, at = slice(kept[0], kept[-1] + 1), recorder.field_index
                causal.imitation_probability(recorder.floats[held, at["a_causal"]], c.causal.alpha,
                                             c.causal.beta,
                                             out=recorder.floats[held, at["p_imitation"]])
                if self.any_scripted:  # the scripted vehicles have none
                    recorder.floats[held, at["p_imitation"]][:, self.scripted] = np.nan
        recorder.commit(steps, slots, dict(zip(ROW_FIELDS, rows.transpose(1, 0, 2), strict=True)))

    def release(self) -> None:
        """Give the draw buffer back (storage.POOL) once the batch is done: nothing outside the
        loop ever sees it (thresholds and noise are read by the compiled step alone)."""
        draws, self.draws = self.draws, None
        POOL.give(draws)
