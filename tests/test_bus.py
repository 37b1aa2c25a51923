"""The three process buses (Zenoh, UDP, in-process) against the Bus contract, and each one's own edges.

No test sleeps to wait for a delivery: receivers put what they get in a queue and
the test waits on it with a timeout, failing on timeout. Zenoh pub/sub does not
buffer, so before a test relies on a route it *settles* it: it publishes a probe
until every receiver has seen one (probes are then ignored).
"""

from __future__ import annotations

import errno
import json
import os
import queue
import random
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from sitl_formation.launch.launcher import free_tcp_port, free_udp_base
from sitl_formation.limits import CLI_SYSID, GROUND_SYSID, MONITOR_SYSID
from sitl_formation.transport.bus import PLANES, BaseBus, Inlet
from sitl_formation.transport.local_bus import LocalNetwork
from sitl_formation.transport.udp_bus import UdpBus, bus_refusals, ground_ports, monitor_port, vehicle_ports
from sitl_formation.transport.zenoh_bus import ZenohBus, build_config

REPO = Path(__file__).resolve().parents[1]
TIMEOUT = 10.0
BURST_TIMEOUT = 60.0  # a 1000-message burst (test_v2v_burst_of_500_keeps_order_per_sender)
PROBE = b"\xffprobe"
END = b"\xffend"
VEHICLES = (1, 2, 3)
RECEIVES = {  # what each role subscribes to (the UDP layout routes exactly these)
    "vehicle": ("v2v", "cmd", "sim/tick"),
    "ground": ("tlm", "sim/done", "sim/ready", "sim/ctl"),
    "monitor": ("sim/status",),
}


# -- helpers -----------------------------------------------------------------------


class Recorder:
    """A handler that queues what it receives (probes aside)."""

    def __init__(self) -> None:
        self.q: queue.Queue[bytes] = queue.Queue()
        self.probed = threading.Event()
        self.calls = 0

    def __call__(self, data: bytes) -> None:
        self.calls += 1
        if data == PROBE:
            self.probed.set()
        else:
            self.q.put(data)

    def take(self, n: int, timeout: float = TIMEOUT) -> list[bytes]:
        out = []
        deadline = time.monotonic() + timeout
        for i in range(n):
            try:
                out.append(self.q.get(timeout=max(0.0, deadline - time.monotonic())))
            except queue.Empty:
                pytest.fail(f"timed out after {timeout} s with {i} of {n} messages")
        return out

    def until_end(self, timeout: float = TIMEOUT) -> list[bytes]:
        """Everything received before the END marker."""
        out = []
        deadline = time.monotonic() + timeout
        while True:
            try:
                item = self.q.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                pytest.fail(f"timed out after {timeout} s waiting for the end marker; got {len(out)} messages")
            if item == END:
                return out
            out.append(item)

    def empty(self) -> bool:
        return self.q.empty()


def settle(pub: BaseBus, plane: str, recorders: list[Recorder], timeout: float = TIMEOUT) -> int:
    """Publish probes on ``plane`` until every recorder has seen one (Zenoh declarations propagate asynchronously).

    Returns how many probes it published.
    """
    deadline = time.monotonic() + timeout
    n = 0
    while True:
        pub.publish(plane, PROBE)
        n += 1
        if all(r.probed.wait(0.02) for r in recorders):
            return n
        if time.monotonic() > deadline:
            pytest.fail(f"{plane} from sysid {pub.sysid} never reached every subscriber within {timeout} s")


class World:
    """Builds buses of one transport that can hear each other; closes them all at the end."""

    kind = ""

    def __init__(self) -> None:
        self.buses: list[BaseBus] = []

    def bus(self, sysid: int, **kw: object) -> BaseBus:
        b = self._make(sysid, **kw)
        self.buses.append(b)
        return b

    def _make(self, sysid: int, **kw: object) -> BaseBus:
        raise NotImplementedError

    def close(self) -> None:
        for b in self.buses:
            b.close()


class LocalWorld(World):
    kind = "local"

    def __init__(self) -> None:
        super().__init__()
        self.net = LocalNetwork()

    def _make(self, sysid: int, **kw: object) -> BaseBus:
        return self.net.bus(sysid)


class ZenohWorld(World):
    kind = "zenoh"
    mode = "peer"  # the buses' mode

    def __init__(self) -> None:
        super().__init__()
        self.run_id = f"t{random.randrange(10**9)}"
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.rendezvous = self._rendezvous(self.endpoint)

    def _rendezvous(self, endpoint: str) -> Any:
        """What the buses connect to, listening on ``endpoint`` (closed with the world)."""
        return ZenohBus.rendezvous(endpoint)

    def _make(self, sysid: int, **kw: object) -> BaseBus:
        return ZenohBus(self.run_id, sysid, connect=[self.endpoint], connect_timeout_s=TIMEOUT, mode=self.mode, **kw)  # type: ignore[arg-type]


class RouterProcess:
    """The router process ``sitl-formation run`` starts for a routed run, here for a test's buses."""

    def __init__(self, endpoint: str) -> None:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl_formation.transport.zenoh_router", "--listen", endpoint],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            start_new_session=True,
        )
        try:
            first = _lines(self.proc).get(timeout=30)
        except queue.Empty:
            first = None
        if first != "READY router":
            self.close()
            pytest.fail(f"the router did not start: {first!r}")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=TIMEOUT)
        for f in (self.proc.stdout, self.proc.stderr):
            if f is not None:
                f.close()


class RoutedZenohWorld(ZenohWorld):
    """Client buses that reach each other through a router process (``run``'s topology for large fleets)."""

    mode = "client"

    def _rendezvous(self, endpoint: str) -> Any:
        return RouterProcess(endpoint)

    def close(self) -> None:
        super().close()
        self.rendezvous.close()


class UdpWorld(World):
    kind = "udp"

    def __init__(self) -> None:
        super().__init__()
        self.run_id = f"t{random.randrange(10**9)}"
        self.base = free_udp_base(VEHICLES)

    def _make(self, sysid: int, **kw: object) -> BaseBus:
        return UdpBus(self.run_id, sysid, base_port=self.base, sysids=VEHICLES, **kw)  # type: ignore[arg-type]


WORLDS: dict[str, Callable[[], World]] = {
    "local": LocalWorld,
    "zenoh": ZenohWorld,
    "zenoh-routed": RoutedZenohWorld,
    "udp": UdpWorld,
}


@pytest.fixture(params=list(WORLDS))
def world(request: pytest.FixtureRequest) -> Iterator[World]:
    w = WORLDS[request.param]()
    try:
        yield w
    finally:
        w.close()


@pytest.fixture
def zworld() -> Iterator[ZenohWorld]:
    w = ZenohWorld()
    try:
        yield w
    finally:
        w.close()


@pytest.fixture
def uworld() -> Iterator[UdpWorld]:
    w = UdpWorld()
    try:
        yield w
    finally:
        w.close()


def payloads(seed: int) -> list[bytes]:
    rng = random.Random(seed)
    return [
        b"hello",
        b"",
        b"sitlf\x00sim/tick\x00255\x00other\x00",  # looks like a header: must arrive as is
        rng.randbytes(rng.randint(1000, 2000)),
        rng.randbytes(rng.randint(1000, 2000)),
        rng.randbytes(60_000),
    ]


# -- the contract, for every transport ------------------------------------------------

ROUTES = [  # publisher, plane, the subscribers it must reach
    (1, "v2v", [2, 3]),
    (2, "v2v", [1, 3]),
    (GROUND_SYSID, "cmd", [1, 2, 3]),
    (GROUND_SYSID, "sim/tick", [1, 2, 3]),
    (1, "tlm", [GROUND_SYSID]),
    (2, "sim/done", [GROUND_SYSID]),
    (3, "sim/ready", [GROUND_SYSID]),
    (CLI_SYSID, "sim/ctl", [GROUND_SYSID]),
    (GROUND_SYSID, "sim/status", [MONITOR_SYSID]),
]


def test_every_plane_reaches_its_subscribers_intact_and_not_the_sender(world: World) -> None:
    buses = {s: world.bus(s) for s in (*VEHICLES, GROUND_SYSID, CLI_SYSID, MONITOR_SYSID)}
    rec: dict[tuple[int, str], Recorder] = {}
    for s, b in buses.items():
        role = {GROUND_SYSID: "ground", MONITOR_SYSID: "monitor"}.get(s, "vehicle" if s in VEHICLES else None)
        for plane in RECEIVES.get(role, ()):  # type: ignore[arg-type]
            rec[s, plane] = Recorder()
            b.subscribe(plane, rec[s, plane])
    for n, (src, plane, dsts) in enumerate(ROUTES):
        targets = [rec[d, plane] for d in dsts]
        settle(buses[src], plane, targets)
        sent = payloads(n)
        for p in sent:
            buses[src].publish(plane, p)
        buses[src].publish(plane, END)
        for d in dsts:
            assert rec[d, plane].until_end() == sent, f"{plane} {src}->{d}"
        if (src, plane) in rec:  # the sender subscribes its own plane: it heard nothing of its own
            assert rec[src, plane].empty(), f"sysid {src} heard its own {plane}"
    # (2, "v2v") came after (1, "v2v"): had vehicle 1 heard its own frames, they would precede vehicle 2's
    # in its queue and break the until_end() equality above
    assert all(b.handler_errors == 0 for b in buses.values())


def test_v2v_burst_of_500_keeps_order_per_sender(world: World) -> None:
    a, b, c = (world.bus(s) for s in VEHICLES)
    rb, rc = Recorder(), Recorder()
    b.subscribe("v2v", rb)
    c.subscribe("v2v", rc)
    probes_a = settle(a, "v2v", [rb, rc])
    probes_c = settle(c, "v2v", [rb])
    rng = random.Random(7)
    sent_a = [struct.pack(">I", i) + rng.randbytes(rng.randint(50, 600)) for i in range(500)]
    sent_c = [b"c" + struct.pack(">I", i) for i in range(500)]
    for x, y in zip(sent_a, sent_c, strict=True):
        a.publish("v2v", x)
        c.publish("v2v", y)
    # A burst on a shared machine: every plane BLOCKs (Zenoh drops nothing unless a link stalls for 5 s and
    # is closed), so a receiver starved of CPU by another test's compile is late; it gets BURST_TIMEOUT.
    got_b = rb.take(1000, timeout=BURST_TIMEOUT)
    assert [m for m in got_b if not m.startswith(b"c")] == sent_a
    assert [m for m in got_b if m.startswith(b"c")] == sent_c
    assert rc.take(500, timeout=BURST_TIMEOUT) == sent_a
    # counters: every probe went before the burst from the same sender, so all have been handled by now
    assert a.sent["v2v"] == probes_a + 500 and c.sent["v2v"] == probes_c + 500
    assert b.received["v2v"] == rb.calls >= 1000


def _inlet_bus(world: World, sysid: int) -> BaseBus:
    """A vehicle bus whose v2v plane is read through an inlet (over UDP, a port with no thread)."""
    return world.bus(sysid, planes=["v2v"], inlets=["v2v"]) if world.kind == "udp" else world.bus(sysid)


def _take_until_end(inlet: Inlet, timeout_s: float = TIMEOUT) -> list[bytes]:
    got: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    while END not in got:
        assert time.monotonic() < deadline, f"END never came through the inlet ({len(got)} messages)"
        got += inlet.take(0.5)
    return got[: got.index(END)]


def test_an_inlet_hands_a_planes_messages_to_the_caller_in_order(world: World) -> None:
    a, b = world.bus(1), _inlet_bus(world, 2)
    inlet = b.inlet("v2v")
    deadline = time.monotonic() + TIMEOUT
    while not inlet.take(0.05):  # Zenoh: until the subscription has reached the publisher
        assert time.monotonic() < deadline, "the inlet never heard vehicle 1"
        a.publish("v2v", b"probe")
    a.publish("v2v", END)
    _take_until_end(inlet)  # the probes still on the way
    assert inlet.take() == []  # nothing more: no wait with the default timeout
    rng = random.Random(11)
    sent = [struct.pack(">I", i) + rng.randbytes(rng.randint(0, 600)) for i in range(300)]
    for m in sent:
        a.publish("v2v", m)
    a.publish("v2v", END)
    assert _take_until_end(inlet) == sent
    assert b.received["v2v"] >= len(sent) + 1 and inlet.dropped == 0 and b.handler_errors == 0
    b.close()
    assert inlet.take(0.05) == []  # closed: nothing, and no error


def test_a_full_queue_inlet_drops_and_counts() -> None:
    from sitl_formation.transport.local_bus import QueueInlet

    q = QueueInlet(max_bytes=10)
    for m in (b"12345", b"6789", b"ab", b"c"):
        q.put(m)
    assert q.take() == [b"12345", b"6789", b"c"] and q.dropped == 1  # b"ab" would have made 11 bytes
    q.put(b"abcdefghij")  # the queue was emptied by take
    assert q.take() == [b"abcdefghij"] and q.dropped == 1


def test_udp_inlets_need_a_port_of_their_own_and_read_only_through_the_inlet(uworld: UdpWorld) -> None:
    with pytest.raises(ValueError, match="'sim/tick' needs a port of its own"):
        uworld.bus(2, inlets=["sim/tick"])  # the sim port also carries cmd
    v2 = uworld.bus(2, planes=["v2v"], inlets=["v2v"])
    with pytest.raises(ValueError, match="read through its inlet"):
        v2.subscribe("v2v", Recorder())
    with pytest.raises(ValueError, match="no inlet for 'cmd'"):
        uworld.bus(3).inlet("cmd")
    inlet = v2.inlet("v2v")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rogue:  # not a vehicle's v2v port
        rogue.sendto(b"garbage", ("127.0.0.1", vehicle_ports(uworld.base, 2)["v2v"]))
    uworld.bus(1, planes=["v2v"]).publish("v2v", END)
    assert _take_until_end(inlet) == []
    assert v2.dropped_by_reason == {"unknown source": 1}  # type: ignore[attr-defined]
    assert [t.name for t in threading.enumerate() if t.name.startswith("udp-bus-2-")] == []  # no receive thread


def test_close_is_idempotent_stops_delivery_and_publish_becomes_a_no_op(world: World) -> None:
    a, b, c = (world.bus(s) for s in VEHICLES)
    rb, rc, ra = Recorder(), Recorder(), Recorder()
    a.subscribe("v2v", ra)
    b.subscribe("v2v", rb)
    c.subscribe("v2v", rc)
    settle(a, "v2v", [rb, rc])
    settle(b, "v2v", [ra])

    late: list[bytes] = []
    closed = threading.Event()
    b.subscribe("v2v", lambda d: late.append(d) if closed.is_set() else None)
    stop = threading.Event()

    def flood() -> None:  # traffic keeps flowing while b closes
        i = 0
        while not stop.is_set():
            a.publish("v2v", b"flood-%d" % i)
            i += 1

    t = threading.Thread(target=flood)
    t.start()
    try:
        assert rb.take(10)  # b is receiving the flood
        b.close()
        closed.set()
        b.close()  # idempotent
        rc.take(50)  # the flood goes on to c
    finally:
        stop.set()
        t.join()
    a.publish("v2v", END)
    rc.until_end()
    assert late == [], "b delivered after close() returned"
    assert b.closed
    before = b.sent["v2v"]
    b.publish("v2v", b"after close")  # no-op, no raise
    assert b.sent["v2v"] == before
    a.publish("v2v", END)
    assert rc.until_end() == []
    assert ra.empty()  # b's post-close publish went nowhere


def test_close_from_inside_a_handler_returns(world: World) -> None:
    a, b = world.bus(1), world.bus(2)
    done = threading.Event()
    got = Recorder()

    def closer(data: bytes) -> None:
        got(data)
        if data == b"close":
            b.close()
            done.set()

    b.subscribe("v2v", closer)
    settle(a, "v2v", [got])
    a.publish("v2v", b"close")
    assert done.wait(TIMEOUT)
    assert b.closed
    assert b.handler_errors == 0


def test_a_raising_handler_is_counted_and_later_deliveries_go_on(world: World) -> None:
    a, b = world.bus(1), world.bus(2)
    after = Recorder()

    def bad(data: bytes) -> None:
        if data.startswith(b"boom"):
            raise RuntimeError("handler bug")

    after_cmd = Recorder()
    b.subscribe("v2v", bad)
    b.subscribe("v2v", after)  # the second handler of the plane still runs on a boom
    b.subscribe("cmd", bad)
    b.subscribe("cmd", after_cmd)
    settle(a, "v2v", [after])
    settle(a, "cmd", [after_cmd])
    for i in range(3):
        a.publish("v2v", b"boom-%d" % i)
        a.publish("v2v", b"ok-%d" % i)
    a.publish("cmd", b"boom")
    a.publish("v2v", END)
    assert after.until_end() == [b"boom-0", b"ok-0", b"boom-1", b"ok-1", b"boom-2", b"ok-2"]
    assert after_cmd.take(1) == [b"boom"]  # over udp cmd has its own port and thread: wait for it too
    assert b.handler_errors == 4
    assert isinstance(b.last_handler_error, RuntimeError)


def test_unknown_plane_is_a_value_error(world: World) -> None:
    a = world.bus(1)
    with pytest.raises(ValueError, match="unknown plane 'radio'"):
        a.publish("radio", b"x")
    with pytest.raises(ValueError, match="unknown plane"):
        a.subscribe("sim", Recorder())


# -- LocalBus ----------------------------------------------------------------------------


def test_local_bus_delivers_synchronously_and_counts() -> None:
    net = LocalNetwork()
    a, b, a2 = net.bus(1), net.bus(2), net.bus(1)
    got: list[bytes] = []
    b.subscribe("tlm", got.append)
    a2.subscribe("tlm", got.append)  # same sysid as the sender: hears nothing of it
    a.publish("tlm", b"x")
    assert got == [b"x"]
    assert a.sent["tlm"] == 1 and b.received["tlm"] == 1 and a2.received["tlm"] == 0
    assert set(a.sent) == set(PLANES)


# -- UdpBus ------------------------------------------------------------------------------


def test_udp_port_layout(uworld: UdpWorld) -> None:
    base = uworld.base
    g, v2, cli = uworld.bus(GROUND_SYSID), uworld.bus(2), uworld.bus(CLI_SYSID)
    assert g.ports == {"sim": base, "tlm": base + 1}  # type: ignore[attr-defined]
    assert v2.ports == {"sim": base + 14, "v2v": base + 15}  # type: ignore[attr-defined]
    assert set(cli.ports) == {"ctl"} and cli.ports["ctl"] > 0  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="cannot publish 'cmd'"):
        cli.publish("cmd", b"x")
    with pytest.raises(ValueError, match="never receives"):
        cli.subscribe("sim/ctl", Recorder())
    with pytest.raises(ValueError, match="never receives 'v2v'"):
        g.subscribe("v2v", Recorder())
    with pytest.raises(ValueError, match="cannot publish 'v2v'"):
        g.publish("v2v", b"x")
    with pytest.raises(ValueError, match="does not fit"):
        v2.publish("v2v", bytes(65_508))
    v2.publish("v2v", bytes(65_507))  # the largest raw datagram goes


def test_udp_raw_v2v_is_plain_bytes_on_the_wire(uworld: UdpWorld) -> None:
    """A MAVLink tool bound to a vehicle's v2v port sees the frame itself, no header."""
    tool = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tool.bind(("127.0.0.1", vehicle_ports(uworld.base, 3)["v2v"]))  # vehicle 3 is not running: a tool is
        tool.settimeout(TIMEOUT)
        v1 = uworld.bus(1, planes=["v2v"])
        frame = b"\xfd" + random.Random(1).randbytes(600)
        v1.publish("v2v", frame)
        data, addr = tool.recvfrom(65536)
        assert data == frame
        assert addr == ("127.0.0.1", vehicle_ports(uworld.base, 1)["v2v"])
    finally:
        tool.close()


def test_udp_garbage_is_dropped_and_counted_on_every_port(uworld: UdpWorld) -> None:
    g, v1, v2 = uworld.bus(GROUND_SYSID), uworld.bus(1), uworld.bus(2)
    recs = {}
    for bus, planes in ((g, RECEIVES["ground"]), (v2, RECEIVES["vehicle"])):
        for plane in planes:
            recs[bus.sysid, plane] = Recorder()
            bus.subscribe(plane, recs[bus.sysid, plane])
    rng = random.Random(3)
    base, run = uworld.base, uworld.run_id
    garbage = [
        rng.randbytes(40),
        rng.randbytes(1500),
        b"",
        b"sitlF\x00sim/done\x001\x00" + run.encode() + b"\x00payload",  # bad magic
        b"sitlf\x00sim/done\x001\x00other-run\x00payload",  # wrong run id
        b"sitlf\x00cmd\x00xx\x00" + run.encode() + b"\x00payload",  # bad sender
        b"sitlf\x00v2v\x001\x00" + run.encode() + b"\x00payload",  # a plane that never comes with a header
    ]
    ports = [ground_ports(base)["sim"], ground_ports(base)["tlm"], *vehicle_ports(base, 2).values()]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rogue:
        for port in ports:
            for junk in garbage:
                rogue.sendto(junk, ("127.0.0.1", port))
    # then real traffic through every port, which must still flow; it arrives after the garbage (one thread a port)
    v1.publish("sim/done", END)
    v1.publish("tlm", END)
    g.publish("cmd", END)
    v1.publish("v2v", END)
    for key in [(GROUND_SYSID, "sim/done"), (GROUND_SYSID, "tlm"), (2, "cmd"), (2, "v2v")]:
        assert recs[key].until_end() == [], f"garbage reached {key}"
    assert all(r.empty() for r in recs.values())
    expected = {"bad header": 4, "wrong run id": 1, "bad sender": 1, "wrong plane": 1, "unknown source": 7}
    for bus in (g, v2):
        assert bus.dropped_by_reason == expected  # type: ignore[attr-defined]
        assert bus.dropped == 2 * len(garbage)  # type: ignore[attr-defined]
        assert bus.handler_errors == 0


def test_udp_status_is_taken_from_the_grounds_port_only_and_drops_counted_by_port(uworld: UdpWorld) -> None:
    g, mon = uworld.bus(GROUND_SYSID), uworld.bus(MONITOR_SYSID)
    rec = Recorder()
    mon.subscribe("sim/status", rec)
    forged = b"sitlf\x00sim/status\x00255\x00" + uworld.run_id.encode() + b"\x00{}"  # a good header, not from it
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rogue:
        rogue.sendto(forged, ("127.0.0.1", monitor_port(uworld.base)))
    g.publish("sim/status", END)
    assert rec.until_end() == []
    assert mon.dropped_by_port == {("status", "unknown source"): 1}  # type: ignore[attr-defined]
    assert bus_refusals(mon) == {"udp status: unknown source": 1} and bus_refusals(g) == {}


def test_udp_v2v_only_bus_closes_and_reopens_on_the_same_port(uworld: UdpWorld) -> None:
    main2 = uworld.bus(2, planes=[p for p in PLANES if p != "v2v"])
    v1 = uworld.bus(1, planes=["v2v"])
    for _ in range(3):  # outage and recovery, twice
        v2v2 = UdpBus(uworld.run_id, 2, base_port=uworld.base, sysids=VEHICLES, planes=["v2v"])
        try:
            assert v2v2.ports == {"v2v": vehicle_ports(uworld.base, 2)["v2v"]}
            r = Recorder()
            v2v2.subscribe("v2v", r)
            v1.publish("v2v", b"up")
            assert r.take(1) == [b"up"]
        finally:
            v2v2.close()
        v1.publish("v2v", b"into the void")  # the link is down: nothing raises
    assert main2.ports == {"sim": vehicle_ports(uworld.base, 2)["sim"]}  # type: ignore[attr-defined]


def test_udp_port_in_use_is_a_clear_oserror(uworld: UdpWorld) -> None:
    uworld.bus(2)
    with pytest.raises(OSError, match=rf"udp port {uworld.base + 14} \(sim of sysid 2\).* already in use") as ei:
        UdpBus(uworld.run_id, 2, base_port=uworld.base, sysids=VEHICLES)
    assert ei.value.errno == errno.EADDRINUSE
    with pytest.raises(OSError, match=rf"udp port {uworld.base + 15} \(v2v of sysid 2\).* already in use"):
        UdpBus(uworld.run_id, 2, base_port=uworld.base, sysids=VEHICLES, planes=["v2v"])
    # the failed attempts left nothing bound: vehicle 1's whole layout still binds
    uworld.bus(1)


def test_udp_bad_arguments_are_value_errors(uworld: UdpWorld) -> None:
    with pytest.raises(ValueError, match="sysid 7 is neither"):
        UdpBus("r", 7, base_port=uworld.base, sysids=VEHICLES)
    with pytest.raises(ValueError, match="> 65535"):
        UdpBus("r", 1, base_port=65530, sysids=VEHICLES)
    with pytest.raises(ValueError, match="run id"):
        UdpBus("a/b", 1, base_port=uworld.base, sysids=VEHICLES)
    with pytest.raises(ValueError, match="repeat"):
        UdpBus("r", 1, base_port=uworld.base, sysids=[1, 1])


# -- ZenohBus ----------------------------------------------------------------------------

CHILD = r"""
import sys
from sitl_formation.transport.zenoh_bus import ZenohBus

run_id, endpoint, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
bus = ZenohBus(run_id, 2, connect=[endpoint], connect_timeout_s=10)
if not bus.wait_matched("v2v", 10):
    print("NO SUBSCRIBER", flush=True)
    sys.exit(1)
print("READY", flush=True)
for i in range(n):
    bus.publish("v2v", b"child-%d" % i)
sys.stdin.read()  # stay up until the parent is done
bus.close()
"""


def _lines(proc: subprocess.Popen[str]) -> queue.Queue[str]:
    q: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            q.put(line.strip())

    threading.Thread(target=pump, daemon=True).start()
    return q


def test_zenoh_across_processes(zworld: ZenohWorld) -> None:
    parent = zworld.bus(1)
    r = Recorder()
    parent.subscribe("v2v", r)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, zworld.run_id, zworld.endpoint, "20"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
    )
    try:
        lines = _lines(proc)
        try:
            first = lines.get(timeout=30)
        except queue.Empty:
            pytest.fail("the child never said READY")
        assert first == "READY"
        assert r.take(20) == [b"child-%d" % i for i in range(20)]
    finally:
        assert proc.stdin is not None
        proc.stdin.close()
        try:
            rc = proc.wait(timeout=TIMEOUT)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise
        assert proc.stderr is not None
        err = proc.stderr.read()
        proc.stdout.close()  # type: ignore[union-attr]
        proc.stderr.close()
    assert rc == 0, err


def _a_reaches_b(world: ZenohWorld) -> tuple[BaseBus, Recorder]:
    """Two buses of ``world``; the first's "up" on sim/ready has reached the second's recorder."""
    a, b = world.bus(1), world.bus(2)
    r = Recorder()
    b.subscribe("sim/ready", r)
    assert a.wait_matched("sim/ready", TIMEOUT)  # type: ignore[attr-defined]
    a.publish("sim/ready", b"up")
    assert r.take(1) == [b"up"]
    return a, r


def test_zenoh_peers_find_each_other_through_the_rendezvous_only(zworld: ZenohWorld) -> None:
    # a and b are configured with the rendezvous's endpoint only; they reach each other directly (gossip):
    # a peer-mode rendezvous does not forward data
    a, r = _a_reaches_b(zworld)
    zworld.rendezvous.close()  # the direct link does not need it any more
    a.publish("sim/ready", b"still up")
    assert r.take(1) == [b"still up"]


def test_zenoh_clients_reach_each_other_through_the_router_only() -> None:
    # the opposite of the mesh: clients have no links of their own
    w = RoutedZenohWorld()
    try:
        _a_reaches_b(w)
        for bus in w.buses:  # linked to the router alone, never to each other
            info = bus._session.info  # type: ignore[attr-defined]
            assert list(info.peers_zid()) == [] and len(list(info.routers_zid())) == 1
    finally:
        w.close()


def test_zenoh_modes_a_bus_and_a_rendezvous_take() -> None:
    client = build_config(listen=("tcp/127.0.0.1:0",), connect=("tcp/127.0.0.1:7447",), mode="client")
    assert json.loads(client.get_json("mode")) == "client"
    listen = json.loads(client.get_json("listen/endpoints"))  # zenoh's default: per mode, none for a client
    assert isinstance(listen, dict) and not listen.get("client")  # a client only connects
    router = build_config(listen=("tcp/127.0.0.1:0",), mode="router")
    assert json.loads(router.get_json("mode")) == "router"
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    with pytest.raises(ValueError, match="zenoh mode 'server'"):
        build_config(listen=("tcp/127.0.0.1:0",), mode="server")
    with pytest.raises(ValueError, match="a bus is a peer or a client"):
        ZenohBus("r", 1, mode="router")
    with pytest.raises(ValueError, match="peer or router, not client"):
        ZenohBus.rendezvous("tcp/127.0.0.1:0", mode="client")


def test_the_router_process_ends_on_sigterm_and_refuses_a_bad_endpoint() -> None:
    router = RouterProcess(f"tcp/127.0.0.1:{free_tcp_port()}")
    router.proc.terminate()
    assert router.proc.wait(timeout=TIMEOUT) == 0
    router.close()
    p = subprocess.run(
        [sys.executable, "-m", "sitl_formation.transport.zenoh_router", "--listen", "tcp/nowhere"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2 and "invalid zenoh listen endpoint 'tcp/nowhere'" in p.stderr


def test_zenoh_other_run_ids_are_not_heard(zworld: ZenohWorld) -> None:
    a = zworld.bus(1)
    other = ZenohBus("other-run", 2, connect=[zworld.endpoint], connect_timeout_s=TIMEOUT)
    try:
        b = zworld.bus(3)
        r_other, r_b = Recorder(), Recorder()
        other.subscribe("v2v", r_other)
        b.subscribe("v2v", r_b)
        settle(a, "v2v", [r_b])
        assert not r_other.probed.is_set()
        # END until b has it: on a loaded machine one END was seen never to arrive after the probes had (twice in
        # about ten CI runs; the cause is not pinned down); what this test is about is that the other run hears
        # nothing, however many are sent
        deadline = time.monotonic() + TIMEOUT
        while True:
            a.publish("v2v", END)
            try:
                assert r_b.q.get(timeout=0.5) == END
                break
            except queue.Empty:
                assert time.monotonic() < deadline, "END never reached the bus of the same run"
        assert r_other.calls == 0 and r_other.q.empty()
    finally:
        other.close()


def test_zenoh_unreachable_connect_times_out_with_a_clear_error() -> None:
    port = free_tcp_port()  # nothing listens there
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match=f"tcp/127.0.0.1:{port} did not all answer within 0.5 s"):
        ZenohBus("r", 1, connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_s=0.5)
    assert time.monotonic() - t0 < 5


@pytest.mark.parametrize("endpoint", ["bogus", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "foo/1.2.3.4:5", "tcp/:0"])
def test_zenoh_invalid_endpoint_is_a_value_error(endpoint: str) -> None:
    with pytest.raises(ValueError, match=f"invalid zenoh connect endpoint '{endpoint}'"):
        ZenohBus("r", 1, connect=[endpoint])


def test_zenoh_listen_port_in_use_is_a_clear_oserror(zworld: ZenohWorld) -> None:
    with pytest.raises(OSError, match=f"zenoh listen endpoint {zworld.endpoint} already in use") as ei:
        ZenohBus.rendezvous(zworld.endpoint)
    assert ei.value.errno == errno.EADDRINUSE
    with pytest.raises(OSError, match="already in use"):
        ZenohBus(zworld.run_id, 1, listen=[zworld.endpoint])


def test_zenoh_config_file_wins_where_it_sets_a_key(tmp_path: Path, zworld: ZenohWorld) -> None:
    port = free_tcp_port()
    f = tmp_path / "z.json5"
    f.write_text(f'{{ listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }}, /* comments are fine */ }}')
    cfg = build_config(listen=["tcp/127.0.0.1:0"], connect=[zworld.endpoint], config_file=str(f))
    assert json.loads(cfg.get_json("listen/endpoints")) == [f"tcp/127.0.0.1:{port}"]  # the file's
    assert json.loads(cfg.get_json("connect/endpoints")) == [zworld.endpoint]  # ours: the file leaves it unset
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    # the bus really listens where the file says: a peer that knows only that port reaches it
    a = ZenohBus(zworld.run_id, 1, config_file=str(f))
    try:
        b = ZenohBus(zworld.run_id, 2, connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_s=TIMEOUT)
        try:
            r = Recorder()
            a.subscribe("tlm", r)
            assert b.wait_matched("tlm", TIMEOUT)
            b.publish("tlm", b"via the file's port")
            assert r.take(1) == [b"via the file's port"]
        finally:
            b.close()
    finally:
        a.close()


def test_zenoh_mesh_settings_are_ours_unless_a_config_file_sets_them(tmp_path: Path) -> None:
    """gossip greater-zid and 60 s handshakes (a 50-vehicle mesh on 2 cores: see MESH_SETTINGS); a file wins."""
    cfg = build_config(listen=("tcp/127.0.0.1:0",))
    assert json.loads(cfg.get_json("scouting/gossip/autoconnect_strategy")) == {
        "peer": {"to_router": "always", "to_peer": "greater-zid"}
    }
    assert json.loads(cfg.get_json("transport/unicast/open_timeout")) == 60000
    assert json.loads(cfg.get_json("transport/unicast/accept_timeout")) == 60000
    assert json.loads(cfg.get_json("transport/unicast/accept_pending")) == 1000
    f = tmp_path / "z.json5"
    f.write_text(
        "{ scouting: { gossip: { autoconnect_strategy: {\n"
        '    peer: { to_router: "always", to_peer: "always" } } } },\n'
        "  transport: { unicast: { open_timeout: 5000, accept_pending: 50 } } }"
    )
    cfg = build_config(listen=("tcp/127.0.0.1:0",), config_file=str(f))
    assert json.loads(cfg.get_json("scouting/gossip/autoconnect_strategy")) == {
        "peer": {"to_router": "always", "to_peer": "always"}
    }  # the file's
    assert json.loads(cfg.get_json("transport/unicast/open_timeout")) == 5000
    assert json.loads(cfg.get_json("transport/unicast/accept_pending")) == 50
    assert json.loads(cfg.get_json("transport/unicast/accept_timeout")) == 60000  # ours: the file leaves it unset


def test_zenoh_listens_on_loopback_only_by_default() -> None:
    cfg = build_config(listen=("tcp/127.0.0.1:0",))
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    bus = ZenohBus("r", 1)
    try:
        assert bus.key("sim/tick") == "sitlf/r/sim/tick/1"
    finally:
        bus.close()


def test_zenoh_every_plane_blocks_unless_asked_to_drop() -> None:
    import zenoh

    bus = ZenohBus("r", 1, drop_planes=["v2v"])
    try:
        qos = {p: bus._publisher(p).congestion_control for p in PLANES}
        assert qos.pop("v2v") == zenoh.CongestionControl.DROP
        assert all(cc == zenoh.CongestionControl.BLOCK for cc in qos.values()), qos
    finally:
        bus.close()
