"""Command line: `cegt simulate`, `cegt sumo`, `cegt scenarios`, `cegt config`, and the reproduction
commands.

Every input error is one line naming the field, the value and what is allowed, with exit code 2 and
nothing written.
"""

from __future__ import annotations

import _thread
import argparse
import os
import sys
import threading
import time
from pathlib import Path

from . import __version__

EXIT_USAGE = 2


class UsageError(Exception):
    """A bad command-line input (reported in one line, exit code 2)."""


class _Parser(argparse.ArgumentParser):
    """argparse, but a bad argument is one line (no usage block), exit code 2."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cegt", description="Causal evolutionary game theory for "
                "autonomous-vehicle interactions, and the reproduction of its paper.")
    p.add_argument("--version", action="version", version=f"cegt {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("simulate", help="run policies on a scenario and write a results folder")
    s.add_argument("--scenario", default="case1",
                   help="preset (`cegt scenarios`: case1, case2, their -literal, -paper and "
                        "-calibrated variants, highway, ring) or PATH.toml")
    s.add_argument("--policy", default=None,
                   help="policy or comma list: cegt,egt,nash,stackelberg,idm, a driver of your "
                        "own as package.module:Factory or an entry point of group cegt.policies "
                        "(docs/policies.md) (default: the configuration's run.policies)")
    s.add_argument("--runs", type=int, default=None, help="Monte-Carlo runs (default 10)")
    s.add_argument("--seed", type=int, default=None, help="seed (default 0)")
    s.add_argument("--duration", type=float, default=None, help="simulated seconds (default 10)")
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a configuration field, e.g. --set dynamics.dt=0.05 (repeatable)")
    s.add_argument("--batch-size", type=int, default=None, help="runs simulated together")
    keep = s.add_mutually_exclusive_group()
    keep.add_argument("--record-every", type=int, default=None, metavar="K",
                      help="keep the trajectories of every K-th step (steps 0, K, 2K, ...; "
                           "the summaries still use every step); same as --set run.record_every=K")
    keep.add_argument("--summary-only", action="store_true",
                      help="keep no trajectories, only the per-run, per-vehicle and per-step tables")
    s.add_argument("--out", required=True, help="results folder to write (trajectories are "
                                                   "streamed to it in row groups)")
    s.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    _scene_arguments(s)

    so = sub.add_parser("sumo", help="run policies inside SUMO (needs the extra cegt[sumo]) and "
                        "let SUMO judge collisions and TTC")
    so.add_argument("--scenario", default="case1",
                    help="preset (case1, case2, case1-paper, case2-paper, highway) or PATH.toml")
    so.add_argument("--policy", default="cegt",
                    help="policy or comma list: the engine's (cegt,egt,nash,stackelberg,idm, "
                         "package.module:Factory or an entry point, docs/policies.md) or SUMO's "
                         "own drivers (sumo-krauss, sumo-idm); default cegt")
    so.add_argument("--runs", type=int, default=None, help="Monte-Carlo runs (default 10)")
    so.add_argument("--seed", type=int, default=None, help="seed (default 0)")
    so.add_argument("--duration", type=float, default=None, help="simulated seconds (default 10)")
    so.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a configuration field, e.g. --set vehicles.n_vehicles=1000")
    so.add_argument("--batch-size", type=int, default=None,
                    help="runs per SUMO simulation (default: all runs in one)")
    so.add_argument("--no-ssm", action="store_true",
                    help="no SSM device (SUMO's TTC is not measured; much faster on large roads)")
    so.add_argument("--ssm-range", type=float, default=50.0,
                    help="SSM detection range in m (default 50, SUMO's default)")
    so.add_argument("--out", required=True, help="results folder to write")
    so.add_argument("--quiet", action="store_true", help="no progress bar or summary")

    pp = sub.add_parser("paper", help="reproduce every experiment and figure of the paper")
    pp.add_argument("--out", default="results", help="output folder (default: results)")
    pp.add_argument("--runs-collisions", type=int, default=100,
                    help="runs per experiment for collision counts (default 100)")
    pp.add_argument("--runs-curves", type=int, default=10,
                    help="runs shown in the curves (the first of the same runs, default 10)")
    pp.add_argument("--runs-sumo", type=int, default=10, help="runs per policy and case inside SUMO, "
                    "the first of the same runs (default 10; 0: none; needs the extra cegt[sumo])")
    pp.add_argument("--workers", type=int, default=1, help="local processes (default 1)")
    pp.add_argument("--draw-workers", type=int, default=None, metavar="N",
                    help="processes drawing the figures (default: one per core; 1: in "
                         "this process)")
    pp.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="a Dask scheduler address, or 'local' for a LocalCluster of --workers "
                         "processes (extra cegt[distributed])")
    pp.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    pp.add_argument("--quick", action="store_true",
                    help="a fast check: 4 s of simulated time instead of 10")
    pp.add_argument("--preset", default="default", metavar="NAME",
                    help="case presets: default (case1, case2) or NAME for case1-NAME, case2-NAME, "
                         "e.g. literal (every equation as written), calibrated (from `cegt "
                         "calibrate`) or paper (one-step look-ahead, unbounded acceleration)")
    pp.add_argument("--beside", action="append", default=None, metavar="DIR",
                    help="another `cegt paper` folder whose reproduction table is shown beside "
                         "this one (comparison.csv|md and a report section); repeat for more")
    pp.add_argument("--quiet", action="store_true", help="no progress bars")

    se = sub.add_parser("sensitivity", help="sweep one configuration field (or a grid of two) "
                        "on common initial states; tables and figures per point and policy")
    se.add_argument("--param", action="append", default=[], required=True,
                    metavar="NAME=LOW:HIGH[:STEPS[:log]]",
                    help="field to sweep, e.g. rewards.safety_base=-300:300:7 or "
                         "causal.cm=0.01:1:5:log (STEPS default 5); twice for a two-parameter grid")
    se.add_argument("--policy", default="cegt,egt,nash,stackelberg",
                    help="policies, comma list, built-in or your own (docs/policies.md) "
                         "(default cegt,egt,nash,stackelberg)")
    se.add_argument("--scenario", default="case1,case2",
                    help="scenarios, comma list of presets or PATH.toml (default case1,case2)")
    se.add_argument("--runs", type=int, default=100, help="runs per point (default 100)")
    se.add_argument("--seed", type=int, default=0, help="seed (default 0), the same at every point")
    se.add_argument("--duration", type=float, default=None, help="simulated seconds (default 10)")
    se.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="a fixed override applied at every point (repeatable)")
    se.add_argument("--workers", type=int, default=1, help="local processes (default 1)")
    se.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="a Dask scheduler address, or 'local' (extra cegt[distributed])")
    se.add_argument("--out", required=True, help="output folder; rerun to resume")
    se.add_argument("--quiet", action="store_true", help="no progress output")

    ca = sub.add_parser("calibrate", help="search the unpublished constants for the region where "
                        "CEGT behaves as the paper reports (only CEGT is simulated)")
    ca.add_argument("--out", required=True, help="output folder; rerun to resume")
    ca.add_argument("--budget", type=int, default=300,
                    help="evaluations of the objective (default 300)")
    ca.add_argument("--runs", type=int, default=100, help="runs per case per evaluation "
                    "(default 100)")
    ca.add_argument("--seed", type=int, default=0,
                    help="seed of the simulations and of the Latin hypercube (default 0)")
    ca.add_argument("--duration", type=float, default=None, help="simulated seconds (default 10)")
    ca.add_argument("--objective", default="cegt", choices=("cegt", "gaps"),
                    help="cegt: CEGT's own claims (default; presets CASE-calibrated); gaps: also "
                         "the paper's CEGT-vs-EGT gaps, simulating both, over the readings' "
                         "switches too (presets CASE-gaps)")
    ca.add_argument("--workers", type=int, default=1, help="local processes (default 1)")
    ca.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="a Dask scheduler address, or 'local' (extra cegt[distributed])")
    ca.add_argument("--quiet", action="store_true", help="no progress output")

    rd = sub.add_parser("readings", help="CEGT against EGT under each reading of the causal "
                        "module (R1-R5 and combinations), on both cases, at the default, literal "
                        "and calibrated constants: paired tests and effect sizes")
    rd.add_argument("--out", required=True, help="output folder; rerun to resume")
    rd.add_argument("--runs", type=int, default=100, help="paired runs per cell (default 100)")
    rd.add_argument("--seed", type=int, default=0, help="seed (default 0), the same in every cell")
    rd.add_argument("--duration", type=float, default=None, help="simulated seconds (default 10)")
    rd.add_argument("--readings", default=None, metavar="NAME,...",
                    help="readings to run, comma list (default: all; see docs/reproduction.md)")
    rd.add_argument("--constants", default=None, metavar="NAME,...",
                    help="sets of constants, comma list of default, literal, calibrated "
                         "(default: all)")
    rd.add_argument("--quick", action="store_true",
                    help="a fast check: at most 8 runs of 2 s per cell")
    rd.add_argument("--workers", type=int, default=1, help="local processes (default 1)")
    rd.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="a Dask scheduler address, or 'local' (extra cegt[distributed])")
    rd.add_argument("--quiet", action="store_true", help="no progress output")

    de = sub.add_parser("density", help="traffic-density study on the ring road: flow, speed, "
                        "collisions per vehicle-km and TTC per density and policy, and the "
                        "fundamental diagram")
    de.add_argument("--policy", default="cegt,egt,nash,stackelberg,idm",
                    help="policies, comma list, built-in or your own (docs/policies.md) "
                         "(default all five)")
    de.add_argument("--densities", required=True, metavar="LOW:HIGH:STEP|K1,K2,...",
                    help="densities in veh/km/lane, e.g. 10:80:10 (HIGH included) or 10,25,40")
    de.add_argument("--lanes", type=int, default=3, help="lanes of the ring (default 3)")
    de.add_argument("--runs", type=int, default=10, help="runs per density (default 10)")
    de.add_argument("--seed", type=int, default=0,
                    help="seed (default 0), the same at every density")
    de.add_argument("--duration", type=float, default=None,
                    help="simulated seconds (default 60)")
    de.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="a fixed override at every density, e.g. vehicles.n_vehicles=90 (default "
                         "20 per lane; the ring's length follows from it and the density)")
    de.add_argument("--workers", type=int, default=1, help="local processes (default 1)")
    de.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="a Dask scheduler address, or 'local' (extra cegt[distributed])")
    de.add_argument("--out", required=True, help="output folder; rerun to resume")
    de.add_argument("--quiet", action="store_true", help="no progress output")

    st = sub.add_parser("stress", help="safety benchmark: every dynamic scene x policy x "
                        "parameter level on common random numbers (docs/stress.md)")
    st.add_argument("--scenes", default=None,
                    help="scenes, comma list (default all: case1, case2, cutin, braking, stopgo, "
                         "lanedrop, highway-mix, ring-mix)")
    st.add_argument("--policy", default=None,
                    help="policies and variants, comma list (default cegt, egt, nash, "
                         "stackelberg, idm, human and the predictive variants of this build)")
    st.add_argument("--variant", action="append", default=[], metavar="NAME=POLICY,KEY=VALUE,...",
                    help="a policy variant: a driver with overrides, e.g. "
                         "'cegt-narrow=cegt,evolution.trial_range=1.0'; repeat for more")
    st.add_argument("--runs", type=int, default=None, help="runs per cell (default 100)")
    st.add_argument("--seed", type=int, default=0, help="seed (default 0), the same in every cell")
    st.add_argument("--duration", type=float, default=None,
                    help="simulated seconds (default: each scene's)")
    st.add_argument("--quick", action="store_true",
                    help="a fast check: fewer levels, 4 runs of 4 s per cell")
    st.add_argument("--workers", type=int, default=1, help="local processes (default 1)")
    st.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="a Dask scheduler address, or 'local' (extra cegt[distributed])")
    st.add_argument("--out", required=True, help="output folder; rerun to resume")
    st.add_argument("--quiet", action="store_true", help="no progress bar")

    rp = sub.add_parser("report", help="rebuild figures, table and report of a `cegt paper` folder")
    rp.add_argument("folder", help="output folder of `cegt paper`")
    rp.add_argument("--beside", action="append", default=None, metavar="DIR",
                    help="another `cegt paper` folder whose reproduction table is shown beside "
                         "this one; repeat for more")
    rp.add_argument("--draw-workers", type=int, default=None, metavar="N",
                    help="processes drawing the figures (default: one per core; 1: in "
                         "this process)")
    rp.add_argument("--quiet", action="store_true", help="no progress bars")

    an = sub.add_parser("animate", help="a GIF of one run seen from above")
    an.add_argument("folder", help="a results folder (cegt simulate) or a `cegt paper` data folder")
    an.add_argument("--run", type=int, default=0, help="run index (default 0)")
    an.add_argument("--policy", default=None, help="policy (default: the first in the folder)")
    an.add_argument("-o", "--output", required=True, help="GIF file to write")
    an.add_argument("--fps", type=int, default=10, help="frames per second (default 10)")

    be = sub.add_parser("bench", help="vehicle-steps per second and peak memory, one JSON line "
                        "per case, beside the reference implementation and SUMO's Krauss model")
    be.add_argument("--quick", action="store_true", help="fewer runs, vehicles and repetitions")
    be.add_argument("--json", default=None, metavar="FILE", help="also write the lines to FILE")
    be.add_argument("--scenes", action="store_true",
                    help="instead: the highway scenes (braking, stopgo, lanedrop) at 1,000 "
                    "vehicles against the plain highway, one line per driver with the ratios "
                    "(docs/stress.md)")

    im = sub.add_parser("import", help="a CommonRoad scenario (extra cegt[commonroad]) as an "
                        "editable preset for `cegt simulate --scenario PRESET.toml`")
    im.add_argument("path", help="CommonRoad XML file (2018b or 2020a)")
    im.add_argument("--out", required=True, help="preset TOML file to write")
    _scene_arguments(im)

    ch = sub.add_parser("compare-human", help="policies against the humans of recorded "
                        "CommonRoad scenes (extra cegt[commonroad]): table, figures, HTML page")
    ch.add_argument("paths", nargs="+", metavar="PATH.xml", help="CommonRoad XML files")
    ch.add_argument("--policy", default="cegt,egt,nash,stackelberg,idm",
                    help="policies, comma list (default cegt,egt,nash,stackelberg,idm)")
    ch.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a configuration field in every scene (repeatable)")
    ch.add_argument("--out", required=True, help="output folder")
    ch.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    _scene_arguments(ch, controlled="all")

    sub.add_parser("scenarios", help="list the scenario presets")

    c = sub.add_parser("config", help="print the resolved configuration of a scenario as TOML")
    c.add_argument("scenario", help="preset name or PATH.toml")
    c.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    c.add_argument("--explain", action="store_true", help="list every field with unit and meaning")
    return p


def _scene_arguments(p, controlled: str | None = None) -> None:
    """--controlled and --background of the commands that read a CommonRoad scene."""
    p.add_argument("--controlled", default=controlled, metavar="WHO",
                   help="with a CommonRoad scene: the vehicles the policy drives: ego, all, "
                        "none, share:F or vehicle numbers 1,2,5 (mapping.csv) (default: ego if "
                        "the scene has a planning problem, else all)"
                        + (f"; here {controlled}" if controlled else ""))
    p.add_argument("--background", default="replay", choices=("replay", "idm"),
                   help="with a CommonRoad scene: the other vehicles replayed as recorded "
                        "(non-reactive) or driven by IDM (reactive) (default replay)")


# ---------------------------------------------------------------- checks shared by commands


def check_out_dir(path: str) -> Path:
    """The output folder must be a folder we can write (or create), never an existing file."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {path}: is a file; must be a folder (new or existing)")
    probe = out
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise UsageError(f"--out {path}: {probe} is not writable")
    return out


def _positive(name: str, value, allow_none=True):
    if value is None and allow_none:
        return
    if value < 1:
        raise UsageError(f"{name} {value}: must be at least 1")


def _check_run_args(args) -> None:
    """--runs, --batch-size, --workers, --seed and --duration of the commands that simulate (each
    where the command has it)."""
    for name in ("runs", "batch_size", "workers"):
        if hasattr(args, name):
            _positive("--" + name.replace("_", "-"), getattr(args, name))
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed {args.seed}: must be >= 0")
    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration {args.duration}: must be > 0 seconds")


# ---------------------------------------------------------------- commands


def cmd_simulate(args) -> int:
    from tqdm import tqdm

    from .api import resolve_config, simulate

    _check_run_args(args)
    if _is_scene(args.scenario):
        return _simulate_scene(args)
    if args.controlled is not None or args.background != "replay":
        raise UsageError("--controlled and --background: only with --scenario PATH.xml (a "
                         "CommonRoad scene) or a preset written by `cegt import`")
    keep = [] if args.record_every is None else [f"run.record_every={args.record_every}"]
    keep = ["run.record_every=0"] if args.summary_only else keep
    config = resolve_config(args.scenario, args.policy, args.runs, args.seed, args.duration,
                            args.overrides + keep)
    out = check_out_dir(args.out)
    total = len(config.run.policies) * config.run.runs * config.n_steps * config.vehicles.n_vehicles
    start = time.perf_counter()
    with tqdm(total=total, unit=" veh-steps", unit_scale=True, disable=args.quiet or None,
              desc="simulate", file=sys.stderr) as bar:
        results = simulate(config, batch_size=args.batch_size, progress=bar.update, out=out)
    elapsed = time.perf_counter() - start
    if not args.quiet:
        with_pd_options(lambda: print(results.summary().round(3).to_string()))
        print(f"{total:,} vehicle-steps in {elapsed:.2f} s; results in {out}/")
    return 0


def _is_scene(scenario: str) -> bool:
    """--scenario names a CommonRoad file, or a preset `cegt import` wrote."""
    if scenario.lower().endswith(".xml"):
        return True
    from .realtraffic.preset import is_scene_preset

    return is_scene_preset(scenario)


def _simulate_scene(args) -> int:
    from tqdm import tqdm

    from .realtraffic import preset

    if args.runs not in (None, 1) or args.batch_size is not None:
        raise UsageError("--runs / --batch-size: a recorded scene is one run")
    job = preset.resolve(args.scenario, args.policy, args.seed, args.duration, args.overrides,
                         args.controlled, args.background)
    out = check_out_dir(args.out)
    total = len(job.policies) * job.config.n_steps * job.config.vehicles.n_vehicles
    start = time.perf_counter()
    with tqdm(total=total, unit=" veh-steps", unit_scale=True, disable=args.quiet or None,
              desc="simulate", file=sys.stderr) as bar:
        run = preset.run(job, bar.update)
    preset.save(run, out)
    if not args.quiet:
        with_pd_options(lambda: print(run.results.summary().round(3).to_string()))
        print(f"{total:,} vehicle-steps in {time.perf_counter() - start:.2f} s; results in "
              f"{out}/ (mapping.csv: our vehicle numbers and CommonRoad ids)")
    return 0


def cmd_import(args) -> int:
    from .realtraffic import preset

    target = Path(args.out)
    if target.suffix.lower() != ".toml":
        raise UsageError(f"--out {args.out}: must end in .toml")
    if target.is_dir() or not (target.parent.is_dir() or not target.parent.exists()):
        raise UsageError(f"--out {args.out}: must be a file")
    text = preset.preset_text(args.path, args.controlled, args.background)
    target.parent.mkdir(parents=True, exist_ok=True)
    from .results import write_text

    write_text(target, text)
    print(f"cegt import: {target} (run it with cegt simulate --scenario {target} --out DIR)")
    return 0


def cmd_compare_human(args) -> int:
    from tqdm import tqdm

    from .realtraffic import extra

    extra.require(args.paths[0])
    from .realtraffic.human import prepare, run_compare

    policies = [p.strip() for p in args.policy.split(",") if p.strip()]
    if not policies:
        raise UsageError(f"--policy {args.policy!r}: name at least one policy")
    prepared = prepare(args.paths, policies, args.overrides)
    out = check_out_dir(args.out)
    total = sum((len(policies) + 1) * c.n_steps * c.vehicles.n_vehicles for _, c in prepared)
    start = time.perf_counter()
    with tqdm(total=total, unit=" veh-steps", unit_scale=True, disable=args.quiet or None,
              desc="compare-human", file=sys.stderr) as bar:
        out.mkdir(parents=True, exist_ok=True)
        table = run_compare(prepared, policies, args.controlled, args.background, out,
                            bar.update, arguments=vars(args))
    if not args.quiet:
        with_pd_options(lambda: print(table.round(3).to_string(index=False)))
        print(f"cegt compare-human: {len(prepared)} scene(s) in "
              f"{time.perf_counter() - start:.1f} s; {out}/comparison.md, "
              f"{out}/compare-human.html")
    return 0


def cmd_sumo(args) -> int:
    from tqdm import tqdm

    from . import sumo
    from .api import resolve_config

    _check_run_args(args)
    if not args.ssm_range > 0:
        raise UsageError(f"--ssm-range {args.ssm_range}: must be > 0 m")
    names = tuple(p.strip() for p in args.policy.split(",") if p.strip())
    if not names:
        raise UsageError(f"--policy {args.policy!r}: name at least one policy")
    if not sumo.available():
        raise UsageError(f"SUMO is not installed; install the extra: {sumo.INSTALL_HINT}")
    from .sumo.bridge import Options, check_policy, simulate_sumo
    from .sumo.network import DRIVERS

    for name in names:
        check_policy(name, what=f"--policy {name}")
    engine = tuple(n for n in names if n not in DRIVERS)
    config = resolve_config(args.scenario, engine or None, args.runs, args.seed, args.duration,
                            args.overrides)
    out = check_out_dir(args.out)
    options = Options(ssm=not args.no_ssm, ssm_range=args.ssm_range, batch_size=args.batch_size)
    total = len(names) * config.run.runs * config.n_steps * config.vehicles.n_vehicles
    try:
        with tqdm(total=total, unit=" veh-steps", unit_scale=True, disable=args.quiet or None,
                  desc="sumo", file=sys.stderr) as bar:
            run = simulate_sumo(config, names, out, options, progress=bar.update)
    except sumo.SumoUnavailable as err:
        raise UsageError(str(err)) from None
    except sumo.SumoError as err:
        print(f"cegt sumo: error: {err}", file=sys.stderr)
        return 1
    if not args.quiet:
        agg = {"collisions": "mean", "sumo_collisions": "mean", "contact_steps": "mean",
               "sumo_contact_steps": "mean", "min_ttc": "min", "sumo_min_ttc": "min",
               "mean_speed": "mean", "total_reward": "mean"}
        runs = run.results.runs
        table = runs.groupby("policy", observed=True, sort=False).agg(agg)
        with_pd_options(lambda: print(table.round(3).to_string()))
        print("(means over runs; min_ttc and sumo_min_ttc: the least over runs; SUMO's TTC is "
              "inf where its SSM device logged nothing below the threshold)")
        for name, info in run.report["policies"].items():
            t = info["timing"]
            print(f"{name}: {t['vehicle_steps']:,} vehicle-steps in {t['seconds']:.2f} s = "
                  f"{t['vehicle_steps_per_s']:,.0f} vehicle-steps/s (engine {t['engine_s']:.2f} s, "
                  f"SUMO step {t['sumo_step_s']:.2f} s, commands {t['command_s']:.2f} s, "
                  f"reads {t['read_s']:.2f} s; setup {t['setup_s']:.2f} s, outputs "
                  f"{t['outputs_s']:.2f} s)")
        print(f"results in {out}/, SUMO's files in {out}/sumo/")
    return 0


def with_pd_options(fn):
    import pandas as pd

    with pd.option_context("display.width", 160, "display.max_columns", 30):
        fn()


def cmd_bench(args) -> int:
    from . import bench

    if args.json is not None:
        target = Path(args.json)
        if target.is_dir() or not target.parent.is_dir():
            raise UsageError(f"--json {args.json}: must be a file in an existing folder")
    if args.scenes:
        bench.scenes(repetitions=1 if args.quick else 3, json_path=args.json)
        return 0
    bench.run(quick=args.quick, json_path=args.json)
    return 0


def cmd_scenarios(args) -> int:
    from .scenarios import PRESETS, preset

    width = max(map(len, PRESETS))
    for name in PRESETS:
        c = preset(name)
        print(f"{name:{width}s} {c.vehicles.n_vehicles:5d} vehicles  {c.road.n_lanes} lane(s)  "
              f"{c.scenario.description}")
    return 0


def cmd_config(args) -> int:
    from .api import resolve_config
    from .config import describe, dumps_toml

    config = resolve_config(args.scenario, overrides=args.overrides)
    if args.explain:
        for key, value, unit, doc in describe(config):
            print(f"{key:32s} {value!s:>16s} {unit:12s} {doc}")
    else:
        sys.stdout.write(dumps_toml(config, __version__))
    return 0


def cmd_paper(args) -> int:
    from .experiments.job import Job, run_paper

    for name in ("runs_collisions", "runs_curves", "workers", "draw_workers"):
        _positive("--" + name.replace("_", "-"), getattr(args, name))
    if args.seed < 0:
        raise UsageError(f"--seed {args.seed}: must be >= 0")
    out = check_out_dir(args.out)
    from .experiments.paper import preset_cases

    preset_cases(args.preset)
    beside = _beside(args.beside, out)
    job = Job(args.runs_collisions, args.runs_curves, args.seed, args.quick, args.preset,
              args.runs_sumo)
    run_paper(out, job, workers=args.workers, progress=not args.quiet, scheduler=args.scheduler,
              beside=beside, draw_workers=args.draw_workers)
    return 0


def _report_point(quiet: bool, total: int | None = None):
    """on_done for the resumable studies: one line per finished or skipped point, counted as
    [k/total] when the total is given."""
    finished = []

    def on_done(exp, skipped):
        finished.append(exp.name)
        if not quiet:
            count = f"[{len(finished)}/{total}] " if total else ""
            print(f"  {count}{exp.name}: {'complete, skipped' if skipped else 'done'}",
                  flush=True)
    return on_done


def cmd_sensitivity(args) -> int:
    from .experiments.sensitivity import make_sweep, run_sweep, write_outputs

    _check_run_args(args)
    sweep = make_sweep(args.param, args.scenario, args.policy, args.runs, args.seed,
                       args.duration, args.overrides)
    out = check_out_dir(args.out)
    points = len(sweep.experiments())
    on_done = _report_point(args.quiet)
    start = time.perf_counter()
    data = run_sweep(sweep, out, args.workers, args.scheduler, on_done)
    written = write_outputs(sweep, data, out)
    if not args.quiet:
        print(f"cegt sensitivity: {points} points in {time.perf_counter() - start:.1f} s; "
              f"{out}/sensitivity.md, {len(written)} figure(s) in {out}/figures/")
    return 0


def cmd_density(args) -> int:
    from .experiments.density import make_study, run_study, write_outputs

    _check_run_args(args)
    _positive("--lanes", args.lanes)
    study = make_study(args.densities, args.policy, args.lanes, args.runs, args.seed,
                       args.duration, args.overrides)
    out = check_out_dir(args.out)
    on_done = _report_point(args.quiet)
    start = time.perf_counter()
    data = run_study(study, out, args.workers, args.scheduler, on_done)
    written = write_outputs(study, data, out)
    if not args.quiet:
        print(f"cegt density: {len(study.densities)} densities x {len(study.policies)} policies "
              f"in {time.perf_counter() - start:.1f} s; {out}/density.md, {len(written)} figure "
              f"file(s) in {out}/figures/")
    return 0


def cmd_stress(args) -> int:
    from .experiments.stress import make_study, run_study, write_outputs

    _check_run_args(args)
    study = make_study(args.scenes, args.policy, args.runs, args.seed, args.quick,
                       args.duration, args.variant)
    out = check_out_dir(args.out)
    cells = len(study.experiments())
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=cells, unit="cell", desc="cegt stress", file=sys.stderr)
    start = time.perf_counter()
    try:
        runs = run_study(study, out, args.workers, args.scheduler,
                         None if bar is None else lambda e, skipped: bar.update(1))
    finally:
        if bar is not None:
            bar.close()
    written = write_outputs(study, runs, out)
    if not args.quiet:
        print(f"cegt stress: {cells} cells in {time.perf_counter() - start:.1f} s; "
              f"{out}/stress.html, {out}/stress.csv, {len(written)} figure file(s)")
    return 0


def cmd_readings(args) -> int:
    from .experiments.readings import make_study, run_study, write_outputs

    _check_run_args(args)
    study = make_study(args.runs, args.seed, args.quick, args.readings, args.constants,
                       args.duration)
    out = check_out_dir(args.out)
    cells = len(study.experiments())
    if not args.quiet:
        for note in study.missing:
            print(f"cegt readings: left out, not in this version: {note}")
    start = time.perf_counter()
    data = run_study(study, out, args.workers, args.scheduler, _report_point(args.quiet, cells))
    written = write_outputs(study, data, out)
    if not args.quiet:
        print(f"cegt readings: {cells} cells in {time.perf_counter() - start:.1f} s; "
              f"{out}/readings.md, {out}/readings.html, {len(written)} file(s)")
    return 0


def cmd_calibrate(args) -> int:
    from .experiments.calibrate import Settings, preset_suffix, run_calibration

    _check_run_args(args)
    _positive("--budget", args.budget)
    out = check_out_dir(args.out)
    settings = Settings(runs=args.runs, seed=args.seed, duration=args.duration,
                        objective=args.objective)
    best = run_calibration(out, settings, args.budget, args.workers, args.scheduler,
                           log=None if args.quiet else print)
    if not args.quiet:
        name = preset_suffix(settings)
        print(f"cegt calibrate: best objective {best['objective']:.4g} after "
              f"{best['evaluations']} evaluations; {out}/calibration.md, presets "
              f"{out}/case1-{name}.toml, {out}/case2-{name}.toml")
    return 0


def _beside(paths: list[str] | None, out: Path) -> list[Path]:
    """--beside DIR (repeatable): finished `cegt paper` folders other than the output folder."""
    folders = []
    for path in paths or []:
        beside = Path(path)
        if not (beside / "reproduction.csv").is_file() or not (beside / "job.json").is_file():
            raise UsageError(f"--beside {path}: not a finished `cegt paper` folder (no "
                             "reproduction.csv and job.json)")
        if beside.resolve() == out.resolve():
            raise UsageError(f"--beside {path}: is the output folder itself")
        if any(beside.resolve() == f.resolve() for f in folders):
            raise UsageError(f"--beside {path}: named twice")
        folders.append(beside)
    return folders


def cmd_report(args) -> int:
    from .experiments.job import rebuild

    _positive("--draw-workers", args.draw_workers)
    folder = Path(args.folder)
    if not folder.is_dir():
        raise UsageError(f"{args.folder}: no such folder")
    report = rebuild(folder, progress=not args.quiet, beside=_beside(args.beside, folder),
                     draw_workers=args.draw_workers)
    print(f"cegt report: {report}")
    return 0


def cmd_animate(args) -> int:
    from .results import load_results
    from .viz.animate import animate

    output = Path(args.output)
    if output.suffix.lower() != ".gif":
        raise UsageError(f"-o {args.output}: must end in .gif")
    if output.parent.exists() and not output.parent.is_dir():
        raise UsageError(f"-o {args.output}: {output.parent} is not a folder")
    if output.is_dir():
        raise UsageError(f"-o {args.output}: is a folder; must be a .gif file")
    if args.fps < 1:
        raise UsageError(f"--fps {args.fps}: must be at least 1")
    results = load_results(args.folder)
    policy = args.policy or str(results.runs.policy.iloc[0])
    if policy not in set(results.runs.policy.astype(str)):
        raise UsageError(f"--policy {policy}: not in {args.folder}; present: "
                         f"{', '.join(sorted(set(results.runs.policy.astype(str))))}")
    if args.run not in set(results.runs.run):
        raise UsageError(f"--run {args.run}: not in {args.folder}; runs 0..{results.runs.run.max()}")
    output.parent.mkdir(parents=True, exist_ok=True)
    animate(results, args.run, policy, output, fps=args.fps)
    print(f"cegt animate: {output}")
    return 0


COMMANDS = {"simulate": cmd_simulate, "sumo": cmd_sumo, "paper": cmd_paper, "report": cmd_report,
            "animate": cmd_animate, "bench": cmd_bench, "scenarios": cmd_scenarios,
            "config": cmd_config, "sensitivity": cmd_sensitivity, "calibrate": cmd_calibrate,
            "density": cmd_density, "readings": cmd_readings, "import": cmd_import,
            "compare-human": cmd_compare_human, "stress": cmd_stress}


# Commands that save each finished piece as they go, and skip it when rerun.
RESUMABLE = ("paper", "sensitivity", "calibrate", "density", "readings", "stress")


def _keep_interrupts(unraisable) -> None:
    """sys.unraisablehook: a Ctrl-C that arrived inside a ctypes callback (numba compiles through
    them: llvmlite's object-cache hooks) is dropped there with a printed traceback, and the job
    would go on as if no one had asked it to stop. Deliver it again instead, a moment later, from
    a timer thread (`_thread.interrupt_main`), so that it lands outside the callback (and outside
    this hook, where it would be dropped too); every other unraisable exception goes to the
    default hook."""
    if issubclass(unraisable.exc_type, KeyboardInterrupt):
        threading.Timer(0.01, _thread.interrupt_main).start()
        return
    sys.__unraisablehook__(unraisable)


def main(argv: list[str] | None = None) -> int:
    from .config import ConfigError
    from .experiments.executor import ExecutorError
    from .results import ResultsError

    args = _parser().parse_args(argv)
    sys.unraisablehook = _keep_interrupts
    try:
        return COMMANDS[args.command](args)
    except (UsageError, ConfigError, ResultsError, ExecutorError) as err:
        print(f"cegt {args.command}: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as err:  # a full disk, a read-only or vanished folder, a permission
        print(f"cegt {args.command}: error: {_os_error_text(err)}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError as err:  # a job too large for this machine, e.g. --runs 10**8
        print(f"cegt {args.command}: error: out of memory ({err or 'MemoryError'}); use fewer "
              "runs or vehicles, or --batch-size; finished work is kept", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        if args.command in RESUMABLE:
            print(f"cegt {args.command}: interrupted; finished work is saved, rerun the same "
                  "command to resume", file=sys.stderr)
        else:  # results are saved once, at the end: a partial folder has no manifest
            print(f"cegt {args.command}: interrupted; nothing complete was written, rerun the "
                  "same command", file=sys.stderr)
        return 130


def _os_error_text(err: OSError) -> str:
    """One line: what failed, on which file, and that finished work is kept."""
    import errno

    what = err.strerror or str(err) or err.__class__.__name__
    where = f"{err.filename}: " if err.filename else ""
    hint = {errno.ENOSPC: "free some space", errno.EDQUOT: "free some space",
            errno.EROFS: "choose a writable folder", errno.EACCES: "choose a writable folder",
            errno.EPERM: "choose a writable folder"}.get(err.errno)
    tail = f"; {hint} and rerun (finished work is kept)" if hint else ""
    return " ".join(f"{where}{what}{tail}".split())


if __name__ == "__main__":
    sys.exit(main())
