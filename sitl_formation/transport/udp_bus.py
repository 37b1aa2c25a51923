"""A :class:`~sitl_formation.transport.bus.Bus` over plain UDP on one host, with a fixed port layout.

Every process computes the same port map from ``base_port`` and the vehicle
sysids, so nobody has to talk to learn it (``B`` = ``base_port``)::

    process            port        receives                            raw / headered
    ground (255)       B           sim/done, sim/ready, sim/ctl        headered
                       B + 1       tlm                                 raw MAVLink
    vehicle s          B + 10 + 2s cmd, sim/tick                       headered
                       B + 11 + 2s v2v                                 raw MAVLink
    CLI (254)          ephemeral   nothing (it only sends sim/ctl)
    monitor (253)      B + 2       sim/status                          headered (one UDP monitor at a time)

Routing of ``publish(plane, data)``:

* ``v2v``  -> every other vehicle's v2v port, sent from the sender's own v2v port;
* ``tlm``  -> the ground's tlm port, sent from the vehicle's sim port;
* ``cmd``, ``sim/tick`` -> every (other) vehicle's sim port;
* ``sim/done``, ``sim/ready``, ``sim/ctl`` -> the ground's sim port;
* ``sim/status`` (ground only) -> the monitor port ``B + 2``.

``v2v`` and ``tlm`` datagrams are the raw bytes (plain MAVLink 2: any MAVLink tool
bound to those ports decodes them). Since they carry no run id, a receiver
accepts them only from the layout's source ports (another vehicle's v2v port,
resp. a vehicle's sim port) on ``host``. Every other plane carries a header so
one port can carry several planes::

    b"sitlf\\0" + plane + b"\\0" + str(sysid) + b"\\0" + run_id + b"\\0" + payload

A datagram with a bad header, a wrong run id, a plane that does not belong on
that port or an unknown source is dropped and counted (``dropped``,
``dropped_by_reason``), never raised. Two runs on the same ``base_port`` cannot
coexist: the second fails to bind.

Sockets: a bus binds only what its ``planes`` need (a vehicle: its v2v port if
``v2v`` is among them, its sim port if any other plane is), so a vehicle can run
its v2v plane on a separate ``UdpBus(..., planes=["v2v"])`` and close and reopen
it for a hard outage; ``close()`` releases the ports at once. There is
deliberately no ``SO_REUSEADDR``: UDP has no TIME_WAIT to skip, and on Linux it
would let a second process bind a port already in use and silently steal its
datagrams instead of failing with a clear error.

Threads: one daemon receive thread per bound port (woken by a self-pipe on
close) calls the handlers; handlers of planes that share a port are called in
arrival order on that thread, handlers of different ports concurrently. A plane
named in ``inlets`` has no thread: its port is read by whoever calls
:meth:`UdpBus.inlet`'s ``take`` (a vehicle's main loop reads its peers' v2v
datagrams itself, a tick's worth at a time, and no thread wakes per datagram);
such a port carries only that plane.
Ordering: per sender and port, loopback UDP keeps send order. Loss: none at
the sender (blocking ``sendto``) but the kernel drops datagrams when a
receiver's buffer (4 MiB requested, capped by ``net.core.rmem_max``) is full;
send errors are counted in ``send_errors``, not raised. Datagrams up to 65,507
bytes (the IPv4 limit), header included.

It imports the base bus and the limits only: no Zenoh, no message types.
"""

from __future__ import annotations

import contextlib
import errno
import select
import socket
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from sitl_formation.limits import CLI_SYSID, GROUND_SYSID, MONITOR_SYSID
from sitl_formation.transport.bus import PLANES, BaseBus, Handler, Inlet, check_plane, check_run_id

MAGIC = b"sitlf"
MAX_DATAGRAM = 65_507
RECV_BUFFER = 4 << 20

RAW_PLANES = frozenset({"v2v", "tlm"})
TO_VEHICLES = frozenset({"cmd", "sim/tick"})
TO_GROUND = frozenset({"sim/done", "sim/ready", "sim/ctl"})
MAX_VEHICLE_SYSID = 253


def monitor_port(base_port: int) -> int:
    """The port a UDP monitor binds for the ground's ``sim/status``."""
    return base_port + 2


def ground_ports(base_port: int) -> dict[str, int]:
    """The ground's ports: ``{"sim": B, "tlm": B + 1}``."""
    return {"sim": base_port, "tlm": base_port + 1}


def vehicle_ports(base_port: int, sysid: int) -> dict[str, int]:
    """Vehicle ``sysid``'s ports: ``{"sim": B + 10 + 2s, "v2v": B + 11 + 2s}``."""
    return {"sim": base_port + 10 + 2 * sysid, "v2v": base_port + 11 + 2 * sysid}


@dataclass(frozen=True)
class _Port:
    role: str  # "sim", "v2v", "tlm" or "ctl" (the CLI's ephemeral send port)
    port: int  # as configured (0: ephemeral)
    accepts: frozenset[str]  # planes that may arrive here
    raw_sources: frozenset[int]  # for a raw port: the source ports allowed to send to it


class UdpBus(BaseBus):
    """:class:`~sitl_formation.transport.bus.Bus` over UDP on ``host`` (see the module docstring).

    Args:
        run_id: names the run; carried in every headered datagram.
        sysid: 255 (ground), 254 (CLI) or one of ``sysids``.
        base_port: the port layout's origin (``B``).
        sysids: the vehicles' sysids (1..253).
        planes: the planes this bus may publish or subscribe (all by default); it
            binds only the ports they need.
        host: the IPv4 address every process binds and sends to.
        inlets: planes read through :meth:`inlet` rather than handlers; each must
            be the only plane its port accepts.

    Raises:
        ValueError: bad sysids, ports outside 1..65535, unknown planes, or planes
            that leave nothing to bind.
        OSError: a port already in use (``errno.EADDRINUSE``; the message names the
            port, its role and sysid) or not bindable on ``host``.
    """

    def __init__(
        self,
        run_id: str,
        sysid: int,
        *,
        base_port: int,
        sysids: Sequence[int],
        planes: Sequence[str] = PLANES,
        host: str = "127.0.0.1",
        inlets: Sequence[str] = (),
    ) -> None:
        super().__init__(sysid)
        self.run_id = check_run_id(run_id)
        self._run_b = self.run_id.encode()
        self.planes = frozenset(check_plane(p) for p in planes)
        self.vehicles = _check_sysids(sysids)
        if sysid not in (GROUND_SYSID, CLI_SYSID, MONITOR_SYSID) and sysid not in self.vehicles:
            raise ValueError(
                f"sysid {sysid} is neither the ground (255), the CLI (254), a monitor (253) nor one of {self.vehicles}"
            )
        if not isinstance(base_port, int) or base_port < 1:
            raise ValueError(f"base_port must be a positive int, got {base_port!r}")
        top = vehicle_ports(base_port, max(self.vehicles))["v2v"]
        if top > 65535:
            raise ValueError(f"base_port {base_port}: the port layout would reach {top} > 65535")
        self.base_port = base_port
        try:
            self.host = socket.gethostbyname(host)
        except OSError as exc:
            raise ValueError(f"udp host {host!r} does not resolve: {exc}") from None
        self._dropped: dict[str, int] = {}
        self._dropped_port: dict[tuple[str, str], int] = {}
        self._send_errors = dict.fromkeys(PLANES, 0)
        self._layout = self._plan()
        if not self._layout:
            raise ValueError(f"sysid {sysid} needs no udp port for planes {sorted(self.planes)}")
        inlet_ports: dict[str, _Port] = {}
        for plane in inlets:
            port = next((p for p in self._layout.values() if plane in p.accepts), None)
            if port is None or port.accepts != {plane}:
                raise ValueError(
                    f"udp bus of sysid {sysid}: an inlet for {plane!r} needs a port of its own "
                    f"(ports: {', '.join(f'{p.role} {sorted(p.accepts)}' for p in self._layout.values())})"
                )
            inlet_ports[plane] = port
        self._socks: dict[str, socket.socket] = {}
        self._wake_r, self._wake_w = socket.socketpair()
        try:
            for p in self._layout.values():
                self._socks[p.role] = self._bind(p)
        except BaseException:
            for s in (*self._socks.values(), self._wake_r, self._wake_w):
                s.close()
            raise
        self.ports = {role: s.getsockname()[1] for role, s in self._socks.items()}
        self._routes = self._plan_routes()
        self._inlets = {plane: _SocketInlet(self, p) for plane, p in inlet_ports.items()}
        self._threads: list[threading.Thread] = []
        for p in self._layout.values():
            if p.accepts and p not in inlet_ports.values():
                t = threading.Thread(target=self._recv_loop, args=(p,), name=f"udp-bus-{sysid}-{p.role}", daemon=True)
                self._threads.append(t)
                t.start()

    # -- layout -------------------------------------------------------------------

    def _plan(self) -> dict[str, _Port]:
        """The ports this bus binds, by role."""
        b, me, planes = self.base_port, self.sysid, self.planes
        out: dict[str, _Port] = {}
        if me == CLI_SYSID:
            if "sim/ctl" in planes:
                out["ctl"] = _Port("ctl", 0, frozenset(), frozenset())
        elif me == MONITOR_SYSID:
            if "sim/status" in planes:
                out["status"] = _Port("status", monitor_port(b), frozenset({"sim/status"}), frozenset())
        elif me == GROUND_SYSID:
            if planes & (TO_VEHICLES | TO_GROUND):
                out["sim"] = _Port("sim", ground_ports(b)["sim"], frozenset(planes & TO_GROUND), frozenset())
            if "tlm" in planes:
                sources = frozenset(vehicle_ports(b, s)["sim"] for s in self.vehicles)
                out["tlm"] = _Port("tlm", ground_ports(b)["tlm"], frozenset({"tlm"}), sources)
        else:
            if planes - {"v2v"}:
                out["sim"] = _Port("sim", vehicle_ports(b, me)["sim"], frozenset(planes & TO_VEHICLES), frozenset())
            if "v2v" in planes:
                sources = frozenset(vehicle_ports(b, s)["v2v"] for s in self.vehicles if s != me)
                out["v2v"] = _Port("v2v", vehicle_ports(b, me)["v2v"], frozenset({"v2v"}), sources)
        return out

    def _plan_routes(self) -> dict[str, tuple[socket.socket, tuple[tuple[str, int], ...], bytes]]:
        """plane -> (socket to send from, destinations, header) for the planes this bus can publish."""
        b, me, h = self.base_port, self.sysid, self.host
        routes = {}
        for plane in self.planes:
            if me == CLI_SYSID and plane != "sim/ctl":
                continue  # the CLI only sends link faults and stop to the ground
            if me == MONITOR_SYSID or (plane == "sim/status" and me != GROUND_SYSID):
                continue  # a monitor only listens; only the ground sends status
            if plane in RAW_PLANES:
                if me in (GROUND_SYSID, CLI_SYSID):
                    continue  # raw planes are sent by vehicles only (receivers check the source port)
                role = "v2v" if plane == "v2v" else "sim"
                if plane == "v2v":
                    dests = [vehicle_ports(b, s)["v2v"] for s in self.vehicles if s != me]
                else:
                    dests = [ground_ports(b)["tlm"]]
                header = b""
            else:
                role = "ctl" if me == CLI_SYSID else "sim"
                if plane == "sim/status":
                    dests = [monitor_port(b)]
                else:
                    dests = [vehicle_ports(b, s)["sim"] for s in self.vehicles if s != me and plane in TO_VEHICLES]
                    if plane in TO_GROUND and me != GROUND_SYSID:
                        dests.insert(0, ground_ports(b)["sim"])
                header = b"\0".join((MAGIC, plane.encode(), str(me).encode(), self.run_id.encode(), b""))
            if role in self._socks:
                routes[plane] = (self._socks[role], tuple((h, port) for port in dests), header)
        return routes

    def _bind(self, p: _Port) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if p.accepts:
                with contextlib.suppress(OSError):  # keep the default size
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECV_BUFFER)
            sock.bind((self.host, p.port))
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            what = f"udp port {p.port} ({p.role} of sysid {self.sysid}) on {self.host}"
            if exc.errno == errno.EADDRINUSE:
                raise OSError(errno.EADDRINUSE, f"{what} already in use") from None
            raise OSError(exc.errno, f"{what}: cannot bind: {exc.strerror}") from None
        return sock

    # -- counters -------------------------------------------------------------------

    @property
    def dropped(self) -> int:
        """Datagrams received and dropped (bad header, wrong run id, wrong plane, unknown source)."""
        with self._cond:
            return sum(self._dropped.values())

    @property
    def dropped_by_reason(self) -> dict[str, int]:
        with self._cond:
            return dict(self._dropped)

    @property
    def send_errors(self) -> dict[str, int]:
        """``sendto`` failures per plane (counted, never raised)."""
        with self._cond:
            return dict(self._send_errors)

    @property
    def dropped_by_port(self) -> dict[tuple[str, str], int]:
        """The same datagrams dropped, by ``(port role, reason)``: "sim", "tlm", "v2v", "status"."""
        with self._cond:
            return dict(self._dropped_port)

    def _drop(self, reason: str, role: str) -> None:
        with self._cond:
            self._dropped[reason] = self._dropped.get(reason, 0) + 1
            self._dropped_port[(role, reason)] = self._dropped_port.get((role, reason), 0) + 1

    # -- the Bus ------------------------------------------------------------------------

    def publish(self, plane: str, data: bytes) -> None:
        """Send ``data`` along ``plane``'s route; a no-op after ``close()``.

        Raises ``ValueError`` if this bus cannot publish ``plane`` (not in its
        ``planes``, or a raw plane from the ground/CLI) or the datagram would
        exceed 65,507 bytes.
        """
        check_plane(plane)
        if self._closed:
            return
        route = self._routes.get(plane)
        if route is None:
            raise ValueError(f"udp bus of sysid {self.sysid} (planes {sorted(self.planes)}) cannot publish {plane!r}")
        sock, dests, header = route
        payload = header + data if header else bytes(data)
        if len(payload) > MAX_DATAGRAM:
            raise ValueError(f"{plane} message of {len(data)} bytes does not fit a udp datagram ({MAX_DATAGRAM} max)")
        errors = 0
        for dest in dests:
            try:
                sock.sendto(payload, dest)
            except OSError:  # closed meanwhile, ENOBUFS, ...: a lost datagram, as on a radio
                errors += 1
        if errors:
            with self._cond:
                self._send_errors[plane] += errors
        self._count_sent(plane)

    def subscribe(self, plane: str, handler: Handler) -> None:
        """Call ``handler(data)`` (on the receive thread of the plane's port) for each message on ``plane``.

        Raises ``ValueError`` if, in the port layout, ``plane`` never reaches this bus.
        """
        check_plane(plane)
        if not any(plane in p.accepts for p in self._layout.values()):
            raise ValueError(
                f"udp bus of sysid {self.sysid} (planes {sorted(self.planes)}) never receives {plane!r}: "
                "v2v, cmd and sim/tick go to vehicles; tlm, sim/done, sim/ready and sim/ctl to the ground"
            )
        if plane in self._inlets:
            raise ValueError(f"udp bus of sysid {self.sysid}: {plane!r} is read through its inlet, not handlers")
        self._add_handler(plane, handler)

    def inlet(self, plane: str) -> Inlet:
        """The reader of ``plane``'s port (named in ``inlets`` when the bus was made): ``take`` reads
        what the socket holds, in the caller's thread."""
        check_plane(plane)
        got = self._inlets.get(plane)
        if got is None:
            raise ValueError(
                f"udp bus of sysid {self.sysid}: no inlet for {plane!r} (inlets: {sorted(self._inlets)}); "
                "name it in inlets= when the bus is made"
            )
        return got

    def close(self) -> None:
        """Stop the receive threads and release every port; idempotent; no delivery after it returns."""
        if not self._close_gate():
            return
        self._wake_w.send(b"x")
        me = threading.current_thread()
        for t in self._threads:
            if t is not me:
                t.join()
        for s in (*self._socks.values(), self._wake_r, self._wake_w):
            s.close()

    def __enter__(self) -> UdpBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- receiving ----------------------------------------------------------------------

    def _recv_loop(self, p: _Port) -> None:
        sock = self._socks[p.role]
        wake = self._wake_r
        while not self._closed:
            try:
                readable, _, _ = select.select([sock, wake], [], [])
            except (OSError, ValueError):
                return  # closed under us (only by close() called from a handler)
            if self._closed:
                return
            if sock in readable:
                for data, addr in self._datagrams(sock):
                    self._on_datagram(p, data, addr)

    def _datagrams(self, sock: socket.socket) -> Iterator[tuple[bytes, tuple[str, int]]]:
        """What ``sock`` holds now: non-blocking reads until it is empty (or closed under us)."""
        while not self._closed:
            try:
                data, addr = sock.recvfrom(65536)
            except BlockingIOError:
                return
            except ConnectionError:
                continue  # an ICMP error reported on the socket: nothing to read
            except OSError:
                return  # closed meanwhile
            yield data, addr

    def _on_datagram(self, p: _Port, data: bytes, addr: tuple[str, int]) -> None:
        got = self._accept(p, data, addr)
        if got is not None:
            self._deliver(*got)

    def _accept(self, p: _Port, data: bytes, addr: tuple[str, int]) -> tuple[str, bytes] | None:
        """``(plane, payload)`` of a datagram that passes the port's checks, else None (dropped, counted)."""
        if p.raw_sources:
            if addr[0] != self.host or addr[1] not in p.raw_sources:
                self._drop("unknown source", p.role)
                return None
            return p.role, data  # a raw port's role is its plane's name
        parts = data.split(b"\0", 4)
        if len(parts) != 5 or parts[0] != MAGIC:
            self._drop("bad header", p.role)
            return None
        _, plane_b, sender_b, run_b, payload = parts
        if run_b != self._run_b:
            self._drop("wrong run id", p.role)
            return None
        if p.role == "status" and (addr[0] != self.host or addr[1] != ground_ports(self.base_port)["sim"]):
            self._drop("unknown source", p.role)  # only the ground sends status, from its sim port
            return None
        if not sender_b.isdigit() or not 0 < int(sender_b) < 256 or int(sender_b) == self.sysid:
            self._drop("bad sender", p.role)
            return None
        plane = plane_b.decode("ascii", "replace")
        if plane not in p.accepts:
            self._drop("wrong plane", p.role)
            return None
        return plane, payload


class _SocketInlet:
    """A port read by the consumer's thread (:meth:`UdpBus.inlet`): the kernel's receive buffer is the queue
    (4 MiB requested), and what it cannot hold the kernel drops, uncounted here (``dropped`` stays 0)."""

    def __init__(self, bus: UdpBus, port: _Port) -> None:
        self._bus = bus
        self._port = port
        self.dropped = 0

    def take(self, timeout_s: float = 0.0) -> list[bytes]:
        out = self._read()
        if not out and timeout_s > 0 and not self._bus.closed:
            try:
                select.select([self._bus._socks[self._port.role], self._bus._wake_r], [], [], timeout_s)
            except (OSError, ValueError):
                return out  # closed meanwhile
            out = self._read()
        return out

    def _read(self) -> list[bytes]:
        """The payloads the socket holds now that pass the port's checks."""
        bus, p = self._bus, self._port
        out = [got[1] for data, addr in bus._datagrams(bus._socks[p.role]) if (got := bus._accept(p, data, addr))]
        if out:
            with bus._cond:
                bus._received[next(iter(p.accepts))] += len(out)  # an inlet's port accepts one plane
        return out


def bus_refusals(bus: object) -> dict[str, int]:
    """What ``bus`` dropped before a message was read, by ``"udp ROLE: reason"`` (a UDP bus: datagrams of an
    unknown source, a wrong run id, ...; ROLE is the port's: sim, tlm, v2v, status); other buses drop none
    that they could count, so: empty."""
    if not isinstance(bus, UdpBus):
        return {}
    return {f"udp {role}: {reason}": n for (role, reason), n in sorted(bus.dropped_by_port.items())}


def _check_sysids(sysids: Sequence[int]) -> tuple[int, ...]:
    out = tuple(sysids)
    if not out:
        raise ValueError("sysids must name at least one vehicle")
    for s in out:
        if not isinstance(s, int) or not 0 < s <= MAX_VEHICLE_SYSID:
            raise ValueError(f"vehicle sysid {s!r} must be an int in 1..{MAX_VEHICLE_SYSID}")
    if len(set(out)) != len(out):
        raise ValueError(f"vehicle sysids {out} repeat")
    return out
