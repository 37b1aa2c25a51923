"""The ground's record of a flight while it flies: ``flight.tlog`` and ``events.jsonl``, and the telemetry decoder.

Every telemetry frame that passes the decoder's checks is written to the tlog, a datagram's frames in one
write, with a GLOBAL_POSITION_INT of every vehicle report for the map
(:func:`~sitl_formation.analysis.flightlog.global_position_frame`); every tick-done's true state goes in as a
truth frame of the simulator's component; link, mode and supervisor events go to ``events.jsonl`` (and a line
to stderr). In lockstep the tlog's record stamps are sim time on the flight's start (see
:mod:`sitl_formation.messages.tlog`): a truth frame's is its tick's, a telemetry datagram's the sim time of
the report in it; in real time they are the wall clock's. One lock covers the decoder, the tlog and the
events file, which the transport's threads share. It imports the MAVLink codec, the tlog writer and the
flight log's frame helpers, never a transport, the supervisor or the command line.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Callable, Collection, Sequence
from pathlib import Path
from typing import IO, Any

from sitl_formation.analysis.flightlog import SIM_COMPID, global_position_frame, position_encoder, truth_values
from sitl_formation.config.scenario import Home
from sitl_formation.limits import GROUND_SYSID
from sitl_formation.messages.codec import Decoded, Decoder, Encoder, ReportDecoded
from sitl_formation.messages.sim import TickDone
from sitl_formation.messages.tlog import TlogWriter, sim_stamp_us

Rejected = dict[tuple[str, int | None], int]
"""The telemetry decoder's refusals, by (reason, sysid)."""


class FlightLog:
    """The tlog, the events file and the telemetry decoder of one ground (thread-safe).

    ``ids``: the vehicles whose truth and positions it logs; ``home``: the map's origin; ``mav_key``: the
    run's MAVLink key (None: unsigned); ``sim_stamps``: stamp records with sim time (lockstep)."""

    def __init__(self, ids: Collection[int], home: Home, mav_key: bytes | None, sim_stamps: bool) -> None:
        self.home = home
        self.sim_stamps = sim_stamps
        self.lock = threading.Lock()
        self._truth_enc = {s: Encoder(s, SIM_COMPID, mav_key, link_id=s % 256) for s in ids}
        self._position_enc = {s: position_encoder(s, mav_key) for s in ids}
        self._decoder = Decoder(mav_key, own_sysid=GROUND_SYSID, on_frame=self._keep_frame)
        self._tlog: TlogWriter | None = None
        self._events: IO[str] | None = None
        self._frames: list[bytes] = []  # the frames of the telemetry datagram being taken, to log
        self._frames_logged: dict[int, int] = {}
        # the flight's wall-clock start (us, floored to the ms), set at the start event; in lockstep the tlog's
        # stamps are it + sim time, and the twin's log is stamped on it in either clock
        self.epoch_us: int | None = None

    def open(self, tlog: TlogWriter, events: Path | None = None) -> None:
        """Log to ``tlog`` and append events to the file ``events`` (None: events go to stderr only)."""
        with self.lock:
            self._tlog = tlog
            self._events = open(events, "a") if events is not None else None  # noqa: SIM115 (closed in close)

    def begin(self, epoch_us: int) -> None:
        """The flight starts at ``epoch_us`` (wall clock, floored to the ms): in lockstep, stamps are it + sim time."""
        self.epoch_us = epoch_us

    @property
    def tlog_path(self) -> Path | None:
        """The tlog it writes (None: none open)."""
        return self._tlog.path if self._tlog is not None else None

    def close(self) -> None:
        """Close the tlog and the events file; what comes later is not logged."""
        with self.lock:
            if self._tlog is not None:
                self._tlog.close()
            if self._events is not None:
                self._events.close()
            self._tlog = self._events = None

    def event(self, kind: str, **fields: Any) -> None:
        """A line of ``events.jsonl`` (with the wall time), and one of stderr."""
        line = json.dumps({"event": kind, "wall_time": time.time(), **fields})
        with self.lock:
            if self._events is not None:
                self._events.write(line + "\n")
                self._events.flush()
        if kind != "mode":
            brief = {k: v for k, v in fields.items() if k != "scenario_toml"}
            print(f"ground: {kind} {json.dumps(brief)}", file=sys.stderr, flush=True)
        else:
            print(
                f"ground: {fields['sysid']}: leader {fields['peer']} -> {fields['mode']} at {fields['t_s']:.1f} s",
                file=sys.stderr,
                flush=True,
            )

    def telemetry(
        self, data: bytes, now_ms: int, forward: Callable[[list[Decoded]], None] | None = None
    ) -> tuple[list[Decoded], Rejected]:
        """Decode a telemetry datagram and log what passes: its frames and a position of each report, stamped
        with the latest report's sim time (none: ``now_ms``, the latest tick issued). ``forward`` gets the
        decoded items under the lock (the GCS bridge). The items, and the decoder's refusals so far."""
        with self.lock:
            items = self._decoder.feed(data)  # every frame that passes its checks is kept by _keep_frame
            if self._tlog is not None:  # and written here, the datagram's frames in one write (and syscall)
                t_ms = self._positions(items)
                self._tlog.write_many(self._frames, self.stamp(now_ms if t_ms is None else t_ms))
            self._frames = []
            rejected: Rejected = {key: n for key, n in self._decoder.rejected.items()}
            if forward is not None:
                forward(items)
        return items, rejected

    def _positions(self, items: list[Decoded]) -> int | None:
        """Queue a GLOBAL_POSITION_INT of each report among ``items`` (lock held); the latest sim time of those
        reports, None if there is none."""
        t_ms: int | None = None
        for item in items:
            if not isinstance(item, ReportDecoded) or item.report.sysid not in self._position_enc:
                continue
            r = item.report
            try:
                frame = global_position_frame(self._position_enc[r.sysid], r, self.home)
            except ValueError:  # values no frame can carry: the decoder delivers none such
                continue
            self._frames.append(frame)
            self._frames_logged[r.sysid] = self._frames_logged.get(r.sysid, 0) + 1
            t_ms = r.time_ms if t_ms is None else max(t_ms, r.time_ms)
        return t_ms

    def _keep_frame(self, frame: bytes) -> None:
        if self._tlog is not None:
            self._frames.append(frame)
            self._frames_logged[frame[5]] = self._frames_logged.get(frame[5], 0) + 1

    def frames(self, frames: Sequence[bytes], t_ms: int) -> None:
        """Log frames of the ground stations' traffic (their orders and the answers) at sim time ``t_ms``."""
        with self.lock:
            if self._tlog is not None and frames:
                self._tlog.write_many(list(frames), self.stamp(t_ms))

    def truth(self, msg: TickDone, tick_ms: int) -> None:
        """Log a tick-done's true state as a truth frame of its tick."""
        t_ms = msg.k * tick_ms
        frame = self._truth_enc[msg.sysid].truth(t_ms, truth_values(msg))
        with self.lock:
            if self._tlog is not None:
                self._tlog.write(frame, self.stamp(t_ms))

    def stamp(self, t_ms: int) -> int | None:
        """The tlog stamp of what happened at sim time ``t_ms``: lockstep, the epoch plus it; else None (the
        wall clock's, when it is written)."""
        if self.sim_stamps and self.epoch_us is not None:
            return sim_stamp_us(self.epoch_us, t_ms)
        return None

    def refusals(self) -> dict[str, int]:
        """The telemetry decoder's refusals, by ``tlm: REASON``."""
        out: dict[str, int] = {}
        with self.lock:
            for (reason, _), n in self._decoder.rejected.items():
                out[f"tlm: {reason}"] = out.get(f"tlm: {reason}", 0) + n
        return out

    def frames_logged(self) -> dict[int, int]:
        """Telemetry frames (positions included) written to the tlog, by sysid."""
        with self.lock:
            return dict(self._frames_logged)
