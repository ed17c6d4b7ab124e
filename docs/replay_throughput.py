"""A recorded scene on the compiled step against the highway of the same vehicle count.

    PYTHONPATH=src python docs/replay_throughput.py

In one process: the highway of 25 (simulate_batch, as `cegt bench` times it), the bench's scene
(25 x 100, CEGT drives all) on the compiled step (replay.scene_batch), on the numpy step with the
replay hooks (no `replay`: the path before), and simulate_scene whole (its tables too). Min and
median of 7, interleaved (docs/performance.md, docs/real-traffic.md).
"""
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from cegt.api import resolve_config
from cegt.policies import make_policy
from cegt.realtraffic import replay as R
from cegt.realtraffic.load import load_scene
from cegt.realtraffic.synthetic import build, traffic
from cegt.simulate import simulate_batch

path = Path(tempfile.mkdtemp()) / "scene.xml"
build(traffic(25, 100), path)
scene = load_scene(path)
config = resolve_config("highway", "cegt", 1, 0, 10.0,
                        ["vehicles.n_vehicles=25", "road.n_lanes=3"])
p = make_policy("cegt", config)
sc = R.scene_config(scene)
names = R.driver_names(scene, "cegt", R.controlled_mask("all", scene), "replay")
sp = R.scene_policy(sc, "cegt", names, scene.tracks)


def highway():
    simulate_batch(config, p, 0, np.arange(1)).release()


def scene_compiled():
    R.scene_batch(sc, scene, sp, names)[0].release()


def scene_numpy():
    h = R.Replayer(scene.tracks, np.zeros(25, bool), sc.dynamics.dt, sc.road.length,
                   sc.road.n_lanes)
    simulate_batch(sc, sp, 0, np.zeros(1, np.int64), advance=h.advance,
                   initial=h.initial(sc, 0), correct=h.correct).release()


def scene_whole():
    R.simulate_scene(scene, ["cegt"], controlled="all")


fs = (highway, scene_compiled, scene_numpy, scene_whole)
for f in fs:
    f()
res = {f.__name__: [] for f in fs}
for _ in range(7):
    for f in fs:
        t = time.perf_counter()
        f()
        res[f.__name__].append(time.perf_counter() - t)
print(os.popen("uptime").read().strip())
for k, v in res.items():
    print(f"{k:15s} min {min(v) * 1e3:8.2f} ms  median {statistics.median(v) * 1e3:8.2f} ms  "
          f"{2500 / min(v):10.0f} vehicle-steps/s (min)")
h = res["highway"]
for k in ("scene_compiled", "scene_numpy", "scene_whole"):
    print(f"ratio {k}/highway speed: min {min(h) / min(res[k]):.3f}  "
          f"median {statistics.median(h) / statistics.median(res[k]):.3f}")
