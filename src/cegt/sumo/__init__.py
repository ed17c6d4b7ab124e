"""The SUMO bridge (optional extra `cegt[sumo]`): run the policies inside SUMO, let SUMO judge them.

SUMO integrates the motion and detects collisions and time-to-collision; the engine still decides
(Algorithm 1 or a baseline) and scores (eq. 10-26) every step. SUMO's own car-following models
(`sumo-krauss`, `sumo-idm`) can drive the same inserted vehicles as reference drivers.

Importing this package never imports SUMO: `available()` says whether the extra is installed and
`cegt.sumo.bridge` loads libsumo when a simulation starts. See docs/sumo.md.
"""

from __future__ import annotations

from .bridge import simulate_sumo
from .extra import INSTALL_HINT, SumoError, SumoUnavailable, available

__all__ = ["INSTALL_HINT", "SumoError", "SumoUnavailable", "available", "simulate_sumo"]
