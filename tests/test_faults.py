"""Faults: a `cegt paper` job killed at any moment loses no finished experiment and, rerun, ends
with the same outputs as an uninterrupted job; Ctrl-C stops cleanly and says how to resume (with
local worker processes too); a full disk or a read-only folder is one line, exit code 2, and what
was already written stays valid.

A full or read-only disk is a real tmpfs where this process may mount one (root on Linux, as in CI);
elsewhere it is simulated in-process at the same places the real one fails: a file that does not
fit is refused when it is synced (ENOSPC), and every write under a read-only folder is refused
(EROFS). CEGT_SIMULATED_DISK=1 forces the simulation.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

import cegt
import cegt.results
from cegt.cli import main
from cegt.results import ResultsError, load_results, verify

from .conftest import PAPER_ARGS as ARGS
from .conftest import file_contents


def _start(out: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "cegt.cli", "paper", "--out", str(out), *ARGS,
                             *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, start_new_session=True)


def _finished(out: Path) -> dict[str, int]:
    """Finished experiments (manifest written) and the time their data was written."""
    done = {}
    for manifest in (out / "data").glob("*/manifest.json"):
        folder = manifest.parent
        times = []
        for path in folder.iterdir():
            with contextlib.suppress(FileNotFoundError):  # a temporary renamed meanwhile
                if not path.name.startswith("."):
                    times.append(path.stat().st_mtime_ns)
        done[folder.name] = max(times)
    return done


def _wait_until(proc, condition, timeout=120.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with contextlib.suppress(FileNotFoundError):
            if condition():
                return True
        if proc.poll() is not None:
            return False
        time.sleep(0.01)
    return False


def _outputs(out: Path) -> dict[str, bytes]:
    """Every final output, the report's (run-dependent) run time blanked, and so its checksum in
    the top-level manifest and in build.json."""
    files = {}
    for path in sorted(out.rglob("*")):
        if path.is_file():
            data = path.read_bytes()
            if path.name == "report.html":
                data = re.sub(rb"total run time [0-9.]+ s", b"total run time - s", data)
            if path == out / "manifest.json":
                manifest = json.loads(data)
                manifest["files"].pop("report.html")
                data = json.dumps(manifest, sort_keys=True).encode()
            if path == out / "build.json":  # it records the report's checksum too
                stamps = json.loads(data)
                stamps["outputs"]["report"]["files"].pop("report.html")
                data = json.dumps(stamps, sort_keys=True).encode()
            files[str(path.relative_to(out))] = data
    return files


@pytest.fixture(scope="module")
def reference(paper_folder) -> dict[str, bytes]:
    """The outputs of an uninterrupted job of ARGS: the session's finished folder (conftest)."""
    verify(paper_folder)  # the top-level manifest covers every output
    return _outputs(paper_folder)


def _assert_no_temporaries(out: Path) -> None:
    left = [str(p) for p in out.rglob("*") if p.name.endswith(".tmp")]
    assert not left, left


# ---------------------------------------------------------------- SIGKILL and SIGINT


def test_sigkill_at_every_moment_then_rerun_gives_identical_outputs(tmp_path, reference):
    """Kill the job (SIGKILL, no chance to clean up) at successive moments, each time resuming the
    folder the last kill left: at the start, after one more finished experiment, after two more,
    while drawing the figures. No finished experiment is ever computed again, nothing that looks
    finished is incomplete, and the final rerun's outputs equal an uninterrupted job's."""
    out = tmp_path / "r"
    kept: dict[str, int] = {}
    moments = {
        "start": lambda: (out / "data").exists(),
        "one more experiment": lambda: len(_finished(out)) >= len(kept) + 1,
        "two more experiments": lambda: len(_finished(out)) >= len(kept) + 2,
        "figures": lambda: any((out / "figures").glob("*.png")),
    }
    for moment, condition in moments.items():
        proc = _start(out)
        reached = _wait_until(proc, condition)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        # The kill must land mid-job: a job that ended first (or never got there) tests nothing.
        assert reached, f"{moment}: the job ended first ({proc.returncode}): {proc.stderr.read()}"
        assert proc.returncode == -signal.SIGKILL, (moment, proc.returncode)
        assert not (out / "report.html").exists(), moment
        now = _finished(out)
        for name, written in kept.items():  # not recomputed by the resumed run
            assert now[name] == written, (moment, name)
        for name in now:  # what looks finished is complete and verifies
            load_results(out / "data" / name)
        kept = now
    rerun = subprocess.run([sys.executable, "-m", "cegt.cli", "paper", "--out", str(out), *ARGS],
                           capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    for name, written in kept.items():
        assert _finished(out)[name] == written, name
    _assert_no_temporaries(out)
    verify(out)
    assert _outputs(out) == reference


def _running_in_session(session: int) -> list[int]:
    """Live (not zombie) processes of a session, from /proc."""
    running = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[3]) == session and fields[0] not in ("Z", "X"):
                running.append(int(stat.parent.name))
    return running


def _busy_workers(session: int, cpu_s: float) -> int:
    """How many of the session's pool workers (spawned: `... --multiprocessing-fork`) have used
    `cpu_s` seconds of CPU: past their imports, simulating."""
    busy = 0
    for pid in _running_in_session(session):
        with contextlib.suppress(OSError):
            if b"--multiprocessing-fork" in Path(f"/proc/{pid}/cmdline").read_bytes():
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                busy += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK") >= cpu_s
    return busy


@pytest.mark.parametrize("workers", ["1", "2"])
def test_sigint_stops_cleanly_with_a_resume_hint(tmp_path, workers):
    """Ctrl-C in a terminal signals the whole process group: with local worker processes too, the
    job stops at once with one line and exit code 130, no traceback from any process, and no
    worker left running."""
    out = tmp_path / "r"
    proc = _start(out, "--workers", workers)
    if workers == "1":
        assert _wait_until(proc, lambda: (out / "data").exists())
        time.sleep(0.5)  # into the simulations
    else:  # interrupt while every worker simulates (its imports take ~1 s of CPU)
        assert _wait_until(proc, lambda: _busy_workers(proc.pid, 1.5) == int(workers)), \
            f"the job ended before its workers were seen simulating: {proc.communicate()}"
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    # It stopped during the simulations: the job file is written only after all of them.
    assert not (out / "job.json").exists(), "the interrupt came after the simulations"
    assert "rerun the same command to resume" in err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert err.strip().count("\n") == 0, err
    # Helpers of multiprocessing (the resource tracker) see the parent's end through a pipe and
    # leave a moment later: give the session a few seconds to empty, but it must empty.
    end = time.monotonic() + 10.0
    while _running_in_session(proc.pid) and time.monotonic() < end:
        time.sleep(0.05)
    assert _running_in_session(proc.pid) == []
    for name in _finished(out):  # what finished before the interrupt is valid
        load_results(out / "data" / name)


# ---------------------------------------------------------------- full and read-only disks


def _mount_works() -> bool:
    probe = Path(tempfile.mkdtemp(prefix="cegt-mount-"))
    try:
        ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(probe)],
                            capture_output=True).returncode == 0
        if ok:
            subprocess.run(["umount", str(probe)], capture_output=True)
        return ok
    except OSError:
        return False
    finally:
        with contextlib.suppress(OSError):
            probe.rmdir()


MOUNT = os.environ.get("CEGT_SIMULATED_DISK") != "1" and _mount_works()


class Disk:
    """A folder on a small disk: a tmpfs of `size_kb` when mounting works, else simulated.

    `grow()` frees space, `read_only()` makes every write under the folder fail with EROFS.
    """

    def __init__(self, path: Path, size_kb: int, monkeypatch):
        self.path, self.size_kb, self.mp = path, size_kb, monkeypatch
        path.mkdir(parents=True)
        self.real = MOUNT
        if self.real:
            subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(path)],
                           check=True)
        else:
            self.used = 0
            self.budget = size_kb * 1024
            sync = cegt.results._fsync

            def limited_fsync(tmp):
                size = os.path.getsize(tmp)
                if self._under(tmp) and self.used + size > self.budget:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp))
                self.used += size if self._under(tmp) else 0
                sync(tmp)
            monkeypatch.setattr(cegt.results, "_fsync", limited_fsync)

    def _under(self, p) -> bool:
        try:
            return Path(os.path.abspath(p)).is_relative_to(self.path)
        except TypeError:
            return False

    def grow(self) -> None:
        if self.real:
            subprocess.run(["mount", "-o", "remount,size=65536k", str(self.path)], check=True)
        else:
            self.budget = float("inf")

    def read_only(self) -> None:
        if self.real:
            subprocess.run(["mount", "-o", "remount,ro", str(self.path)], check=True)
            return

        def refuse(name, original, path_arg=0):
            def patched(*args, **kwargs):
                target = args[path_arg] if len(args) > path_arg else None
                if target is not None and self._under(target):
                    raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(target))
                return original(*args, **kwargs)
            self.mp.setattr(os, name, patched)
        original_open = os.open

        def guarded_open(path, flags, *args, **kwargs):
            if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT) and self._under(path):
                raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
            return original_open(path, flags, *args, **kwargs)
        self.mp.setattr(os, "open", guarded_open)
        for name in ("unlink", "remove", "mkdir", "rmdir", "replace", "rename", "chmod"):
            refuse(name, getattr(os, name))
        original_access = os.access
        self.mp.setattr(os, "access", lambda p, mode, *a, **k: False
                        if mode & os.W_OK and self._under(p) else original_access(p, mode, *a, **k))

    def close(self) -> None:
        if self.real:
            subprocess.run(["umount", "-l", str(self.path)], capture_output=True)


@pytest.fixture
def disk(tmp_path, monkeypatch):
    made = []

    def make(size_kb: int) -> Disk:
        made.append(Disk(tmp_path / f"disk{len(made)}", size_kb, monkeypatch))
        return made[-1]
    yield make
    for d in made:
        d.close()


def _one_line_error(capsys, *fragments: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for fragment in fragments:
        assert fragment in err, err
    return err


def test_full_disk_during_paper_keeps_finished_experiments_then_resumes(disk, capsys, reference):
    """The disk fills while the experiments are saved: exit 2 with one line, every experiment that
    looks finished verifies, the one being written does not look finished, no temporary is left;
    with space freed, a rerun recomputes nothing finished and ends as an uninterrupted job. Then
    the disk turns read-only: `cegt paper` and `cegt report` into it are one line, exit 2, and
    change nothing."""
    d = disk(700)
    out = d.path / "p"
    assert main(["paper", "--out", str(out), *ARGS]) == 2
    _one_line_error(capsys, "No space left on device", "free some space")
    finished = _finished(out)
    assert 1 <= len(finished) < 5
    for name in finished:
        load_results(out / "data" / name)
    for folder in (out / "data").iterdir():
        if folder.name not in finished:
            with pytest.raises(ResultsError):
                load_results(folder)
    _assert_no_temporaries(out)
    assert not (out / "manifest.json").exists()

    d.grow()
    assert main(["paper", "--out", str(out), *ARGS]) == 0
    for name, written in finished.items():
        assert _finished(out)[name] == written, name
    assert _outputs(out) == reference

    before = file_contents(out)
    d.read_only()
    assert main(["paper", "--out", str(out), *ARGS]) == 2
    _one_line_error(capsys, "not writable")
    assert main(["report", str(out), "--quiet"]) == 2
    _one_line_error(capsys, "Read-only file system", "choose a writable folder")
    assert file_contents(out) == before
    verify(out)


def test_full_disk_in_simulate_is_one_line_and_nothing_looks_complete(disk, capsys):
    d = disk(200)
    out = d.path / "s"
    assert main(["simulate", "--scenario", "case2", "--runs", "20", "--quiet", "--out",
                 str(out)]) == 2
    _one_line_error(capsys, "No space left on device")
    assert not (out / "manifest.json").exists()
    _assert_no_temporaries(out)
    with pytest.raises(ResultsError):
        cegt.load_results(out)


def test_read_only_folder_simulate_and_animate_are_one_line_and_change_nothing(disk, capsys):
    d = disk(4096)
    sim = d.path / "s"
    assert main(["simulate", "--scenario", "case1", "--runs", "2", "--duration", "1", "--quiet",
                 "--out", str(sim)]) == 0
    before = file_contents(d.path)
    d.read_only()
    assert main(["simulate", "--runs", "1", "--duration", "1", "--quiet", "--out",
                 str(sim)]) == 2
    _one_line_error(capsys, "not writable")
    assert main(["animate", str(sim), "-o", str(d.path / "run.gif")]) == 2
    _one_line_error(capsys, "Read-only file system", "choose a writable folder")
    assert file_contents(d.path) == before
    cegt.load_results(sim)


def _minimal_argv(name: str) -> list[str]:
    """Arguments that parse for subcommand `name` (its required options and positionals)."""
    import argparse

    from cegt.cli import _parser

    sub = next(a for a in _parser()._actions if isinstance(a, argparse._SubParsersAction))
    argv = [name]
    for action in sub.choices[name]._actions:
        if action.option_strings and action.required:
            argv += [action.option_strings[0], "x.gif"]
        elif not action.option_strings:
            argv.append("x")
    return argv


def test_every_command_turns_an_os_error_into_one_line(monkeypatch, capsys):
    """Whatever a subcommand writes, an OSError from it (disk full, permission, a folder gone) is
    one line and exit code 2, never a traceback."""
    import cegt.cli as cli

    def full(args):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "out/trajectories.parquet")
    for name in list(cli.COMMANDS):
        monkeypatch.setitem(cli.COMMANDS, name, full)
        assert main(_minimal_argv(name)) == 2, name
        _one_line_error(capsys, f"cegt {name}: error: out/trajectories.parquet: No space left")


def test_ctrl_c_in_simulate_says_nothing_complete_was_written(monkeypatch, capsys, tmp_path):
    import cegt.api

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(cegt.api, "simulate", interrupted)
    assert main(["simulate", "--quiet", "--out", str(tmp_path / "never")]) == 130
    _one_line_error(capsys, "interrupted; nothing complete was written")
    assert not (tmp_path / "never").exists()


def test_ctrl_c_in_density_says_finished_work_is_saved(monkeypatch, capsys, tmp_path):
    """cegt density saves each density as it finishes and skips it when rerun."""
    import cegt.experiments.density

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(cegt.experiments.density, "run_study", interrupted)
    argv = ["density", "--densities", "10", "--runs", "1", "--quiet", "--out", str(tmp_path / "d")]
    assert main(argv) == 130
    _one_line_error(capsys, "interrupted; finished work is saved, rerun the same command")


def test_a_job_too_large_for_memory_is_one_line(monkeypatch, capsys, tmp_path):
    import cegt.api

    def huge(*args, **kwargs):
        raise MemoryError("Unable to allocate 291. TiB for an array with shape (10000000000, 4)")
    monkeypatch.setattr(cegt.api, "simulate", huge)
    assert main(["simulate", "--runs", "10000000000", "--quiet", "--out",
                 str(tmp_path / "never")]) == 2
    _one_line_error(capsys, "out of memory", "291. TiB", "--batch-size")
    assert not (tmp_path / "never").exists()


# ---------------------------------------------------------------- a Ctrl-C inside a ctypes callback


def test_an_interrupt_dropped_in_a_ctypes_callback_is_delivered_again(monkeypatch):
    """numba compiles through ctypes callbacks, which drop an exception raised inside them: a
    Ctrl-C that lands there (seen in CI: llvmlite's object-cache hook during a compilation in
    `cegt paper`) must still stop the command, as one KeyboardInterrupt outside the callback."""
    monkeypatch.setattr(sys, "unraisablehook", cegt.cli._keep_interrupts)

    def interrupted():
        raise KeyboardInterrupt

    callback = ctypes.CFUNCTYPE(None)(interrupted)
    with pytest.raises(KeyboardInterrupt):
        callback()  # dropped by ctypes, handed to the hook
        end = time.monotonic() + 5.0
        while time.monotonic() < end:  # the hook's timer delivers it again meanwhile
            time.sleep(0.001)


def test_other_unraisable_exceptions_reach_the_default_hook(monkeypatch, capsys):
    monkeypatch.setattr(sys, "unraisablehook", cegt.cli._keep_interrupts)

    def broken():
        raise ValueError("a broken callback")

    ctypes.CFUNCTYPE(None)(broken)()
    assert "ValueError: a broken callback" in capsys.readouterr().err
