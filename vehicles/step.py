"""One tick of one vehicle, flown: the radio's deliveries, the sensors and the radar, the brain, the frames
it sends, the plant; the tick's :class:`~sitl_formation.messages.sim.TickDone`; or a tick not flown
(:func:`coast_tick`: real time, the vehicle late).

:func:`fly_tick` is the part of a tick that ``simulate`` does too, given its collaborators (the brain, the
vehicle's simulated body, its encoder and its v2v exchange, whose radio the reports of the tick before have
already been admitted to and the tick's faults applied); it returns the tick-done message (the process adds
its counters) and the frames for telemetry. It waits for nothing and reads no clock.

It imports the brain, the vehicle's simulated body, the codec's encoder, the sim messages and the v2v
exchange; never a transport of its own, the tick gate, the faults, the ground or the command line.
"""

from __future__ import annotations

import numpy as np

from sitl_formation.brain.vehicle import VehicleBrain
from sitl_formation.messages.codec import Encoder
from sitl_formation.messages.sim import Tick, TickDone, as_input, as_state
from sitl_formation.messages.types import PeerReport
from sitl_formation.names import LEADER_MODE_CODES, MODE_CODES
from sitl_formation.sim.vehicle_sim import VehicleSim
from sitl_formation.state import IX, IY
from vehicles.v2v import V2VLink


def fly_tick(
    tick: Tick,
    truth: dict[int, list[float]],
    brain: VehicleBrain,
    body: VehicleSim,
    encoder: Encoder,
    link: V2VLink,
) -> tuple[TickDone, bytes]:
    """Fly ``tick``: ``truth`` holds the live peers' true states at ``t_k`` (what the radar sees).

    The brain gets what the radio delivers by ``t_k`` and the readings of the own sensors and the radar; its
    reports go out on v2v with a HEARTBEAT at 1 Hz of sim time and a STATUSTEXT on each mode change (the
    same frames are returned, for telemetry); the plant flies one sample under its command.
    """
    k = tick.k
    ts = body.ts
    t_ms = k * link.tick_ms
    inbox = link.deliver(t_ms)
    others = sorted(truth)
    pos = np.array([truth[p][IX : IY + 1] for p in others], dtype=float).reshape(-1, 2)
    res = brain.step(t_ms, body.readings(np.array(others, dtype=int), pos), inbox)
    frames = b"".join(encoder.report(rep) for rep in res.outbox)
    beat = k % beat_ticks(ts) == 0
    if beat:
        frames += encoder.heartbeat(heartbeat_code(brain))
    for m in res.mode_changes:
        frames += encoder.statustext(m.text())
    sent = link.publish(frames)
    frames += mission_frames(brain, encoder, res.reached, beat)  # for ground stations only: not on v2v
    x_before = body.x
    x_next = body.advance(res.command)
    done = TickDone(
        sysid=body.sysid,
        k=k,
        x=as_state(x_before),
        x_next=as_state(x_next),
        x_est=as_state(res.estimate),
        u=as_input(res.command),
        u_solver=as_input(res.solution.u[0]),
        solve_time_s=float(res.solve_time_s),
        iterations=int(res.solution.iterations),
        mode=res.mode,
        mode_changes=tuple(res.mode_changes),
        published=sent,
        delivered=len(inbox),
        slot=brain.slot,
    )
    return done, frames


def coast_tick(
    k: int,
    brain: VehicleBrain,
    body: VehicleSim,
    encoder: Encoder,
    link: V2VLink,
    speak: bool = True,
    beat: bool = False,
) -> tuple[TickDone, bytes]:
    """Tick ``k``, not flown: the vehicle is late in real time and skips to the newest tick, and this is one of
    the ticks it skips. The airframe does what an airframe does while its computer is busy: it flies on, one
    sample under the last command held; the brain's estimate is predicted across the sample (nothing measured
    or solved). ``speak`` (the last tick of a run of skipped ones): its radio still speaks, the report of the
    predicted estimate and the plan it flies on (the held command, then its latest plan shifted) goes out on
    v2v, with a HEARTBEAT if the tick is on the 1-Hz beat or ``beat`` (the run crossed one), so that its peers
    do not take a busy computer for a dead link. The ticks before it in the run say nothing: their reports
    would go out in the same instant and be superseded by it on arrival (:func:`vehicles.v2v.newest_of_each`),
    and at 50 UAVs each one costs 49 receivers. The tick-done says ``coasted``, so the ground's record has no
    gap and its solve-time figures leave the tick out; the frames are returned for telemetry."""
    command = brain.command
    x_est = brain.coast()
    plan = brain.plan() if speak else None
    frames = b""
    if plan is not None:
        frames = encoder.report(PeerReport.make(body.sysid, k * link.tick_ms, x_est, plan))
        if beat or k % beat_ticks(body.ts) == 0:
            frames += encoder.heartbeat(heartbeat_code(brain))
    sent = link.publish(frames) if frames else False
    x_before = body.x
    x_next = body.advance(command)
    done = TickDone(
        sysid=body.sysid,
        k=k,
        x=as_state(x_before),
        x_next=as_state(x_next),
        x_est=as_state(x_est),
        u=as_input(command),
        u_solver=as_input(command),
        solve_time_s=0.0,
        iterations=0,
        mode=brain.mode,
        published=sent,
        coasted=True,
        slot=brain.slot,
    )
    return done, frames


def heartbeat_code(brain: VehicleBrain) -> int:
    """The mode code of the vehicle's HEARTBEAT: a wingman's follow mode, the leader's flight mode
    (:data:`~sitl_formation.names.MODE_CODES`, :data:`~sitl_formation.names.LEADER_MODE_CODES`)."""
    flight = brain.flight_mode
    return MODE_CODES.get(brain.mode, 0) if flight is None else LEADER_MODE_CODES[flight]


def mission_frames(brain: VehicleBrain, encoder: Encoder, reached: tuple[int, ...], beat: bool) -> bytes:
    """A leader on a mission tells ground stations where it is in it: MISSION_ITEM_REACHED of each item it
    completed, and MISSION_CURRENT on the 1-Hz beat and with every item reached."""
    leader = brain.leader
    seq = leader.mission_seq if leader is not None else None
    if seq is None:
        return b""
    out = b"".join(encoder.mission_item_reached(i) for i in reached)
    if beat or reached:
        assert leader is not None
        out += encoder.mission_current(seq, len(leader.current.items))
    return out


def beat_ticks(ts_s: float) -> int:
    """Ticks between two HEARTBEATs: 1 Hz of sim time."""
    return max(1, int(round(1.0 / ts_s)))
