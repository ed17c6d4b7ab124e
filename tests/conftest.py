"""What the test files share: fixtures (the engine path switch, a hand-built Observation), plain
helpers imported as `from .conftest import with_` (a configuration with some fields replaced, a
finite-float strategy, collision pairs as a set, a folder's files), and the Hypothesis profile.

Hypothesis draws the same examples on every run (`derandomize`), so a failure found once fails
again on the next run and on CI, and its example is printed for a regression test. To search new
examples, run with `--hypothesis-profile=default` (and CEGT_EXAMPLES for more of them).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import os
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest
from hypothesis import settings
from hypothesis import strategies as st

import cegt
from cegt.config import Config
from cegt.policies import Observation
from cegt.road import gather, neighbours

if TYPE_CHECKING:
    from cegt.dynamics import Pairs

settings.register_profile("reproducible", derandomize=True, print_blob=True)
settings.load_profile("reproducible")  # before the test modules build their settings from it

# ---------------------------------------------------------------- the compiled code, once

# Drivers and roads whose compiled code the warm-up below asks for, in two processes at once.
WARM_UP = (
    "import cegt\n"
    "for scenario in ('case2', 'ring'):\n"
    "    cegt.simulate(scenario, policies={policies!r}, runs=1, duration=0.5)\n")


def pytest_sessionstart(session) -> None:
    """Under xdist (`-n 2`), compile the engine into numba's disk cache before the workers start.

    The compiled functions are cached beside the sources (`cache=True`), but a fresh checkout has
    no cache: each worker then compiles what its first tests need (about a minute of CPU for the
    whole engine), often the same functions on both at once, and a `cegt paper` subprocess started
    before a worker saved them compiles them again (and a killed one never saves them). Two
    processes fill the cache here, side by side, one per half of the drivers; every worker and
    subprocess after them loads it. With a filled cache they only read it (a few seconds)."""
    config = session.config
    if hasattr(config, "workerinput") or not (config.getoption("numprocesses", None) or 0):
        return  # an xdist worker, or no workers at all: compile where it is needed
    if importlib.util.find_spec("numba") is None or os.environ.get("CEGT_KERNELS") == "numpy":
        return
    source = str(Path(cegt.__file__).resolve().parent.parent)  # the cegt these tests import
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [source, *filter(None, [os.environ.get("PYTHONPATH")])])}
    procs = [subprocess.Popen([sys.executable, "-c", WARM_UP.format(policies=policies)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for policies in ("cegt,egt", "nash,stackelberg,idm")]
    for proc in procs:
        _, err = proc.communicate()
        assert proc.returncode == 0, f"the numba warm-up failed:\n{err}"

# ---------------------------------------------------------------- plain helpers


def with_(config: Config, **sections) -> Config:
    """Replace fields section by section: with_(c, dynamics=dict(dt=0.2))."""
    return config.replace(**{name: dataclasses.replace(getattr(config, name), **values)
                             for name, values in sections.items()})


def finite(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Floats in [lo, hi], never NaN or infinite."""
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def as_set(pairs: Pairs) -> set[tuple[int, int, int]]:
    """Collision pairs as a set of (run, follower, leader)."""
    return set(zip(pairs.run.tolist(), pairs.follower.tolist(), pairs.leader.tolist(),
                   strict=True))


def file_contents(folder: Path) -> dict[str, bytes]:
    """Every file below `folder` (path relative to it) with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


# ---------------------------------------------------------------- fixtures

# The compiled kernels and the pure-numpy path of the engine, as CEGT_KERNELS names them.
ENGINE_PATHS = ("numba", "numpy") if importlib.util.find_spec("numba") else ("numpy",)


class EnginePaths:
    """The two paths of the engine, chosen by CEGT_KERNELS: the compiled kernels ('numba') and the
    pure-numpy path ('numpy'). The variable is set for a block and restored after it (also under
    Hypothesis, where monkeypatch is not available)."""

    names = ENGINE_PATHS  # the paths available here

    @staticmethod
    @contextlib.contextmanager
    def on(name: str):
        """`with engine_paths.on("numpy"): ...` runs the block on that path."""
        before = os.environ.get("CEGT_KERNELS")
        os.environ["CEGT_KERNELS"] = name
        try:
            yield
        finally:
            if before is None:
                del os.environ["CEGT_KERNELS"]
            else:
                os.environ["CEGT_KERNELS"] = before

    def both(self, fn, *args, **kwargs):
        """(fn(*args, **kwargs) on the numpy path, on the compiled kernels), for tests that the
        two agree bit for bit."""
        with self.on("numpy"):
            on_numpy = fn(*args, **kwargs)
        with self.on("numba"):
            return on_numpy, fn(*args, **kwargs)


# The small `cegt paper` job of the end-to-end tests (test_paper, test_faults, test_bad_input).
PAPER_ARGS = ["--quick", "--runs-collisions", "4", "--runs-curves", "2", "--quiet"]


@pytest.fixture(scope="session")
def paper_folder(tmp_path_factory) -> Path:
    """A finished `cegt paper` folder of the job PAPER_ARGS: every experiment, figure, table and
    the report. Built once per test session, shared by the xdist workers (the first to ask builds
    it under a lock, the others wait and reuse it), and never changed: a test that reruns, rebuilds
    or breaks something works on its own copy."""
    from cegt.cli import main

    base = tmp_path_factory.getbasetemp()
    shared = os.environ.get("PYTEST_XDIST_WORKER") is not None
    try:
        import fcntl
    except ImportError:  # no file locks (Windows): each worker builds its own
        fcntl, shared = None, False
    root = base.parent if shared else base
    out = root / "paper-folder" / "results"
    with open(root / "paper-folder.lock", "w") as lock:
        if fcntl is not None:
            fcntl.flock(lock, fcntl.LOCK_EX)
        if not (out / "manifest.json").is_file():  # not yet built (or interrupted: resumed)
            assert main(["paper", "--out", str(out), *PAPER_ARGS]) == 0
    return out


@pytest.fixture(scope="session")
def engine_paths() -> EnginePaths:
    """Switch the engine between its compiled kernels and its numpy path (see EnginePaths)."""
    return EnginePaths()


def _make_obs(x, v, lane=None, *, target=None, desired=None, style=0.0) -> Observation:
    """An Observation of vehicles at x with speeds v (one run, or one per row of 2-D input), their
    neighbours found as the simulator finds them. Lanes default to 0, a target lane to the lane
    (not changing), the desired lane to the target; `style` is a scalar or one value per run;
    previous rewards, causal influence and cooperation draws are 0."""
    x, v = np.atleast_2d(np.asarray(x, float)), np.atleast_2d(np.asarray(v, float))
    lane = np.zeros(x.shape, np.int64) if lane is None else np.atleast_2d(np.asarray(lane))
    target = lane if target is None else np.atleast_2d(np.asarray(target))
    desired = target if desired is None else np.atleast_2d(np.asarray(desired))
    nb = neighbours(x, lane, target, Config().vehicles.length)
    b = x.shape[0]
    return Observation(
        x=x, v=v, y=lane * 3.5, lane=lane, target_lane=target, desired_lane=desired,
        leader=nb.leader, follower=nb.follower, gap=nb.gap, gap_behind=nb.gap_behind,
        v_leader=np.where(nb.leader >= 0, gather(v, nb.leader), 0.0),
        previous_reward=np.zeros(x.shape), c_bar=np.zeros(b), cooperation=np.zeros(x.shape),
        style=np.broadcast_to(np.asarray(style, float), (b,)).copy())


@pytest.fixture(scope="session")
def make_obs():
    """`make_obs(x, v, lane=None, *, target=None, desired=None, style=0.0)` -> Observation."""
    return _make_obs
