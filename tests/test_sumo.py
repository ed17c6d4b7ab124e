"""The SUMO bridge: SUMO's kinematics and verdicts against the engine's, and `cegt sumo` end to end.

Skipped (with the reason) when the extra `cegt[sumo]` is not installed; set CEGT_REQUIRE_SUMO=1
(as CI does where the extra is installed) to make a missing SUMO a failure instead. The CLI's
"SUMO is not installed" path is tested without SUMO.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pytest

import cegt
from cegt import dynamics, metrics, sumo
from cegt.api import resolve_config
from cegt.cli import main
from cegt.policies.base import Decision, DecisionKind
from cegt.road import neighbours
from cegt.simulate import simulate_batch

HAVE_SUMO = sumo.available()
needs_sumo = pytest.mark.skipif(
    not HAVE_SUMO and os.environ.get("CEGT_REQUIRE_SUMO") != "1" and not os.environ.get("CI"),
    reason='SUMO extra not installed (libsumo / eclipse-sumo not importable): '
           'pip install "cegt[sumo]"')

POSITION_TOLERANCE = 0.05  # m, engine vs SUMO positions over 10 s at dt = 0.1 s (the bound)
TTC_TOLERANCE = 1e-4  # s; SUMO writes TTC with 6 decimals (--precision 6), ours is exact


@dataclass(frozen=True)
class PiecewiseSpeeds:
    """A scripted driver: random target speeds held for `hold` s, within [v_lo, v_hi].

    The targets depend only on (run, step), never on the state, so the engine alone and the
    engine inside SUMO are commanded the same profiles.
    """

    config: object
    seed: int = 11
    hold: float = 1.0
    v_lo: float = 0.0
    v_hi: float = 30.0
    name: str = "piecewise"

    def decide(self, obs, draws) -> Decision:
        b, n = obs.shape
        dt = self.config.dynamics.dt
        segment = int(draws.step * dt / self.hold)
        rows = []
        for run in draws._run[:, 0].tolist():
            rng = np.random.default_rng([self.seed, run, segment])
            rows.append(rng.uniform(self.v_lo, self.v_hi, n))
        return Decision(target_speed=np.array(rows), kind=np.full((b, n), DecisionKind.MUTATION,
                                                                   np.int8),
                        a_causal=np.zeros((b, n)), p_imitation=np.full((b, n), np.nan))


def _bridge_batch(config, policy, tmp_path, ssm=False, ssm_threshold=None, name="piecewise",
                  compiled=True):
    from cegt.sumo.bridge import Options, Timing, load_libsumo, run_batch

    ls, home = load_libsumo()
    options = Options(ssm=ssm, ssm_threshold=ssm_threshold, compiled=compiled)
    runs = np.arange(config.run.runs)
    batch, columns, _ = run_batch(ls, home, config, name, policy, runs, tmp_path / name, options,
                                  Timing())
    return batch, columns, tmp_path / name


# ---------------------------------------------------------------- (1) the engines agree


@needs_sumo
@pytest.mark.parametrize("scenario", ["case1", "case2"])
def test_sumo_kinematics_match_the_engine(tmp_path, scenario):
    """Same commanded piecewise speeds: SUMO's positions equal eq. 1's within 0.05 m over 10 s."""
    config = resolve_config(scenario, runs=3, seed=4, duration=10.0)
    assert config.dynamics.dt == 0.1
    policy = PiecewiseSpeeds(config)
    alone = simulate_batch(config, policy, config.run.seed, np.arange(3))
    inside, columns, _ = _bridge_batch(config, policy, tmp_path)
    x_err = np.abs(alone.trajectories["x"] - inside.trajectories["x"]).max()
    y_err = np.abs(alone.trajectories["y"] - inside.trajectories["y"]).max()
    assert x_err < POSITION_TOLERANCE and y_err < POSITION_TOLERANCE
    # SUMO's own positions against eq. 1 from the state before each step, and its lateral
    # positions against the quintic path (both are rounding-level: the schemes are aligned).
    assert columns["sumo_max_position_error"].max() < 1e-6
    assert columns["sumo_max_lateral_error"].max() < 1e-6
    np.testing.assert_array_equal(alone.trajectories["v"], inside.trajectories["v"])
    if scenario == "case2":
        assert inside.trajectories["changing_lane"].any()  # the quintic path was exercised


@needs_sumo
def test_single_lane_edges_give_the_same_runs(tmp_path, monkeypatch):
    """Without lane changers an engine policy drives on one single-lane edge per lane, so SUMO's
    lane changer has nothing to examine; positions and SUMO's collision verdicts equal those on
    one multi-lane edge per road."""
    from cegt.sumo import bridge

    config = resolve_config("highway", runs=2, seed=1, duration=3.0,
                            overrides=["vehicles.n_vehicles=40", "vehicles.density=120"])
    policy = PiecewiseSpeeds(config, hold=0.5)
    split, split_columns, folder = _bridge_batch(config, policy, tmp_path / "split")
    assert '<edge id="road1_2"' in (folder / "net.net.xml").read_text()
    monkeypatch.setattr(bridge, "single_lane_edges", lambda *args: False)
    whole, whole_columns, folder = _bridge_batch(config, policy, tmp_path / "whole")
    assert '<edge id="road1_2"' not in (folder / "net.net.xml").read_text()
    np.testing.assert_allclose(split.trajectories["x"], whole.trajectories["x"], rtol=0, atol=1e-9)
    assert split_columns["sumo_collisions"].sum() > 0  # SUMO's judge had work on both roads
    for key in ("sumo_collisions", "sumo_collision_events", "sumo_contact_steps"):
        np.testing.assert_array_equal(split_columns[key], whole_columns[key])
    assert split_columns["sumo_max_lateral_error"].max() < 1e-6


def _same_batches(a, b):
    """Two BatchResults equal to the bit (NaN where NaN), every table and summary."""
    for part in ("trajectories", "steps", "run_summary", "vehicle_summary"):
        mine, theirs = getattr(a, part), getattr(b, part)
        assert sorted(mine) == sorted(theirs), part
        for key in mine:
            np.testing.assert_array_equal(mine[key], theirs[key], err_msg=f"{part}.{key}")


@needs_sumo
@pytest.mark.parametrize("scenario, name, overrides", [
    ("case1", "cegt", []),
    ("case2", "cegt", ["lane_change.probability=1.0", "lane_change.time_gap=0"]),
    ("case2", "idm", []),
    ("case2", "piecewise", ["lane_change.probability=1.0", "lane_change.time_gap=0"]),
    ("case2", "sumo-krauss", []),
])
def test_compiled_bridge_equals_the_numpy_bridge(tmp_path, monkeypatch, scenario, name,
                                                 overrides):
    """SUMO moving the vehicles, the engine's compiled phases (positions given, fused.Move) do the
    rest of each step bit for bit as its numpy step (simulate.step with `advance`) does: every
    table, SUMO's verdicts and its kinematic checks; lane changes through moveToXY included, and
    SUMO's own drivers (an outside driver whose lanes SUMO sets)."""
    from cegt import fused
    from cegt.policies import make_policy
    from cegt.sumo import bridge

    config = resolve_config(scenario, runs=1 if name.startswith("sumo-") else 3, seed=6,
                            duration=6.0, overrides=overrides)
    policy = (None if name.startswith("sumo-") else
              PiecewiseSpeeds(config, hold=1.5) if name == "piecewise" else
              make_policy(name, config))
    calls = {"advance": 0, "move": 0}
    for hook in calls:
        original = getattr(bridge.Session, hook)

        def counted(self, *args, hook=hook, original=original):
            calls[hook] += 1
            return original(self, *args)
        monkeypatch.setattr(bridge.Session, hook, counted)
    numpy_batch, numpy_columns, _ = _bridge_batch(config, policy, tmp_path / "numpy", name=name,
                                                  compiled=False)
    # The numpy step calls `advance`, which moves through `move`, every step.
    assert calls == {"advance": config.n_steps, "move": config.n_steps}
    compiled_batch, compiled_columns, _ = _bridge_batch(config, policy, tmp_path / "fused",
                                                        name=name)
    assert calls == {"advance": config.n_steps, "move": 2 * config.n_steps}  # no `advance`
    driver = bridge.SumoDriver(name) if policy is None else policy
    assert fused.supports(config, driver, lambda s: s, lambda *a: None)
    _same_batches(numpy_batch, compiled_batch)
    assert sorted(numpy_columns) == sorted(compiled_columns)
    for key, value in numpy_columns.items():
        np.testing.assert_array_equal(value, compiled_columns[key], err_msg=key)
    if "lane_change.probability=1.0" in overrides:
        assert compiled_batch.trajectories["changing_lane"].any()  # moveToXY was exercised
    if policy is None:
        assert (compiled_batch.trajectories["lane_changes"][-1] > 0).any()  # SUMO's own changes
    else:
        assert numpy_columns["sumo_max_position_error"].max() < 1e-6


# ---------------------------------------------------------------- (2) the judges agree


def _our_events(traj, config):
    """(run row, step, pair) of every collision event on the recorded trajectories (eq. 32)."""
    x, y = traj["x"], traj["y"]
    n = x.shape[2]
    keys = np.zeros(0, np.int64)
    events, contacts = set(), set()
    for k in range(1, x.shape[0]):
        pairs = dynamics.detect_collisions(x[k], y[k], config.collision.d_safe,
                                           config.collision.lateral_threshold)
        fresh, keys = dynamics.new_events(pairs, keys, n)
        for r, f, ld in zip(fresh.run, fresh.follower, fresh.leader, strict=True):
            events.add((int(r), k, min(f, ld), max(f, ld)))
        for r, f, ld in zip(pairs.run, pairs.follower, pairs.leader, strict=True):
            contacts.add((int(r), k, min(f, ld), max(f, ld)))
    return events, contacts


def _sumo_events(folder, dt):
    from cegt.sumo.outputs import collisions

    return {(c.row, int(round(c.time / dt)), min(c.collider, c.victim), max(c.collider, c.victim))
            for c in collisions(folder / "collisions.xml")}


@needs_sumo
def test_sumo_collisions_equal_ours_on_one_lane(tmp_path):
    """Case 1 with a reckless driver: SUMO's collision events are ours, event for event."""
    config = resolve_config("case1", runs=4, seed=2, duration=10.0)
    batch, columns, folder = _bridge_batch(config, PiecewiseSpeeds(config, hold=1.5), tmp_path)
    ours, _ = _our_events(batch.trajectories, config)
    theirs = _sumo_events(folder, config.dynamics.dt)
    assert len(ours) >= 3, "the scripted driver should collide"
    assert theirs == ours
    np.testing.assert_array_equal(columns["sumo_collisions"], batch.run_summary["collisions"])
    np.testing.assert_array_equal(columns["sumo_collision_events"],
                                  batch.run_summary["collisions"])
    np.testing.assert_array_equal(columns["sumo_contact_steps"],
                                  batch.run_summary["contact_steps"])


@needs_sumo
def test_sumo_collisions_are_a_subset_of_ours_with_lane_changes(tmp_path):
    """Two lanes: SUMO's judge is physical (same SUMO lane, i.e. |dy| below half a lane width
    plus the other's offset), ours counts |dy| < lane width (the paper's eq. 32), so every SUMO
    collision is one of ours in contact at that step, never the reverse."""
    config = resolve_config("case2", runs=4, seed=3, duration=10.0,
                            overrides=["lane_change.probability=1.0", "lane_change.time_gap=0"])
    batch, _, folder = _bridge_batch(config, PiecewiseSpeeds(config, hold=1.5), tmp_path)
    _, contacts = _our_events(batch.trajectories, config)
    theirs = _sumo_events(folder, config.dynamics.dt)
    assert theirs and theirs <= contacts


@needs_sumo
def test_sumo_ssm_ttc_equals_ours(tmp_path):
    """SUMO's SSM TTC against metrics.ttc on SUMO's own state (its positions and the speeds it
    reports at that instant, which are the speeds it moved with, v(t - dt) in the engine's
    terms), for every following pair where both are defined."""
    from cegt.sumo.outputs import ssm_ttc

    config = resolve_config("case1", runs=3, seed=5, duration=6.0)
    batch, _, folder = _bridge_batch(config, PiecewiseSpeeds(config, v_lo=5.0), tmp_path,
                                     ssm=True, ssm_threshold=1e6)
    x, v = batch.trajectories["x"], batch.trajectories["v"]
    sample = ssm_ttc(folder / "ssm.xml")
    dt = config.dynamics.dt
    theirs = {(int(r), int(round(t / dt)), int(f), int(ld)): value for t, r, f, ld, value in
              zip(sample.time, sample.row, sample.follower, sample.leader, sample.ttc,
                  strict=True)}
    compared = 0
    for k in range(1, x.shape[0]):
        nb = neighbours(x[k], batch.trajectories["lane"][k], batch.trajectories["target_lane"][k],
                        config.vehicles.length)
        v_sumo = v[k - 1]  # SUMO's speed at label k: the one it moved with from k - 1
        has = nb.leader >= 0
        v_lead = np.take_along_axis(v_sumo, np.maximum(nb.leader, 0), axis=1)
        ours = metrics.ttc(np.where(has, nb.gap, np.nan), v_sumo, v_lead)
        for r, i in zip(*np.nonzero(has & np.isfinite(ours) & (nb.gap > 0)
                                    & (nb.gap < 40.0)), strict=True):
            key = (int(r), k, int(i), int(nb.leader[r, i]))
            assert key in theirs, f"SSM has no TTC for {key} (ours {ours[r, i]:.4f})"
            assert abs(theirs[key] - ours[r, i]) < TTC_TOLERANCE
            compared += 1
    assert compared > 50
    # Every SSM value of an immediate leader is one of ours (where ours is defined).
    for (r, k, i, ld), value in theirs.items():
        if k == 0:
            continue
        nb_gap = x[k][r, ld] - x[k][r, i] - config.vehicles.length
        if nb_gap > 0 and v[k - 1][r, i] > v[k - 1][r, ld]:
            expected = nb_gap / (v[k - 1][r, i] - v[k - 1][r, ld])
            assert abs(value - expected) < TTC_TOLERANCE


# ---------------------------------------------------------------- (3) every policy runs in SUMO


@needs_sumo
@pytest.mark.parametrize("scenario", ["case1", "case2"])
def test_every_policy_runs_in_sumo(tmp_path, scenario):
    from cegt.sumo.bridge import policy_names

    names = policy_names()
    assert {"cegt", "egt", "sumo-krauss", "sumo-idm"} <= set(names)
    out = tmp_path / scenario
    rc = main(["sumo", "--scenario", scenario, "--policy", ",".join(names), "--runs", "2",
               "--seed", "1", "--duration", "3", "--out", str(out), "--quiet"])
    assert rc == 0
    results = cegt.load_results(out)  # checks every file, SUMO's included, against the manifest
    runs = results.runs
    assert list(runs.policy.astype(str).unique()) == list(names)
    assert len(runs) == 2 * len(names)
    assert len(results.trajectories) == len(names) * 2 * 31 * 4
    for col in ("sumo_collisions", "sumo_contact_steps", "sumo_min_ttc",
                "sumo_time_ttc_below_4s", "sumo_max_position_error"):
        assert col in runs.columns
    engine = ~runs.policy.astype(str).str.startswith("sumo-")
    assert (runs.sumo_max_position_error[engine] < 1e-6).all()
    for name in names:
        # SUMO's drivers run each run in its own simulation (their randomness is per run).
        folders = [out / "sumo" / name / f"run{r}" for r in range(2)] \
            if name.startswith("sumo-") else [out / "sumo" / name]
        for folder in folders:
            for f in ("net.net.xml", "routes.rou.xml", "collisions.xml", "ssm.xml",
                      "nodes.nod.xml", "edges.edg.xml", "sumo.log"):
                assert (folder / f).is_file(), (name, f)
    # SUMO's drivers: speeds are SUMO's, never above the lane's limit.
    driven = results.trajectories[results.trajectories.policy.astype(str).str.startswith("sumo-")]
    assert driven.v.max() <= results.config.dynamics.v_max + 1e-9
    after = driven[driven.step > 0].decision.astype(str)
    assert (after == "external").all()
    assert (driven[driven.step == 0].decision.astype(str) == "initial").all()


@needs_sumo
def test_batches_give_the_same_engine_runs(tmp_path):
    """Runs cut into several SUMO simulations give the same tables as one simulation."""
    a, b = tmp_path / "a", tmp_path / "b"
    for out, extra in ((a, []), (b, ["--batch-size", "2"])):
        assert main(["sumo", "--scenario", "case2", "--policy", "cegt,sumo-krauss", "--runs", "3",
                     "--duration", "2", "--out", str(out), "--quiet", "--no-ssm", *extra]) == 0
    ra, rb = cegt.load_results(a), cegt.load_results(b)
    pd.testing.assert_frame_equal(ra.trajectories, rb.trajectories, check_exact=True)
    assert (b / "sumo" / "cegt" / "batch1" / "net.net.xml").is_file()


@needs_sumo
def test_pyarrow_and_libsumo_share_a_process(tmp_path):
    """libsumo ships its own libarrow (23) beside pyarrow (26): SUMO writes Parquet in-process
    and pyarrow writes and reads Parquet after it, in both directions."""
    import pyarrow.parquet as pq

    from cegt.state import initial_state
    from cegt.sumo.bridge import Options, load_libsumo, sumo_command
    from cegt.sumo.network import build_network, layout, vehicle_ids, write_routes

    ls, home = load_libsumo()
    config = resolve_config("case1", runs=1, duration=1.0)
    s0 = initial_state(config, 0, np.arange(1))
    lay = layout(config, s0.x)
    net = build_network(config, lay, tmp_path, home)
    routes = write_routes(config, lay, vehicle_ids(1, 4), s0.x, s0.v, s0.lane, "sumo-krauss",
                          tmp_path)
    cmd = sumo_command(home, net, routes, tmp_path, config, Options(ssm=False))
    ls.start(cmd + ["--fcd-output", str(tmp_path / "fcd.parquet")])
    try:
        for _ in range(10):
            ls.simulationStep()
    finally:
        ls.close()
    fcd = pq.read_table(tmp_path / "fcd.parquet")
    assert fcd.num_rows == 40
    frame = pd.DataFrame({"a": np.arange(100), "b": pd.Categorical(["x", "y"] * 50)})
    frame.to_parquet(tmp_path / "t.parquet")
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "t.parquet"), frame)


# ---------------------------------------------------------------- errors


def test_cli_says_how_to_install_sumo(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sumo, "available", lambda: False)
    rc = main(["sumo", "--scenario", "case1", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2
    assert 'pip install "cegt[sumo]"' in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@needs_sumo
@pytest.mark.parametrize("argv, code, text", [
    (["--policy", "warp-drive"], 2, "--policy warp-drive: unknown"),
    (["--set", "road.periodic=true"], 2, "road.periodic = true"),
    (["--ssm-range", "0"], 2, "--ssm-range 0"),
    (["--set", "dynamics.dt=0.0333"], 2, "whole number of milliseconds"),
    (["--policy", "sumo-idm", "--set", "idm.time_headway=0"], 1, "SUMO did not start: Invalid"),
])
def test_cli_errors_are_one_line(tmp_path, capsys, argv, code, text):
    rc = main(["sumo", "--runs", "1", "--duration", "1", "--out", str(tmp_path / "o"), "--quiet",
               *argv])
    err = capsys.readouterr().err
    assert rc == code
    assert text in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


@needs_sumo
def test_a_vehicle_leaving_sumo_is_one_message(tmp_path, monkeypatch):
    """A vehicle that reaches the end of its road leaves SUMO; the next call naming it fails, and
    the bridge says which vehicle left instead of showing libsumo's exception."""
    from cegt.sumo import bridge

    move, steps = bridge.Session._move, []

    def removing(self, *arrays):
        steps.append(len(steps))
        if len(steps) == 3:
            self.ls.vehicle.remove(self.ids[1])
        return move(self, *arrays)
    monkeypatch.setattr(bridge.Session, "_move", removing)
    config = resolve_config("case1", runs=2, duration=1.0)
    with pytest.raises(sumo.SumoError, match=r"1 vehicle\(s\) left SUMO's road \(e.g. r0.2\)"):
        _bridge_batch(config, PiecewiseSpeeds(config), tmp_path)


def _network_body(path):
    """A network file without netconvert's header comment (it names the options and the date)."""
    text = path.read_text()
    return text[text.index("-->") + 3:]


@needs_sumo
def test_networks_built_side_by_side_are_those_built_alone(tmp_path):
    """SUMO's drivers' roads, one per run, built together (netconverts side by side, no XML
    validation) are the networks netconvert builds for each alone with validation on; a road met
    again is copied."""
    import subprocess
    from pathlib import Path

    from cegt.state import initial_state
    from cegt.sumo.bridge import load_libsumo
    from cegt.sumo.network import build_networks, layout, write_plain

    _, home = load_libsumo()
    config = resolve_config("case2", runs=3, seed=2)
    roads = [layout(config, initial_state(config, 2, np.array([r])).x) for r in range(3)]
    jobs = [(lay, tmp_path / f"run{r}") for r, lay in enumerate(roads)] + [(roads[0],
                                                                           tmp_path / "again")]
    built = {}
    nets = build_networks(config, jobs, home, built, workers=2)
    assert len(built) == 3 and _network_body(nets[3]) == _network_body(nets[0])
    for r, lay in enumerate(roads):
        alone = tmp_path / f"alone{r}"
        alone.mkdir()
        nodes, edges = write_plain(lay, alone, config.dynamics.v_max)
        subprocess.run([str(Path(home) / "bin" / "netconvert"), "--node-files", str(nodes),
                        "--edge-files", str(edges), "--output-file", str(alone / "net.net.xml"),
                        "--offset.disable-normalization", "true", "--no-turnarounds", "true",
                        "--precision", "6", "--no-warnings", "true"], check=True,
                       capture_output=True, env=dict(os.environ, SUMO_HOME=home))
        assert _network_body(nets[r]) == _network_body(alone / "net.net.xml")
    assert len({_network_body(n) for n in nets[:3]}) == 3  # each run has its own road


@needs_sumo
def test_netconvert_failure_is_one_message(tmp_path):
    from cegt.sumo.bridge import load_libsumo
    from cegt.sumo.network import Layout, build_network

    _, home = load_libsumo()
    config = resolve_config("case1")
    bad = Layout(n_lanes=0, lane_width=3.5, x_start=(0.0,), x_end=(100.0,), pitch=60.0)
    with pytest.raises(sumo.SumoError, match="netconvert failed .*at least one lane"):
        build_network(config, bad, tmp_path, home)
