"""A slow, literal, per-vehicle reference of Algorithms 1 and 2 (policies `cegt` and `egt`).

Written from the paper (arXiv 2509.07411) and the project's first specification with plain Python
loops over steps and vehicles and scalar `math`, as an independent check of the vectorised engine. The only
things taken from the package are the configuration and the counter-based random numbers
(`cegt.random.uniform` / `normal`, called with scalars on the engine's coordinates: the step index
is the index of the state being produced, the vehicle its 0-based index, initial draws at step 0).

Where the paper leaves a choice open, this file follows the interpretation written in
docs/model.md; each such place is marked "interpretation". The reading switches of docs/model.md
("Readings": look-ahead in steps, penalty in trials, contact distance, consecutive pairs, collision
counting, R2, R3, R5, the reward without A_causal) are followed where their equation is used,
each marked "reading".

One step, from state t to state t + 1 (Algorithm 2, docs/model.md):
  1. x(t+1) = x(t) + v(t) dt (eq. 1); a follower is held `min_spacing` behind its leader of the last
     step; lane changes advance along the quintic (eq. 27-28);
  2. leaders: the nearest vehicle ahead sharing a lane the vehicle occupies (a changer occupies its
     origin and its target lane);
  3. each vehicle imitates or mutates (Algorithm 1), then v(t+1) = clip(v + clip(a) dt) (eq. 2);
  4. collisions |dx| < d_safe and |dy| < lateral_threshold (eq. 32): both slowed, penalty per pair;
  5. the step reward (eq. 10-15) at the applied speeds; the causal influence (eq. 5-6) by a two-pass
     Pearson correlation over the stored history;
  6. lane changers start a change with probability R_lane if the gaps in the target lane suffice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from cegt.config import Config
from cegt.random import Purpose
from cegt.random import normal as _normal
from cegt.random import uniform as _uniform

IMITATION, MUTATION, INITIAL = 1, 2, 0
REL_TOL = 1e-12  # a variance below REL_TOL * n * mean^2 is rounding noise: treated as zero


def U(seed: int, run: int, step: int, vehicle: int, purpose: Purpose) -> float:
    return float(_uniform(seed, run, step, vehicle, purpose))


def N01(seed: int, run: int, step: int, vehicle: int, purpose: Purpose) -> float:
    return float(_normal(seed, run, step, vehicle, purpose))


def clip(value: float, lo: float, hi: float) -> float:
    return min(max(value, lo), hi)


# ---------------------------------------------------------------- pieces, each per vehicle


def initial_placement(config: Config, seed: int, run: int):
    """Lanes, positions and speeds at t = 0 (docs/model.md D13): AV 1 front-most, a lane's last at 0."""
    veh, road = config.vehicles, config.road
    n = veh.n_vehicles
    speed = [veh.speed_low + (veh.speed_high - veh.speed_low)
             * U(seed, run, 0, i, Purpose.INIT_SPEED) for i in range(n)]
    gap = [veh.gap_low + (veh.gap_high - veh.gap_low) * U(seed, run, 0, i, Purpose.INIT_GAP)
           for i in range(n)]
    if veh.placement == "density":
        mean_gap = 1000.0 / veh.density - veh.length
        mid = 0.5 * (veh.gap_low + veh.gap_high)
        if mid > 0 and math.isfinite(mean_gap / mid):
            gap = [g * (mean_gap / mid) for g in gap]
        elif mid > 0:  # a subnormal range: the scale overflows
            gap = [g / mid * mean_gap for g in gap]
        else:
            gap = [mean_gap for _ in gap]
        lanes = [i % road.n_lanes for i in range(n)]
    elif veh.initial_lanes:
        lanes = list(veh.initial_lanes)
    else:
        lanes = [0] * n
    # Within a lane the lower index is ahead; each vehicle's gap is to the vehicle ahead of it.
    x = []
    for i in range(n):
        pos = 0.0
        for k in range(n - 1, i, -1):
            if lanes[k] == lanes[i]:
                pos += veh.length + gap[k]
        x.append(pos)
    if veh.placement == "density":
        rank = sorted(range(n), key=lambda i: (-x[i], i))  # renumber front to back
        x = [x[i] for i in rank]
        lanes = [lanes[i] for i in rank]
        speed = [speed[i] for i in rank]
    speed = [clip(s, config.dynamics.v_min, config.dynamics.v_max) for s in speed]
    return lanes, x, speed


def occupies(i: int, lane: list[int], target: list[int]) -> list[int]:
    """Lanes vehicle i occupies: its lane, and its target lane while changing (docs/model.md, step 2)."""
    return [lane[i]] if target[i] == lane[i] else [lane[i], target[i]]


def neighbours(x, lane, target, length):
    """Leader, follower, gap, gap_behind of every vehicle, by scanning all others.

    Interpretation: vehicles are ordered by (x, index) within a lane, so at equal x the higher
    index is ahead; a changer keeps the nearer of its two neighbours, the origin lane's on a tie.
    """
    n = len(x)
    leader, follower = [-1] * n, [-1] * n
    gap, gap_behind = [math.inf] * n, [math.inf] * n
    for i in range(n):
        for lane_i in occupies(i, lane, target):
            ahead = [j for j in range(n) if j != i and lane_i in occupies(j, lane, target)
                     and (x[j], j) > (x[i], i)]
            behind = [j for j in range(n) if j != i and lane_i in occupies(j, lane, target)
                      and (x[j], j) < (x[i], i)]
            if ahead:
                j = min(ahead, key=lambda k: (x[k], k))
                d = x[j] - x[i] - length
                if d < gap[i]:
                    leader[i], gap[i] = j, d
            if behind:
                j = max(behind, key=lambda k: (x[k], k))
                d = x[i] - x[j] - length
                if d < gap_behind[i]:
                    follower[i], gap_behind[i] = j, d
    return leader, follower, gap, gap_behind


def hold_behind(x, leader, min_spacing):
    """No passing through: a follower's centre stays `min_spacing` behind its last leader's.

    Interpretation (docs/model.md D10): every vehicle is capped at once from the previous pass,
    repeated until nothing changes, so chains resolve front to back.
    """
    x = list(x)
    n = len(x)
    if all(j < 0 for j in leader):
        return x
    for _ in range(n):
        caps = [x[leader[i]] - min_spacing if leader[i] >= 0 else math.inf for i in range(n)]
        over = [i for i in range(n) if x[i] > caps[i]]
        if not over:
            break
        for i in over:
            x[i] = caps[i]
    return x


def quintic(elapsed: float, duration: float, width: float):
    """(offset, lateral speed, lateral acceleration) of eq. 28, zero end speeds and accelerations.

    The solution of eq. 27 with y0 = 0, y_f = width, zero derivatives: width * (10 s^3 - 15 s^4 +
    6 s^5), s = t / T (the closed form, not a linear solve).
    """
    if elapsed is None:
        return 0.0, 0.0, 0.0
    t = clip(elapsed, 0.0, duration)
    s = t / duration
    pos = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
    vel = (30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4) / duration
    acc = (60 * s - 180 * s ** 2 + 120 * s ** 3) / duration ** 2
    return pos * width, vel * width, acc * width


def steering(vx, ax, vy, ay, wheelbase):
    """Kinematic bicycle: delta = atan(L kappa), kappa the curvature of the planar path."""
    speed2 = vx * vx + vy * vy
    kappa = (vx * ay - vy * ax) / speed2 ** 1.5 if speed2 > 1e-12 else 0.0
    return math.atan(wheelbase * kappa)


def pearson(p: list[float], r: list[float]) -> float:
    """Two-pass Pearson correlation; 0 with fewer than 3 samples or a zero variance (docs/model.md D1)."""
    n = len(p)
    if n < 3:
        return 0.0
    mp = math.fsum(p) / n
    mr = math.fsum(r) / n
    spp = math.fsum((a - mp) ** 2 for a in p)
    srr = math.fsum((b - mr) ** 2 for b in r)
    spr = math.fsum((a - mp) * (b - mr) for a, b in zip(p, r, strict=True))
    if spp <= REL_TOL * n * max(mp * mp, 1e-300) or srr <= REL_TOL * n * max(mr * mr, 1e-300):
        return 0.0
    return clip(spr / math.sqrt(spp * srr), -1.0, 1.0)


def sigmoid(a: float, alpha: float, beta: float) -> float:
    """P_imitation = 1 / (1 + exp(-beta (A_causal - alpha))) (eq. 17)."""
    z = -beta * (a - alpha)
    if z > 700:
        return 0.0
    return 1.0 / (1.0 + math.exp(z))


def ttc(gap, v_follower, v_leader):
    """Eq. 30: gap / closing speed when closing, inf otherwise; 0 in contact; inf without leader."""
    if gap is None:
        return math.inf
    if gap <= 0:
        return 0.0
    closing = v_follower - v_leader
    return gap / closing if closing > 0 else math.inf


def ttc_signed(gap, v_follower, v_leader):
    """gap / (v_f - v_l) with its sign; inf at equal speeds; NaN without a leader; 0 in contact."""
    if gap is None:
        return math.nan
    if gap <= 0:
        return 0.0
    closing = v_follower - v_leader
    return gap / closing if closing != 0 else math.inf


def safety_reward(d: float, base: float) -> float:
    """Eq. 11 at the predicted gap d; 0 without a leader."""
    return base / max(d, 1.0) if math.isfinite(d) else 0.0


def efficiency_reward(v_i: float, v_avg: float, base: float) -> float:
    """Eq. 12; the ratio is 1 when v_avg = 0."""
    return base * (v_i / v_avg if v_avg > 0 else 1.0)


# ---------------------------------------------------------------- one run


TRAJ = ("lane", "target_lane", "x", "y", "v", "a", "vy", "ay", "steering", "gap", "ttc",
        "ttc_signed", "reward", "reward_safety", "reward_efficiency", "reward_cooperation",
        "reward_collision", "a_causal", "cum_reward", "causal_influence", "p_imitation", "kind",
        "in_collision", "changing_lane", "lane_changes")


@dataclass
class Run:
    """Everything recorded for one run: traj[name][step][vehicle], steps[name][step], summary."""

    traj: dict[str, list[list]] = field(default_factory=lambda: {k: [] for k in TRAJ})
    steps: dict[str, list] = field(default_factory=lambda: {
        k: [] for k in ("c_bar", "e_causal", "colliding_pairs", "collision_events")})
    summary: dict[str, float] = field(default_factory=dict)
    vehicle_events: list[int] = field(default_factory=list)  # collision events per vehicle


def simulate_run(config: Config, policy: str, seed: int, run: int) -> Run:
    """Simulate one run (global index `run`) of `policy` ('cegt' or 'egt') step by step."""
    if policy not in ("cegt", "egt"):
        raise ValueError(f"reference covers cegt and egt, not {policy!r}")
    veh, dyn, rw, cz, ev = (config.vehicles, config.dynamics, config.rewards, config.causal,
                            config.evolution)
    col, lc, w = config.collision, config.lane_change, config.road.lane_width
    n, length, dt = veh.n_vehicles, veh.length, dyn.dt
    # Reading: a look-ahead of whole steps follows dt; the contact distance is a centre distance
    # (d_safe) or a bumper gap (d_safe + length between centres).
    horizon = rw.safety_horizon_steps * dt if rw.safety_horizon_steps else rw.safety_horizon
    reach = col.d_safe + length if col.distance == "gap" else col.d_safe
    contact_steps = config.metrics.collision_count == "contact_steps"

    lane, x, v = initial_placement(config, seed, run)
    target = list(lane)
    desired = list(lane)
    for av, tl in zip(veh.lane_changers, veh.target_lanes, strict=True):
        desired[av - 1] = tl
    elapsed: list[float | None] = [None] * n  # None: not changing lanes
    n_changes = [0] * n
    prev_reward = [0.0] * n
    cum = [0.0] * n
    hist_p: list[list[float]] = [[] for _ in range(n)]
    hist_r: list[list[float]] = [[] for _ in range(n)]
    c_bar = 0.0
    influence = [0.0] * n  # C_i of the last step
    causal_sum = 0.0  # A_causal summed over steps and vehicles
    c_low = c_high = 0.0
    contact_before: set[tuple[int, int]] = set()
    total_sum = 0.0
    events_total = contact_total = 0
    out = Run(vehicle_events=[0] * n)

    def record(y, vy, ay, a, nb_leader, nb_gap, values):
        tr = out.traj
        tr["lane"].append(list(lane))
        tr["target_lane"].append(list(target))
        tr["x"].append(list(x))
        tr["y"].append(y)
        tr["v"].append(list(v))
        tr["a"].append(a)
        tr["vy"].append(vy)
        tr["ay"].append(ay)
        tr["steering"].append([steering(v[i], a[i], vy[i], ay[i], lc.wheelbase) for i in range(n)])
        gaps = [nb_gap[i] if nb_leader[i] >= 0 else None for i in range(n)]
        vl = [v[nb_leader[i]] if nb_leader[i] >= 0 else 0.0 for i in range(n)]
        tr["gap"].append([math.nan if g is None else g for g in gaps])
        tr["ttc"].append([ttc(gaps[i], v[i], vl[i]) for i in range(n)])
        tr["ttc_signed"].append([ttc_signed(gaps[i], v[i], vl[i]) for i in range(n)])
        tr["cum_reward"].append(list(cum))
        tr["changing_lane"].append([target[i] != lane[i] for i in range(n)])
        tr["lane_changes"].append(list(n_changes))
        for key, value in values.items():
            tr[key].append(value)

    # ---- step 0: the initial state, as recorded.
    leader, _, gap, _ = neighbours(x, lane, target, length)
    zeros = [0.0] * n
    record([lane[i] * w for i in range(n)], zeros, zeros, zeros, leader, gap, {
        "reward": zeros, "reward_safety": zeros, "reward_efficiency": zeros,
        "reward_cooperation": zeros, "reward_collision": zeros, "a_causal": zeros,
        "causal_influence": zeros, "p_imitation": [math.nan] * n, "kind": [INITIAL] * n,
        "in_collision": [False] * n})
    for key in out.steps:
        out.steps[key].append(0)

    for t in range(1, config.n_steps + 1):  # t: index of the state being produced
        # 1. Positions with the speeds of the last step (eq. 1), no passing through.
        x = [x[i] + v[i] * dt for i in range(n)]
        x = hold_behind(x, leader, col.min_spacing)
        # Lane changes advance; a finished one lands in its target lane.
        for i in range(n):
            if elapsed[i] is not None:
                elapsed[i] = elapsed[i] + dt
                if elapsed[i] >= lc.duration - 1e-9:
                    lane[i] = target[i]
                    elapsed[i] = None
        lat = [quintic(elapsed[i], lc.duration, (target[i] - lane[i]) * w) for i in range(n)]
        y = [lane[i] * w + lat[i][0] for i in range(n)]
        vy = [lat[i][1] for i in range(n)]
        ay = [lat[i][2] for i in range(n)]

        # 2. Leaders at the new positions.
        leader, follower, gap, _ = neighbours(x, lane, target, length)
        v_leader_now = [v[leader[i]] if leader[i] >= 0 else 0.0 for i in range(n)]

        # 3. Algorithm 1 for every vehicle.
        coop = [(n - 1) * rw.gamma * (-rw.lam * (c_low + (c_high - c_low)
                                                 * U(seed, run, t, i, Purpose.COOPERATION)))
                for i in range(n)]
        sum_v = 0.0
        for s in v:
            sum_v += s
        a_causal, p_imit, kind, v_target = [0.0] * n, [0.0] * n, [0] * n, [0.0] * n
        for i in range(n):
            if policy == "cegt":
                # eq. 16; reading R2: each vehicle's own C_i instead of the mean.
                own = influence[i] if cz.adjustment == "own" else c_bar
                a_causal[i] = cz.cm * N01(seed, run, t, i, Purpose.CAUSAL_NOISE) + own
                p_imit[i] = sigmoid(a_causal[i], cz.alpha, cz.beta)  # eq. 17
            else:
                a_causal[i], p_imit[i] = 0.0, ev.p_imitation
            if U(seed, run, t, i, Purpose.STRATEGY) < p_imit[i]:  # eq. 20
                kind[i] = IMITATION
                # The best previous-step reward within the vicinity, itself included; ties go to
                # itself, then to the lowest index (interpretation, docs/model.md D6-D7).
                best = i
                for j in range(n):
                    if abs(x[j] - x[i]) <= ev.vicinity and prev_reward[j] > prev_reward[best]:
                        best = j
                v_target[i] = v[best] + ev.sigma * N01(seed, run, t, i, Purpose.IMITATION_NOISE)
            else:
                kind[i] = MUTATION
                k_max = int(round(ev.trial_range / ev.trial_step))
                best_v, best_r, best_k = v[i], -math.inf, None
                for k in range(-k_max, k_max + 1):  # eq. 23, slowest first
                    trial = v[i] + k * ev.trial_step
                    if not dyn.v_min <= trial <= dyn.v_max:  # eq. 24
                        continue
                    d = gap[i] + (v_leader_now[i] - trial) * horizon
                    v_avg = (sum_v - v[i] + trial) / n
                    # Reading: Algorithm 1's r_temp has no penalty (penalty_in_trials false).
                    hit = rw.penalty_in_trials and d + length < reach
                    score = (safety_reward(d, rw.safety_base)
                             + efficiency_reward(trial, v_avg, rw.efficiency_base)
                             + (rw.collision_penalty if hit else 0.0)
                             + (coop[i] + a_causal[i]))
                    # Strictly better wins; on a tie the trial closer to v (the slower already
                    # holds at equal distance, being visited first).
                    if score > best_r or (score == best_r and abs(k) < abs(best_k)):
                        best_v, best_r, best_k = trial, score, k
                v_target[i] = best_v

        # Eq. 2 within the acceleration and speed bounds.
        v_old = v
        v_new = []
        for i in range(n):
            acc = clip((v_target[i] - v_old[i]) / dt, dyn.a_min, dyn.a_max)
            v_new.append(clip(v_old[i] + acc * dt, dyn.v_min, dyn.v_max))

        # 4. Collisions (eq. 32), every pair tested.
        pairs = []
        for i in range(n):
            for j in range(i + 1, n):
                if abs(x[i] - x[j]) < reach and abs(y[i] - y[j]) < col.lateral_threshold:
                    back, front = (i, j) if (x[i], i) < (x[j], j) else (j, i)
                    # Reading: only a vehicle and the one directly ahead (d_i,i+1 of eq. 15).
                    if col.pairs == "consecutive" and not (
                            leader[back] == front or follower[front] == back
                            or leader[front] == back or follower[back] == front):
                        continue
                    pairs.append((back, front))
        v = list(v_new)
        for back, front in pairs:  # Algorithm 2's handling, from the speeds before it
            v[back] = min(v[back], min(v_new[back], v_new[front]) * col.slowdown)
            v[front] = min(v[front], v_new[front] * col.slowdown)
        v = [max(s, dyn.v_min) for s in v]  # the speed bounds hold after the handling too
        in_pairs = [0] * n
        for back, front in pairs:
            in_pairs[back] += 1
            in_pairs[front] += 1
        contact_now = {(min(p), max(p)) for p in pairs}
        fresh = contact_now - contact_before  # one event per entry into contact
        events = len(fresh)
        # Reading: the collision columns count steps in contact (eq. 15, 31) instead of events.
        for pair in (pairs if contact_steps else fresh):
            for i in pair:
                out.vehicle_events[i] += 1
        contact_before = contact_now
        events_total += events
        contact_total += len(pairs)

        # 5. The realised step reward (eq. 10-15) at the applied speeds.
        v_mean = sum(v) / n
        r_safe, r_eff, r_col, reward = [], [], [], []
        for i in range(n):
            vl = v[leader[i]] if leader[i] >= 0 else 0.0
            d = gap[i] + (vl - v[i]) * horizon
            r_safe.append(safety_reward(d, rw.safety_base))
            r_eff.append(efficiency_reward(v[i], v_mean, rw.efficiency_base))
            r_col.append(rw.collision_penalty * in_pairs[i])
            reward.append(r_safe[i] + r_eff[i] + coop[i] + a_causal[i] + r_col[i])
        cum = [cum[i] + reward[i] for i in range(n)]
        causal_sum += math.fsum(a_causal)

        # The causal module (eq. 5-6): history of (x, r_s) up to this step, two passes.
        influence = []
        for i in range(n):
            # Readings R5 (positions p(k)/k) and R3 (the cumulative reward).
            hist_p[i].append(x[i] / t if cz.positions == "per_step" else x[i])
            hist_r[i].append(cum[i] if cz.reward_history == "cumulative" else reward[i])
            lo = 0 if cz.window == 0 else max(0, len(hist_p[i]) - cz.window)
            influence.append(cz.w_c * pearson(hist_p[i][lo:], hist_r[i][lo:]))
        c_bar = sum(influence) / n
        mean_before = total_sum / (t - 1) if t > 1 else 0.0
        numer = sum(reward) / n * (cz.cm + c_bar)
        e_causal = numer / mean_before if mean_before != 0 else 0.0  # eq. 3-4
        total_sum += sum(reward)
        c_low = len(pairs) if t == 1 else min(c_low, len(pairs))  # eq. 15
        c_high = len(pairs) if t == 1 else max(c_high, len(pairs))

        # 6. Lane-change starts (docs/model.md, step 8): gaps in the target lane at the new positions.
        starts = []
        for i in range(n):
            u = U(seed, run, t, i, Purpose.LANE_CHANGE)
            if desired[i] == lane[i] or target[i] != lane[i] or not u < lc.probability:
                continue
            to = lane[i] + (1 if desired[i] > lane[i] else -1)
            others = [j for j in range(n) if j != i and to in occupies(j, lane, target)]
            ahead = [x[j] for j in others if x[j] >= x[i]]
            behind = [x[j] for j in others if x[j] < x[i]]
            gap_ahead = min(ahead) - x[i] - length if ahead else math.inf
            gap_behind = x[i] - max(behind) - length if behind else math.inf
            need = max(col.d_safe, lc.time_gap * v[i])
            if gap_ahead >= need and gap_behind >= need:
                starts.append((i, to))
        for i, to in starts:
            target[i] = to
            elapsed[i] = 0.0
            n_changes[i] += 1

        record(y, vy, ay, [(v[i] - v_old[i]) / dt for i in range(n)], leader, gap, {
            "reward": reward, "reward_safety": r_safe, "reward_efficiency": r_eff,
            "reward_cooperation": coop, "reward_collision": r_col, "a_causal": a_causal,
            "causal_influence": influence, "p_imitation": p_imit, "kind": kind,
            "in_collision": [c > 0 for c in in_pairs]})
        out.steps["c_bar"].append(c_bar)
        out.steps["e_causal"].append(e_causal)
        out.steps["colliding_pairs"].append(len(pairs))
        out.steps["collision_events"].append(events)
        prev_reward = reward

    out.summary = summarise(out, config, contact_total if contact_steps else events_total,
                            contact_total)
    out.summary["total_reward_no_causal"] = out.summary["total_reward"] - causal_sum
    return out


def summarise(out: Run, config: Config, events: int, contact: int) -> dict[str, float]:
    """Per-run metrics over steps 1..T (docs/model.md D16)."""
    tr, dt, threshold = out.traj, config.dynamics.dt, config.metrics.ttc_threshold
    after = range(1, len(tr["x"]))
    gaps = [g for s in after for g in tr["gap"][s] if not math.isnan(g)]
    ttcs = [t for s in after for t in tr["ttc"][s]]
    speeds = [v for s in after for v in tr["v"][s]]
    kinds = [k for s in after for k in tr["kind"][s]]
    evolutionary = sum(k in (IMITATION, MUTATION) for k in kinds)
    return {
        "collisions": events,
        "contact_steps": contact,
        "min_gap": min(gaps) if gaps else math.nan,
        "min_ttc": min(ttcs),
        "time_ttc_below_4s": sum(any(t < threshold for t in tr["ttc"][s]) for s in after) * dt,
        "pair_time_ttc_below_4s": sum(t < threshold for t in ttcs) * dt,
        "mean_speed": sum(speeds) / len(speeds),
        "total_reward": sum(tr["cum_reward"][-1]),
        "lane_changes": sum(tr["lane_changes"][-1]),
        "imitation_share": (sum(k == IMITATION for k in kinds) / evolutionary if evolutionary
                            else math.nan),
    }
