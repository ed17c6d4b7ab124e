"""Where a batch's time goes inside the compiled engine: Linux `perf` samples by compiled function.

    PYTHONPATH=src python docs/jit_profile.py [POLICY] [SCENARIO] [RUNS] [SECONDS]

e.g. `python docs/jit_profile.py cegt case1 1000 12`. numba's machine code has no symbols that
perf can read, so this script compiles the engine afresh into a temporary cache folder (numba
keeps a function's IR only when it compiles it, not when it loads it from the cache: allow a few
minutes), writes perf's map of JIT code (/tmp/perf-PID.map: the address, size and name of every
compiled function), then samples its own process with `perf record -p` while it runs batches for
SECONDS, and prints each function's share. Functions that numba inlines count in their caller.
Needs `perf` (Debian's linux-perf) and a kernel that lets a process sample itself
(kernel.perf_event_paranoid <= 2 for its own processes).
"""

import os
import re
import signal
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("NUMBA_CACHE_DIR", tempfile.mkdtemp(prefix="cegt-profile-"))

import numpy as np  # noqa: E402  (after NUMBA_CACHE_DIR: numba reads it on import)
from numba.core.registry import CPUDispatcher  # noqa: E402

from cegt.api import resolve_config  # noqa: E402
from cegt.policies import make_policy  # noqa: E402
from cegt.simulate import simulate_batch  # noqa: E402


def short_name(symbol: str) -> str:
    """module.function of a numba symbol (`_ZN4cegt5fused9_steps_pyB4v1...` -> fused._steps)."""
    at = symbol.find("_ZN")
    parts, j = [], at + 3
    while at >= 0 and j < len(symbol) and symbol[j].isdigit():
        digits = re.match(r"\d+", symbol[j:]).group()
        j += len(digits)
        parts.append(symbol[j:j + int(digits)])
        j += int(digits)
    name = ".".join(parts[-2:]).removesuffix("_py") if parts else symbol[:60]
    return ("cpython wrapper " if "cpython" in parts else "") + name


def write_map(path: str) -> int:
    """perf's map of every compiled function of the loaded cegt modules; their number."""
    entries = set()
    for module in [m for name, m in sys.modules.items() if name.startswith("cegt")]:
        for dispatcher in [o for o in vars(module).values() if isinstance(o, CPUDispatcher)]:
            for compiled in dispatcher.overloads.values():
                library = compiled.library
                for function in library.get_defined_functions():
                    address = library.get_pointer_to_function(function.name)
                    if address:
                        entries.add((address, function.name))
    entries = sorted(entries)
    ends = [a for a, _ in entries[1:]] + [entries[-1][0] + 4096]
    with open(path, "w") as out:
        for (address, symbol), end in zip(entries, ends, strict=True):
            out.write(f"{address:x} {min(end - address, 1 << 20):x} {short_name(symbol)}\n")
    return len(entries)


def main(policy: str, scenario: str, runs: int, seconds: float) -> None:
    config = resolve_config(scenario, policy, runs, 0, 10.0, [])
    driver = make_policy(policy, config)
    batch = np.arange(runs)
    simulate_batch(config, driver, 0, batch).release()  # compile (from scratch) and warm up
    count = write_map(f"/tmp/perf-{os.getpid()}.map")
    data = tempfile.mktemp(suffix=".data", prefix="cegt-perf-")
    perf = subprocess.Popen(["perf", "record", "-q", "-F", "2000", "-o", data, "-p",
                             str(os.getpid())], stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    start, batches = time.process_time(), 0
    while time.process_time() - start < seconds:
        simulate_batch(config, driver, 0, batch).release()
        batches += 1
    per_batch = (time.process_time() - start) / batches
    perf.send_signal(signal.SIGINT)
    perf.wait()
    report = subprocess.run(["perf", "report", "-i", data, "--no-children", "--sort", "sym",
                             "--percent-limit", "0.4"], capture_output=True, text=True).stdout
    print(f"{scenario} x {runs} runs, {policy}: {per_batch * 1e3:.1f} ms CPU a batch "
          f"({batches} batches; {count} compiled functions mapped)")
    print("share  function (ms a batch)")
    for line in report.splitlines():
        share = re.match(r"\s*([\d.]+)%\s+\[\.\]\s+(.*)", line)
        if share:
            percent = float(share.group(1))
            print(f"{percent:5.1f}% {share.group(2).strip()} ({percent / 100 * per_batch * 1e3:.1f})")


if __name__ == "__main__":
    args = sys.argv[1:]
    main(args[0] if args else "cegt", args[1] if len(args) > 1 else "case1",
         int(args[2]) if len(args) > 2 else 1000, float(args[3]) if len(args) > 3 else 12.0)
