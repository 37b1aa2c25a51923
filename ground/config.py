"""The ground process's configuration: one frozen :class:`GroundConfig`, built once at the entry point.

``python -m ground`` (:mod:`ground.__main__`) builds it from the command line; tests build it directly. It
imports the scenario's types and the process plumbing's bus spec, nothing of the ground's parts.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sitl_formation.config.scenario import Scenario
from sitl_formation.host.procs import BusSpec


@dataclass(frozen=True)
class GroundConfig:
    scenario: Scenario
    bus: BusSpec
    out: Path
    clock: str = "lockstep"  # "lockstep" | "realtime"
    key: bytes | None = None  # the fleet key: every key of the run is derived from it and the run id
    solver: str | None = None
    ready_timeout_s: float = 30.0
    heartbeat_lost_s: float = 3.0  # sim time without a HEARTBEAT before a vehicle is marked lost
    gcs: str | None = None  # "udp:HOST:PORT": forward telemetry to a ground station (MAVProxy, QGroundControl)
    gcs_remote: bool = False  # the bridge may answer a ground station on another host (else: loopback only)
    gcs_per_vehicle: int | None = None  # vehicle N's own TCP endpoint on this + 10 (N - 1) (ground.gcs_endpoint)
    lost_after_s: float = 10.0  # lockstep: wall time to wait for a vehicle before flying on without it
    twin: bool = True  # fly the communication-based twin in process for table1.md
    figures: bool = True  # write the figures into the run folder
    attach: bool = False  # real time: join a flight under way (a restart), from the first tick not yet flown
    scenario_toml: str = ""  # the scenario's text and overrides go into events.jsonl's start event,
    overrides: dict[str, Any] = field(default_factory=dict)  # so a flight can be rebuilt from its logs
