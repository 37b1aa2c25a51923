"""The default process bus: Zenoh, peer mode, loopback, explicit endpoints.

Key expressions: a bus publishes ``sitlf/{run_id}/{plane}/{sysid}`` (one publisher
per plane, declared on first use) and subscribes ``sitlf/{run_id}/{plane}/*``,
dropping the samples whose last chunk is its own sysid. Runs with different
run ids share nothing even on the same Zenoh network.

Topology, one of two (``mode``):

* **mesh** (``mode="peer"``, the default): every bus listens on loopback
  (``tcp/127.0.0.1:0`` by default, never on all interfaces unless ``listen`` says
  so), multicast scouting is off, gossip is on. One session listens on a known
  port, a *rendezvous* (the ground's own bus or :meth:`ZenohBus.rendezvous`); the
  others ``connect`` to it, learn each other's locators by gossip and connect
  directly. One hop a message, but every pair of sessions has a link of its own.
* **routed** (``mode="client"``): every bus connects to one router (a rendezvous
  opened with ``mode="router"``, :mod:`.zenoh_router`) and nothing else; the
  router forwards each message to the sessions subscribed. Two hops a message,
  one link a session. ``sitl-formation run`` routes fleets of
  :data:`~sitl_formation.launch.launcher.ROUTED_FROM_VEHICLES` or more: a full mesh grows
  with the square of the fleet (50 vehicles, 101 sessions: some 5000 links, and
  zenoh state in each process to match), and the router makes large lockstep
  fleets faster while the paper's 3 fly a little faster meshed (the README's
  performance notes have the figures).

Pointing every process at a Zenoh router of your own (``connect=["tcp/HOST:7447"]``)
spreads the run over machines.

QoS, all planes RELIABLE (hop-by-hop, over TCP) and congestion control
**BLOCK** by default; ``drop_planes`` switches chosen planes to DROP.

* zenoh's default, DROP, is not loss-free on one host: when a link's transmit
  queue (2 batches of 64 KiB) is full, ``put`` waits
  ``transport/link/tx/queue/congestion_control/drop/wait_before_drop`` (1 ms) and
  discards the message. Measured here with two test runs in parallel on the
  2-core machine, a 1000-message v2v burst lost messages, and an end marker
  behind a 60 KB frame was lost: whenever the CPU is busy (every process is
  solving its NMPC problem) the transmit task can be late by more than 1 ms.
* loss on v2v/tlm must come from the radio model only: a lockstep run must give
  the same numbers as ``simulate`` for the same seed, and the ground's tlog and
  metrics are built from tlm. The sim plane is physics: a lost tick or "done"
  stalls or desynchronises the clock. So every plane BLOCKs: when the queue is
  full ``publish`` waits for room, at most
  ``.../block/wait_before_close`` (5 s), after which zenoh closes the stuck link.
* what BLOCK costs: only a peer that is alive but not reading (stopped,
  partitioned) can fill a queue, and at 10-100 Hz of a few KB it takes the
  loopback TCP buffers (MBs) many seconds to fill first. A killed process closes
  its sockets and the link goes away at once, without blocking anyone. Over a
  real network (a router, other machines), pass ``drop_planes=("v2v", "tlm",
  "cmd")`` so a vehicle never stalls on a bad link: those frames are then lost as
  over a radio (MAVLink tolerates it; commands are retried by their sender).
* ``BLOCK_FIRST`` exists but is unstable; ``express`` is off (it cuts throughput
  and does not help latency here).
* every plane uses the same priority, so one sender's messages arrive in send
  order across planes (a ``cmd`` published before a ``sim/tick`` arrives first).
  Messages from *different* senders have no mutual order: a vehicle may get the
  next ``sim/tick`` from the ground before a peer's v2v frame of the last tick.

Threads: zenoh runs one worker thread a process (:data:`RUNTIME`); it puts each sample into the subscriber's
FIFO channel, and one thread per subscribed plane (started by ``subscribe``) takes them out and calls the
plane's handlers, in arrival order. So a plane's handlers never run concurrently with each other, but those
of two planes may (as over UDP, a thread per port). A channel rather than a callback: a callback runs Python
on zenoh's thread, which must take the GIL for it and hand the message to a thread of ours anyway; from the
channel our thread takes it directly, at a fraction of the receiver's CPU a message (the README's performance notes).

Zenoh pub/sub does not buffer: a message published before the subscriber's
declaration has reached the publisher is not delivered. Use
:meth:`ZenohBus.wait_matched` (or a ready/ack handshake) before relying on the
first messages.

**Fork:** never ``fork`` a process after it called ``zenoh.open`` (the child
hangs). Start child processes with :mod:`subprocess` (or the ``spawn`` start
method) only.

It imports Zenoh and the base bus only: no message types, nothing above the transport.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import threading
from collections.abc import Collection, Sequence
from typing import Any

import zenoh

from sitl_formation.config.zenoh_files import zenoh_config_for
from sitl_formation.transport.bus import BaseBus, Handler, check_plane, check_run_id

log = logging.getLogger(__name__)

KEY_PREFIX = "sitlf"
DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)
_IP_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})
_OTHER_PROTOCOLS = frozenset({"unixsock-stream", "unixpipe", "serial", "vsock"})


def _json_list(items: Sequence[str]) -> str:
    return json.dumps(list(items))


def _check_endpoints(what: str, endpoints: Sequence[str]) -> tuple[str, ...]:
    """Each endpoint must be ``<protocol>/<host>:<port>`` (or a non-IP zenoh locator); ``ValueError`` names the first bad one.

    Zenoh itself accepts ``tcp/1.2.3.4`` or ``tcp/127.0.0.1:99999`` as a connect
    endpoint and then retries it forever, silently; we refuse them up front.
    """
    if isinstance(endpoints, str):
        raise TypeError(f"{what} must be a sequence of endpoint strings, not the string {endpoints!r}")
    out = tuple(endpoints)
    for ep in out:
        if not isinstance(ep, str):
            raise TypeError(f"{what} endpoint {ep!r} is not a string")
        problem = _endpoint_problem(what, ep)
        if problem is None:
            try:
                zenoh.Config().insert_json5(f"{what}/endpoints", _json_list([ep]))
            except zenoh.ZError as exc:
                problem = _first_line(exc)
        if problem is not None:
            raise ValueError(
                f"invalid zenoh {what} endpoint {ep!r}: {problem} (expected <protocol>/<host>:<port>, "
                "e.g. tcp/127.0.0.1:7447)"
            )
    return out


def _endpoint_problem(what: str, ep: str) -> str | None:
    proto, slash, rest = ep.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if not slash or not proto or not address:
        return "no protocol/address"
    if proto in _OTHER_PROTOCOLS:
        return None
    if proto not in _IP_PROTOCOLS:
        return f"unknown protocol {proto!r} (zenoh knows {', '.join(sorted(_IP_PROTOCOLS | _OTHER_PROTOCOLS))})"
    host, colon, port = address.rpartition(":")
    if not colon or not host:
        return "no port"
    if not port.isdigit() or int(port) > 65535:
        return f"bad port {port!r}"
    if what == "connect" and int(port) == 0:
        return "cannot connect to port 0"
    return None


def endpoint_problem(endpoint: str, connect: bool) -> str | None:
    """What is wrong with a zenoh endpoint to connect to (``connect``) or to listen on, or None."""
    return _endpoint_problem("connect" if connect else "listen", endpoint)


def _first_line(exc: BaseException) -> str:
    text = str(exc)
    cut = text.find(" at /")  # zenoh appends the Rust source location
    return (text[:cut] if cut > 0 else text).splitlines()[0] if text else type(exc).__name__


def _config_error(exc: BaseException) -> str:
    """Zenoh's error on a configuration file in one line: what it expected, and where (its parser draws the
    line with a caret over several lines, the first only the location)."""
    text = str(exc)
    cut = text.find(" at /")  # the Rust source location
    lines = [line.strip() for line in (text[:cut] if cut > 0 else text).splitlines() if line.strip()]
    where = next((line[3:].strip() for line in lines if line.startswith("-->")), None)
    what = next((line[1:].strip() for line in lines if line.startswith("= ")), lines[0] if lines else "")
    what = what or type(exc).__name__
    return f"{what} (at {where})" if where else what


def zenoh_config_content_problem(path: str, sysids: Sequence[int]) -> str | None:
    """Why Zenoh would refuse the configuration ``path`` (one file, or a ``{sysid}`` pattern) of one of the
    processes of ``sysids``, in one line, or None. Check the files first (:func:`.zenoh_files.zenoh_config_problem`:
    a FIFO would hang Zenoh's reader)."""
    for file in dict.fromkeys(zenoh_config_for(path, s) or path for s in sysids):
        try:
            zenoh.Config.from_file(file)
        except zenoh.ZError as exc:
            return f"{file}: not a valid Zenoh configuration: {_config_error(exc)}"
    return None


MESH_SETTINGS: tuple[tuple[str, str], ...] = (
    ("scouting/gossip/autoconnect_strategy", '{peer: {to_router: "always", to_peer: "greater-zid"}}'),
    ("transport/unicast/open_timeout", "60000"),
    ("transport/unicast/accept_timeout", "60000"),
    ("transport/unicast/accept_pending", "1000"),
)
"""Our zenoh settings (key, JSON5 value) for the mesh of a large fleet on few cores (:func:`build_config`).

Every session of a run learns every other one's locator by gossip and connects to it: a full mesh
(50 vehicles: two sessions each, plus the ground's, 101 sessions and some 5000 links). Zenoh's defaults
fail it on a 2-core machine: gossip's ``autoconnect_strategy`` "always" makes *both* peers of a pair
dial each other at once (only one link is kept), and under the CPU starvation of 51 processes starting
together the handshakes outlast the 10 s ``open_timeout`` / ``accept_timeout``; a pair left without a
link is never retried, so some v2v heartbeat never arrives and that vehicle never says it is ready.
With ``to_peer: "greater-zid"`` only the peer with the greater zenoh id dials, and 60 s handshakes (and
up to 1000 of them pending at a listener, not 100) let every pair connect, where zenoh's defaults never got
there; either change alone left some vehicles unready (``bench/bench_scale_run.py`` measures it; the
README's performance notes have the figures). A small fleet starts as fast as with zenoh's defaults. A
dead or silent endpoint still fails fast: ``connect/timeout_ms`` (``connect_timeout_s``) bounds the first
connect.
"""


def build_config(
    *,
    listen: Sequence[str],
    connect: Sequence[str] = (),
    config_file: str | None = None,
    connect_timeout_s: float | None = None,
    mode: str = "peer",
) -> Any:
    """The ``zenoh.Config`` a bus opens with.

    ``config_file`` (JSON5) is loaded first; then each of our settings is applied
    only where the file leaves the key at zenoh's default (a key the file sets to
    exactly zenoh's default counts as unset). **The file wins** for every key it
    sets: an explicit ``listen``/``connect`` argument the file overrides is ignored
    with a warning. Our settings: ``mode`` (:data:`MODES`: peer, client or router),
    ``scouting/multicast/enabled`` = false, ``listen/endpoints`` (not for a client,
    which only connects), ``connect/endpoints`` and, with
    ``connect_timeout_s``, ``connect/timeout_ms`` and ``connect/exit_on_failure`` = true;
    and, so that a large fleet forms its mesh (:data:`MESH_SETTINGS`),
    ``scouting/gossip/autoconnect_strategy`` = ``{peer: {to_router: "always", to_peer:
    "greater-zid"}}`` (one key: a file that sets any part of it keeps its own) and
    ``transport/unicast/open_timeout`` = ``accept_timeout`` = 60000 (ms),
    ``transport/unicast/accept_pending`` = 1000.
    """
    if mode not in MODES:
        raise ValueError(f"zenoh mode {mode!r}: expected one of {', '.join(MODES)}")
    listen = _check_endpoints("listen", listen)
    connect = _check_endpoints("connect", connect)
    default = zenoh.Config()
    if config_file is not None:
        try:
            config = zenoh.Config.from_file(config_file)
        except zenoh.ZError as exc:
            raise ValueError(f"zenoh config file {config_file}: {_config_error(exc)}") from None
    else:
        config = zenoh.Config()
    ours: list[tuple[str, str, bool]] = [  # key, json5 value, did the caller choose it explicitly
        ("mode", json.dumps(mode), mode != "peer"),
        ("scouting/multicast/enabled", "false", False),
    ]
    if mode != "client":
        ours.append(("listen/endpoints", _json_list(listen), listen != DEFAULT_LISTEN))
    ours += [(key, value, False) for key, value in MESH_SETTINGS]
    if connect:
        ours.append(("connect/endpoints", _json_list(connect), True))
    if connect_timeout_s is not None:
        if not connect_timeout_s > 0:
            raise ValueError(f"connect_timeout_s must be > 0, got {connect_timeout_s!r}")
        ours.append(("connect/timeout_ms", str(max(1, round(connect_timeout_s * 1000))), True))
        ours.append(("connect/exit_on_failure", "true", True))
    for key, value, explicit in ours:
        if config.get_json(key) != default.get_json(key):
            if explicit:
                log.warning("zenoh config file %s sets %s; ignoring the argument %s", config_file, key, value)
            continue
        config.insert_json5(key, value)
    return config


MODES = ("peer", "client", "router")
"""The zenoh session modes a bus or rendezvous opens in (see the module doc's topologies)."""


def _endpoints_in(config: Any, key: str, fallback: Sequence[str]) -> tuple[str, ...]:
    """The endpoints ``config`` really has at ``key`` (a config file may have replaced ours), for messages."""
    try:
        value = json.loads(config.get_json(key))
    except (zenoh.ZError, ValueError):
        return tuple(fallback)
    if isinstance(value, dict):  # zenoh's per-mode form: {"router": [...], "peer": [...]}
        value = [ep for eps in value.values() for ep in (eps or [])]
    return tuple(str(ep) for ep in value) if isinstance(value, list) else tuple(fallback)


CHANNEL_CAPACITY = 1024
"""Samples a subscriber's channel holds; when it is full zenoh's thread waits for ours to take some, which
holds back the senders (every plane is published with congestion control BLOCK unless ``drop_planes``).
About 20 ticks of a 50-vehicle fleet's messages on one plane: a lockstep flight never fills it. A real-time
fleet too large for the machine does, and then stalls its senders rather than queueing without bound
(with a channel of 65,536 a 50-vehicle real-time fleet's memory grew without bound)."""

RUNTIME = (
    "(rx: (handover: app), acc: (handover: app), tx: (handover: app), net: (handover: app), app: (worker_threads: 1))"
)
"""Zenoh's async runtime for our processes (``$ZENOH_RUNTIME``, unless the environment sets it): one worker
thread that every pool hands over to. zenoh starts several pools of worker threads per process by default;
on a 2-core machine running a ground and N vehicles they only contend, and one thread a process costs a
lockstep flight less CPU (the README's performance notes)."""


def _open(config: Any, listen: Sequence[str], connect: Sequence[str], timeout_s: float | None) -> Any:
    """``zenoh.open`` with its errors turned into ``OSError`` s that name the endpoint."""
    if json.loads(config.get_json("mode")) != "router":  # a router runs on zenoh's own runtime (ZenohRendezvous)
        os.environ.setdefault("ZENOH_RUNTIME", RUNTIME)  # read when the process's first session starts the runtime
    listen = _endpoints_in(config, "listen/endpoints", listen)
    connect = _endpoints_in(config, "connect/endpoints", connect)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        text = str(exc)
        if "Address already in use" in text:
            ep = next((e for e in listen if e.rsplit(":", 1)[-1] in text), ", ".join(listen))
            raise OSError(errno.EADDRINUSE, f"zenoh listen endpoint {ep} already in use") from None
        if "Unable to connect" in text:
            raise TimeoutError(
                errno.ETIMEDOUT,
                f"zenoh: the connect endpoints {', '.join(connect)} did not all answer within {timeout_s} s "
                "(is the rendezvous/router running, and does it accept this session's credentials?)",
            ) from None
        raise OSError(
            f"zenoh could not open a session (listen={list(listen)}, connect={list(connect)}): {_first_line(exc)}"
        ) from None


class ZenohRendezvous:
    """A session that only listens on a known endpoint, for the others to connect to.

    ``mode="peer"``: peers that connect to it find each other (the mesh); ``mode="router"``: clients that
    connect to it reach each other through it (routed). It publishes and subscribes nothing itself. Close it
    with :meth:`close` (idempotent) or ``with``.

    A router needs a process of its own (:mod:`.zenoh_router`), on zenoh's own runtime rather than
    :data:`RUNTIME`: it forwards on zenoh's threads, and with one thread a forward blocked on a full link
    (congestion control BLOCK) also stops the transmit task that would empty it. Measured in one process
    with one thread: a burst of 500 messages through the router, none delivered.
    """

    def __init__(self, listen: str, *, config_file: str | None = None, mode: str = "peer") -> None:
        if mode == "client":
            raise ValueError("a rendezvous listens: its mode is peer or router, not client")
        self.endpoint = listen
        config = build_config(listen=(listen,), config_file=config_file, mode=mode)
        self._session = _open(config, (listen,), (), None)

    def close(self) -> None:
        self._session.close()  # idempotent in zenoh

    def __enter__(self) -> ZenohRendezvous:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ZenohBus(BaseBus):
    """:class:`~sitl_formation.transport.bus.Bus` over a Zenoh peer session (see the module docstring).

    Args:
        run_id: names the run; a key chunk (letters, digits, ``_.-``).
        sysid: this process's MAVLink sysid (ground 255, CLI 254).
        connect: endpoints to connect to, e.g. a rendezvous ``tcp/127.0.0.1:PORT``
            or a router ``tcp/HOST:7447``.
        listen: endpoints to listen on; loopback with an ephemeral port by default.
        config_file: a zenoh JSON5 configuration loaded first; it wins over our
            settings for every key it sets (see :func:`build_config`).
        connect_timeout_s: ``None`` keeps zenoh's behaviour for peers: the session
            opens even if nothing answers (after about 0.5 s) and retries the
            endpoints forever in the background, silently. With a number, opening
            fails with ``TimeoutError`` unless *every* ``connect`` endpoint answered
            in time (zenoh's ``connect/timeout_ms`` + ``connect/exit_on_failure``;
            in peer mode it waits for all endpoints). Once open, the session still
            reconnects by itself if a peer goes away.
        drop_planes: planes published with congestion control DROP instead of
            BLOCK, and received through a channel that drops its oldest sample when
            full instead of holding zenoh's thread (see the module docstring); none
            by default.
        mode: "peer" (the mesh) or "client" (routed: ``connect`` names the
            router, and the bus does not listen); see the module docstring.

    Raises:
        ValueError: a bad run id, sysid, endpoint string or config file.
        OSError: a listen endpoint already in use (``errno.EADDRINUSE``), or zenoh
            could not open; ``TimeoutError`` (an ``OSError``) on the connect timeout.

    Handlers run on this bus's thread for their plane. Do not fork after creating one.
    """

    def __init__(
        self,
        run_id: str,
        sysid: int,
        *,
        connect: Sequence[str] = (),
        listen: Sequence[str] = DEFAULT_LISTEN,
        config_file: str | None = None,
        connect_timeout_s: float | None = None,
        drop_planes: Collection[str] = (),
        mode: str = "peer",
    ) -> None:
        super().__init__(sysid)
        self.run_id = check_run_id(run_id)
        self.drop_planes = frozenset(check_plane(p) for p in drop_planes)
        self._me = str(sysid)
        if mode == "router":
            raise ValueError("a bus is a peer or a client; a router is a rendezvous (ZenohBus.rendezvous)")
        config = build_config(
            listen=listen, connect=connect, config_file=config_file, connect_timeout_s=connect_timeout_s, mode=mode
        )
        self._session = _open(config, tuple(listen), tuple(connect), connect_timeout_s)
        self._lock = threading.Lock()  # publishers / subscribers tables
        self._publishers: dict[str, Any] = {}
        self._subscribers: list[Any] = []
        self._threads: list[threading.Thread] = []

    @classmethod
    def rendezvous(cls, listen: str, *, config_file: str | None = None, mode: str = "peer") -> ZenohRendezvous:
        """A listen-only session on ``listen`` (e.g. ``tcp/127.0.0.1:7447``) for others to ``connect`` to:
        peers with ``mode="peer"``, clients with ``mode="router"``."""
        return ZenohRendezvous(listen, config_file=config_file, mode=mode)

    def key(self, plane: str) -> str:
        """The key expression this bus publishes ``plane`` on."""
        return f"{KEY_PREFIX}/{self.run_id}/{check_plane(plane)}/{self.sysid}"

    # -- publishing ---------------------------------------------------------------

    def _publisher(self, plane: str) -> Any:
        pub = self._publishers.get(plane)
        if pub is not None:
            return pub
        with self._lock:
            pub = self._publishers.get(plane)
            if pub is None:
                cc = zenoh.CongestionControl.DROP if plane in self.drop_planes else zenoh.CongestionControl.BLOCK
                pub = self._session.declare_publisher(
                    self.key(plane), congestion_control=cc, reliability=zenoh.Reliability.RELIABLE
                )
                self._publishers[plane] = pub
            return pub

    def publish(self, plane: str, data: bytes) -> None:
        """Send ``data`` to every other bus subscribed to ``plane``; a no-op after ``close()``."""
        check_plane(plane)
        if self._closed:
            return
        try:
            self._publisher(plane).put(data)
        except zenoh.ZError:
            if self._closed:  # closed by another thread meanwhile
                return
            raise
        self._count_sent(plane)

    def wait_matched(self, plane: str, timeout_s: float) -> bool:
        """Wait until some other session subscribes to ``plane`` (as seen by this publisher); False on timeout.

        "Some": zenoh tells whether there is at least one matching subscriber, not
        how many. Our own subscription on the plane counts too.
        """
        check_plane(plane)
        if self._closed:
            return False
        pub = self._publisher(plane)
        matched = threading.Event()

        def on_status(status: Any) -> None:
            if status.matching:
                matched.set()

        listener = pub.declare_matching_listener(zenoh.handlers.Callback(on_status, indirect=False))
        try:
            if pub.matching_status.matching:
                return True
            return matched.wait(timeout_s)
        finally:
            listener.undeclare()

    # -- subscribing --------------------------------------------------------------

    def subscribe(self, plane: str, handler: Handler) -> None:
        """Call ``handler(data)`` (on this bus's thread for ``plane``) for each message others publish on ``plane``."""
        if not self._add_handler(plane, handler):
            return
        with self._lock:
            # a DROP plane's channel drops its oldest sample when full rather than hold zenoh's thread (and, through
            # a router, every sender) back: a receiver behind loses what it is too late for, as on a radio
            lossy = plane in self.drop_planes
            channel = zenoh.handlers.RingChannel if lossy else zenoh.handlers.FifoChannel
            sub = self._session.declare_subscriber(  # REMOTE: zenoh does not loop our own puts back to us
                f"{KEY_PREFIX}/{self.run_id}/{plane}/*",
                channel(CHANNEL_CAPACITY),
                allowed_origin=zenoh.Locality.REMOTE,
            )
            self._subscribers.append(sub)
            thread = threading.Thread(
                target=self._take,
                args=(plane, sub.handler),
                daemon=True,
                name=f"zenoh-bus-{self.run_id}-{self.sysid}-{plane}",
            )
            self._threads.append(thread)
            thread.start()

    def _take(self, plane: str, channel: Any) -> None:
        """Deliver the samples of ``plane`` from its channel until the subscriber is undeclared."""
        me = self._me
        recv, deliver = channel.recv, self._deliver
        while True:
            try:
                sample = recv()  # waits without the GIL; ZError once the subscriber is undeclared
            except zenoh.ZError:
                return
            try:
                if str(sample.key_expr).rsplit("/", 1)[-1] != me:
                    deliver(plane, sample.payload.to_bytes())
            except Exception:  # _deliver catches the handlers' errors; this is a sample we cannot read
                log.exception("sysid %d: bad sample on %s", self.sysid, plane)

    # -- closing ------------------------------------------------------------------

    def close(self) -> None:
        """Undeclare everything and close the session; idempotent; nothing is delivered after it returns."""
        if not self._close_gate():
            return
        with self._lock:
            subs, self._subscribers = self._subscribers, []
            pubs, self._publishers = list(self._publishers.values()), {}
            threads, self._threads = self._threads, []
        for entity in (*subs, *pubs):
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        try:
            self._session.close()
        except zenoh.ZError as exc:  # "close operation timed out!" on a machine loaded with 50 processes
            log.warning("sysid %d: zenoh session close: %s", self.sysid, exc)
        for thread in threads:  # each ends once its subscriber is undeclared (its channel closed)
            if thread is not threading.current_thread():
                thread.join()

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
