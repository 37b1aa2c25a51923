"""One vehicle's own MAVLink endpoint: a TCP server a ground station connects to, as to an ArduPilot SITL.

``run --gcs-per-vehicle`` gives vehicle N a TCP server on ``127.0.0.1:`` :func:`endpoint_port` ``(N)``, that
is 5760 + 10 (N - 1), the port ``sim_vehicle.py -I N-1`` serves (``mavproxy.py --master tcp:127.0.0.1:5770``
is vehicle 2). On it the ground station meets that vehicle alone: its telemetry, its parameters, and the
same orders, refusals, budgets and counters as on the fleet relay (:class:`~ground.gcs.GcsBridge`, whose
handlers it runs: this class changes only the transport). It is unsigned, as ground stations hold no fleet
key, and it reaches the flight only through the ground's desk of orders.

At most :data:`MAX_CLIENTS` ground stations at once (one more is closed at once and counted); each has its own
stream decoder (a frame cut between two reads is completed by the next) and an outgoing buffer of at most
:data:`MAX_BUFFER` bytes: telemetry to a client that does not read is dropped (counted), never queued
without bound. Nothing a client sends, or how it closes, ends the thread.
"""

from __future__ import annotations

import select
import socket
import threading
from collections.abc import Collection, Sequence
from typing import Any

from ground.gcs import POLL_S, Address, GcsBridge, _msg_name
from sitl_formation.messages.codec import Decoded, Decoder

BASE_PORT = 5760
"""Vehicle 1's port, as ArduPilot SITL's instance 0."""
PORT_STEP = 10
"""Vehicle N's port is BASE_PORT + PORT_STEP (N - 1), as sim_vehicle.py's instances."""
MAX_CLIENTS = 4
MAX_BUFFER = 256 * 1024
"""Bytes queued to one client at most; telemetry beyond it is dropped."""
ALL = ("all clients",)
"""The address the bridge's telemetry goes to: every connected client."""


def endpoint_port(sysid: int, base: int = BASE_PORT) -> int:
    """The TCP port of vehicle ``sysid``'s endpoint."""
    return base + PORT_STEP * (sysid - 1)


def endpoint_problem(sysids: Collection[int], base: int) -> str | None:
    """Why the endpoints of ``sysids`` from ``base`` cannot be: a port beyond 65535, or below 1024."""
    top = endpoint_port(max(sysids), base)
    if base < 1024 or top > 65535:
        return f"--gcs-per-vehicle {base}: the ports {base}..{top} (5760 + 10 (N - 1)) must be within 1024..65535"
    return None


class GcsEndpoint(GcsBridge):
    """Vehicle ``sysid``'s endpoint on ``tcpin:HOST:PORT`` (the other arguments: :class:`GcsBridge`'s)."""

    def __init__(self, host: str, port: int, scenario: Any, sysid: int, **kw: Any) -> None:
        self._listen_at = (host, int(port))
        super().__init__(f"tcpin:{host}:{port}", scenario, sysids=(sysid,), **kw)
        self.sysid = sysid
        self._server: socket.socket | None = None
        self._clients: dict[Address, socket.socket] = {}
        self._decoders: dict[Address, Decoder] = {}
        self._out: dict[Address, bytearray] = {}
        self.connections = 0
        """Ground stations that connected (counted, also those refused for MAX_CLIENTS)."""

    def _parse(self, target: str) -> tuple[str, int]:
        return self._listen_at

    @property
    def rejected(self) -> Any:
        out = dict(self._decoder.rejected)
        for d in list(self._decoders.values()):
            for key, n in dict(d.rejected).items():
                out[key] = out.get(key, 0) + n
        return out

    def start(self) -> None:
        """Listen (OSError, one line naming the port, if it is taken) and start the thread."""
        if self._closed:
            raise RuntimeError("a closed endpoint cannot be started again")
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            server.bind(self._listen_at)
            server.listen(MAX_CLIENTS)
            server.setblocking(False)
        except OSError as e:
            server.close()
            host, port = self._listen_at
            raise OSError(e.errno, f"vehicle {self.sysid}'s endpoint tcp:{host}:{port}: {e.strerror}") from None
        with self._lock:
            self._server = server
            self._sock = server  # the bridge's "started" and "running" read it
            self._dest = ALL
        self._thread = threading.Thread(target=self._run, name=f"gcs-endpoint {self.sysid}", daemon=True)
        self._thread.start()

    def _close_sockets(self) -> None:
        for c in self._clients.values():
            c.close()
        self._clients.clear()
        if self._server is not None:
            self._server.close()
        self._server = self._sock = None

    # --- the transport ------------------------------------------------------------------------------

    def _feed(self, data: bytes, addr: Address) -> list[Decoded]:
        dec = self._decoders.get(addr)
        return dec.feed(data) if dec is not None else []

    def _send(self, frames: Sequence[bytes], addr: Address) -> None:
        """Queue ``frames`` to ``addr`` (or every client, :data:`ALL`); written as the sockets take them."""
        to = list(self._clients) if addr == ALL else [addr] if addr in self._clients else []
        for f in frames:
            for a in to:
                buf = self._out[a]
                if len(buf) + len(f) > MAX_BUFFER:
                    self.dropped["frame (a client that does not read)"] += 1
                    continue
                buf += f
            if to:
                self.sent[_msg_name(f)] += 1
        for a in to:
            self._flush(a)

    def _flush(self, addr: Address) -> None:
        sock, buf = self._clients.get(addr), self._out.get(addr)
        if sock is None or buf is None or not buf:
            return
        try:
            n = sock.send(buf)
        except BlockingIOError:
            return
        except OSError:
            self._drop(addr)
            return
        del buf[:n]

    def _drop(self, addr: Address) -> None:
        sock = self._clients.pop(addr, None)
        self._out.pop(addr, None)
        self._decoders.pop(addr, None)
        if sock is not None:
            sock.close()

    def _accept(self) -> None:
        assert self._server is not None
        try:
            sock, addr = self._server.accept()
        except (BlockingIOError, InterruptedError):
            return
        self.connections += 1
        if len(self._clients) >= MAX_CLIENTS:
            self.refused["too many ground stations"] += 1
            sock.close()
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        a = tuple(addr)
        with self._lock:
            self._clients[a] = sock
            self._out[a] = bytearray()
            self._decoders[a] = Decoder(key=None, stream=True, on_frame=self._count_received)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                server = self._server
                if server is None:
                    break
                with self._lock:
                    clients = dict(self._clients)
                    writing = [s for a, s in clients.items() if self._out.get(a)]
                readable, _, _ = select.select([server, *clients.values()], writing, [], POLL_S)
                for sock in readable:
                    if sock is server:
                        self._accept()
                        continue
                    addr = next(a for a, s in clients.items() if s is sock)
                    try:
                        data = sock.recv(65536)
                    except BlockingIOError:
                        continue
                    except OSError:  # reset by the peer, or any other end of it
                        data = b""
                    if not data:  # the ground station went away
                        with self._lock:
                            self._drop(addr)
                        continue
                    self._on_datagram(data, addr)
                with self._lock:
                    for a in list(self._clients):
                        self._flush(a)
                now = self._wall()
                if now - self._last_pump >= POLL_S or now < self._last_pump:
                    with self._lock:
                        self._pump(now)
                    self._say_later()
            except Exception as e:  # nothing may end the thread but close()
                self._error(f"thread: {type(e).__name__}")
                self._stop.wait(POLL_S)
