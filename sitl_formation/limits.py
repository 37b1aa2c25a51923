"""The bounds every receiver checks values against, in one table: the scenario, the vehicle and the ground.

A link fault's loss and latency, the range of vehicle sysids, a plan's length and a tick's contents are
checked where a scenario is validated, where ``sitl-formation link`` builds a command, where a sim-plane
message is decoded (:mod:`sitl_formation.messages.sim`: the ground's commands, the vehicle's ticks), where
the codec packs a plan and where a vehicle's radio model applies a fault; all of them read these
constants, so that a value one accepts the others accept too. This module imports nothing of
``sitl_formation``, so that everything can import it.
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

PLAN_INPUTS_MAX: Final = 500
"""The longest plan (inputs) a v2v report carries (the codec splits it over DEBUG_FLOAT_ARRAY frames): the
scenario's horizon may not exceed it, or a vehicle could not share its plan."""
TICK_MS_MIN: Final = 1
"""A tick lasts at least a millisecond: sim time travels in whole milliseconds (``time_boot_ms``)."""
V_MAX_MPS: Final = 500.0
POS_MAX_M: Final = 1e7
"""A true or reported state has |V| < V_MAX_MPS and |x|, |y| <= POS_MAX_M (north and east of home, m)."""

MAX_COMMANDS_PER_TICK: Final = 8
"""Link commands one tick carries at most: the ground relays that many a tick (the rest wait for the next)."""
MAX_QUEUED_COMMANDS: Final = 256
"""Link commands the ground holds waiting for a tick; one more is refused and counted."""
MAX_SEEN_COMMAND_IDS: Final = 4096
"""Command ids the ground remembers, to take a repeated command once (the oldest are forgotten first)."""
COMMAND_ID_MAX_CHARS: Final = 64
"""The longest string a command's id may be."""
