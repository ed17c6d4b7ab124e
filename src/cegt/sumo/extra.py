"""Whether the optional SUMO extra is installed, and the errors the bridge raises.

The bottom of the sumo package (bridge and network import it, the package re-exports it); it never
imports SUMO itself.
"""

from __future__ import annotations

import importlib.util

INSTALL_HINT = 'pip install "cegt[sumo]"'


class SumoError(RuntimeError):
    """SUMO, libsumo or netconvert failed; the message says what SUMO reported."""


class SumoUnavailable(SumoError):
    """The optional SUMO extra (eclipse-sumo and libsumo) is not installed."""


def available() -> bool:
    """True when both libsumo and the eclipse-sumo wheel (SUMO_HOME, netconvert) are importable."""
    try:
        return all(importlib.util.find_spec(name) is not None for name in ("libsumo", "sumo"))
    except (ImportError, ValueError):
        return False
