"""Every vehicle of a scenario in one process, over the in-memory v2v bus.

The same brain (:class:`~sitl_formation.brain.vehicle.VehicleBrain`) and the same radio
model the multi-process stack uses; the plant, the sensors and the radar live
here instead of in a vehicle process. Each tick ``t_k = k Ts``:

1. link faults due by ``t_k`` change the radio model, and the leader takes the commands of tick ``k``
   (the scenario's ``[[commands]]``);
2. every vehicle reads its own sensors and its radar (true positions of the
   others, the sim plane) and the reports the bus delivers by ``t_k``;
3. every brain steps and broadcasts its report, stamped ``t_k``;
4. every plant integrates one sample under the command it was given.

Random streams are per vehicle and per purpose, ``default_rng([seed, purpose,
sysid])`` (1 plant, 2 own sensors, 3 radar; the radio uses 4), so a vehicle's
noise never depends on how many others fly or in which order they are stepped.

It imports the brain, the plant, the scenario and the in-memory bus: no real transport, no process, no command line.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sitl_formation.brain.vehicle import VehicleBrain, brain_config
from sitl_formation.brain.warmup import warmup
from sitl_formation.config.scenario import Scenario, commands_due
from sitl_formation.control.problem import SolveInputs
from sitl_formation.messages.types import PeerReport
from sitl_formation.sim.record import FlightRecord, LinkEvent, VehicleTrace, desired_positions, leader_reference
from sitl_formation.sim.vehicle_sim import VehicleSim
from sitl_formation.state import IX, IY
from sitl_formation.transport.memory import MemoryBus
from sitl_formation.transport.radio import RadioModel

__all__ = [
    "FlightRecord",
    "SolveCall",
    "LinkEvent",
    "VehicleTrace",
    "desired_positions",
    "leader_reference",
    "simulate",
]  # the record's types and its reference (in .record since they need no numba), and the simulator


@dataclass(frozen=True, eq=False)
class SolveCall:
    """One solver call of a flight, as flown: the vehicle, the tick, what the solver was given (the problem
    too), and the iterations it took (a replay of the call takes as many)."""

    sysid: int
    tick: int
    inputs: SolveInputs
    iterations: int


def simulate(
    scenario: Scenario,
    *,
    solver: str | None = None,
    timer: Callable[[], float] = time.perf_counter,
    progress: Callable[[int, int], None] | None = None,
    solve_calls: list[SolveCall] | None = None,
) -> FlightRecord:
    """Fly ``scenario`` in process and return its record. ``progress(k, n)`` is called every tick; every
    solver call is appended to ``solve_calls`` (tick by tick, in the scenario's order of vehicles) when it is given."""
    wall0 = time.perf_counter()
    warmup()
    ts = scenario.ts_s
    tick_ms = int(round(ts * 1000.0))
    n = scenario.n_steps
    specs = scenario.vehicles
    ids = np.array([v.sysid for v in specs], dtype=int)
    brains = {v.sysid: VehicleBrain(brain_config(scenario, v.sysid, solver), timer) for v in specs}
    sims = {v.sysid: VehicleSim(scenario, v.sysid) for v in specs}
    radio = RadioModel(ids.tolist(), scenario.seed, scenario.link.loss, scenario.link.latency_s)
    bus: MemoryBus[PeerReport] = MemoryBus(radio, tick_ms)
    traces = {
        v.sysid: VehicleTrace(
            sysid=v.sysid,
            role=v.role,
            slot_m=v.slot_m,
            follows=v.follows,
            x_true=np.empty((n + 1, 4)),
            x_est=np.empty((n, 4)),
            u=np.empty((n, 2)),
            u_solver=np.empty((n, 2)),
            solve_time_s=np.empty(n),
            iterations=np.empty(n, dtype=int),
            mode=[None] * n,
            delivered=np.zeros(n, dtype=int),
            slots=np.tile(v.slot_m, (n, 1)) if v.slot_m is not None else None,
        )
        for v in specs
    }
    x_true = np.stack([sims[int(s)].x for s in ids])  # (M, 4), row i is ids[i]: the sim plane
    for i, s in enumerate(ids):
        traces[int(s)].x_true[0] = x_true[i]
    faults = sorted(scenario.faults, key=lambda f: f.at_s)
    next_fault = 0
    events: list[LinkEvent] = []

    for k in range(n):
        t_ms = k * tick_ms
        while next_fault < len(faults) and int(round(faults[next_fault].at_s * 1000.0)) <= t_ms:
            f = faults[next_fault]
            radio.apply(f.action, f.from_sysid, f.to_sysid, f.loss, f.latency_s)
            events.append(LinkEvent(t_ms, f.action, f.from_sysid, f.to_sysid, f.loss, f.latency_s))
            next_fault += 1
        for c in commands_due(scenario.commands, k, scenario.ts_s):  # before the step
            brains[c.to(scenario.leader.sysid)].order(c.order)
        inboxes = bus.deliver(t_ms)
        commands = np.empty((len(ids), 2))
        for i, s in enumerate(ids):
            sid = int(s)
            others = ids != s
            readings = sims[sid].readings(ids[others], x_true[others, IX : IY + 1])
            res = brains[sid].step(t_ms, readings, inboxes[sid])
            for rep in res.outbox:
                bus.broadcast(sid, rep, t_ms)
            tr = traces[sid]
            tr.x_est[k] = res.estimate
            tr.u[k] = res.command
            tr.u_solver[k] = res.solution.u[0]
            tr.solve_time_s[k] = res.solve_time_s
            tr.iterations[k] = res.solution.iterations
            tr.mode[k] = res.mode
            tr.delivered[k] = len(inboxes[sid])
            tr.mode_changes.extend(res.mode_changes)
            slot = brains[sid].slot
            if tr.slots is not None and slot is not None:
                tr.slots[k] = slot
            if solve_calls is not None and res.solve_inputs is not None:
                solve_calls.append(SolveCall(sid, k, res.solve_inputs, res.solution.iterations))
            commands[i] = res.command
        for i, s in enumerate(ids):
            x_true[i] = sims[int(s)].advance(commands[i])
            traces[int(s)].x_true[k + 1] = x_true[i]
        if progress is not None:
            progress(k + 1, n)

    return FlightRecord(
        scenario=scenario,
        solver=solver or scenario.control.solver,
        t_s=np.arange(n, dtype=np.float64) * ts,
        vehicles=traces,
        v2v=bus.counts.as_dict(),
        link_events=events,
        wall_time_s=time.perf_counter() - wall0,
    )
