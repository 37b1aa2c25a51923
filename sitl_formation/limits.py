"""The bounds every receiver checks values against, in one table: the scenario, the vehicle and the ground.

A link fault's loss and latency, and the range of vehicle sysids, are checked where a scenario is
validated, where ``sitl-formation link`` builds a command, where the ground accepts one and where a
vehicle's radio model applies one; all of them read these constants, so that a value one accepts the
others accept too. This module imports nothing of ``sitl_formation``, so that everything can import it.
"""

from __future__ import annotations

from typing import Final

LOSS_MAX: Final = 1.0
"""A link's loss probability lies in [0, LOSS_MAX]."""
MAX_LATENCY_S: Final = 3600.0
"""The longest radio latency a scenario or a runtime command may ask for, s (beyond it a flight has no link
in any sense; its milliseconds stay far inside a float's integers)."""
SYSID_MIN: Final = 1
SYSID_MAX: Final = 250
"""Vehicle sysids lie in [SYSID_MIN, SYSID_MAX]; the monitor, the CLI and the ground have the sysids below."""
MONITOR_SYSID: Final = 253
CLI_SYSID: Final = 254
GROUND_SYSID: Final = 255
"""The sysids of the processes that are not vehicles: the monitor, the CLI clients (``link``, ``stop``) and the ground."""
