"""The optional extra `cegt[commonroad]`: whether commonroad-io is installed, and the one error of
the real-traffic package (a ConfigError, so the CLI prints it in one line with exit code 2)."""

from __future__ import annotations

import importlib.util

from ..config import ConfigError

INSTALL_HINT = "pip install 'cegt[commonroad]' (commonroad-io)"


class SceneError(ConfigError):
    """A CommonRoad file cannot be used: unreadable, not a highway, no vehicles, the extra missing;
    the message names the file and what was found."""


def available() -> bool:
    """Whether commonroad-io can be imported (its metadata only is looked up)."""
    try:
        return importlib.util.find_spec("commonroad") is not None
    except (ImportError, ValueError):  # a module set to None in sys.modules, a broken install
        return False


def require(what: str) -> None:
    """SceneError naming `what` when commonroad-io is missing."""
    if not available():
        raise SceneError(f"{what}: reading CommonRoad scenarios needs commonroad-io, which is not "
                         f"installed; {INSTALL_HINT}")
