"""What the processes share: how to open a bus, readiness lines, common arguments.

Every process (ground, vehicle) is ``main(config) -> int`` apart from argument
parsing; this module holds the parsing they have in common and builds the bus
from a :class:`BusSpec`. The signing key never travels on a command line: it
comes from the environment variable ``SITL_FORMATION_KEY`` (64 hex digits) or a
key file (``--key-file``).

It imports the scenario, the signing keys and the transports; never the brain, analysis or the command line.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sitl_formation.config.zenoh_files import zenoh_config_for as zenoh_config_for
from sitl_formation.config.zenoh_files import zenoh_config_problem as zenoh_config_problem
from sitl_formation.host.keys import KEY_ENV as KEY_ENV
from sitl_formation.names import SOLVERS
from sitl_formation.transport.bus import Bus

READY = "READY"


@dataclass(frozen=True)
class BusSpec:
    """How a process reaches the others: ``transport`` "zenoh" or "udp"."""

    transport: str
    run_id: str
    sysids: tuple[int, ...]
    connect: tuple[str, ...] = ()  # zenoh endpoints to connect to (the ground's rendezvous, or a router)
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)  # zenoh endpoints to listen on
    udp_base_port: int = 0
    zenoh_config: str | None = None
    connect_timeout_s: float | None = 10.0  # zenoh: an endpoint that does not answer is a clear error
    zenoh_mode: str = "peer"  # "client": the run is routed, ``connect`` names its router (transport/zenoh_bus.py)
    drop_planes: tuple[str, ...] = ()  # zenoh: planes that drop rather than wait when a receiver is behind


def bus_spec_from_registry(info: dict[str, Any], **kw: Any) -> BusSpec:
    """How a tool (link, monitor) reaches a live run, from its registry entry (see launch.find_run)."""
    return BusSpec(
        transport=info["transport"],
        run_id=info["run_id"],
        sysids=tuple(info["sysids"]),
        connect=tuple(info.get("connect") or ()),
        udp_base_port=int(info.get("udp_base_port") or 0),
        zenoh_mode=str(info.get("zenoh_mode") or "peer"),
        **kw,
    )


def open_bus(spec: BusSpec, sysid: int, planes: Sequence[str], inlets: Sequence[str] = ()) -> Bus:
    """A bus for ``sysid`` carrying ``planes``; over UDP, ``inlets`` are read by :meth:`~.Bus.inlet` alone
    (no receive thread for their ports; any bus has inlets, these are only a UDP bus's choice of threads)."""
    if spec.transport == "zenoh":
        from sitl_formation.transport.zenoh_bus import ZenohBus

        return ZenohBus(
            spec.run_id,
            sysid,
            connect=spec.connect,
            listen=spec.listen,
            config_file=zenoh_config_for(spec.zenoh_config, sysid),
            connect_timeout_s=spec.connect_timeout_s if spec.connect else None,
            drop_planes=spec.drop_planes,
            mode=spec.zenoh_mode,
        )
    if spec.transport == "udp":
        from sitl_formation.transport.udp_bus import UdpBus

        return UdpBus(
            spec.run_id,
            sysid,
            base_port=spec.udp_base_port,
            sysids=spec.sysids,
            planes=tuple(planes),
            inlets=tuple(inlets),
        )
    raise ValueError(f"transport: unknown transport {spec.transport!r} (zenoh, udp)")


def udp_port_holders(port: int, pids: Sequence[int], proc: Path = Path("/proc")) -> set[int] | None:
    """Which of ``pids`` hold a UDP socket bound to the local ``port`` (from ``/proc``: the socket's inode in
    ``net/udp`` and ``net/udp6``, among each pid's open files); None where ``/proc`` does not tell (not Linux).
    A tool checks a registered flight's port with it before it sends there or trusts what comes from it: a
    port another process took is not the flight's."""
    inodes: set[str] = set()
    try:
        for table in ("net/udp", "net/udp6"):
            with contextlib.suppress(FileNotFoundError), open(proc / table) as f:
                for line in f.readlines()[1:]:
                    fields = line.split()
                    if len(fields) > 9 and int(fields[1].rsplit(":", 1)[1], 16) == port:
                        inodes.add(fields[9])
    except (OSError, ValueError, IndexError):
        return None
    held = set()
    for pid in pids:
        try:
            fds = os.listdir(proc / str(pid) / "fd")
        except OSError:
            continue  # gone, or not ours to read: holds nothing of the flight's
        for fd in fds:
            try:
                target = os.readlink(proc / str(pid) / "fd" / fd)
            except OSError:
                continue
            if target.startswith("socket:[") and target[8:-1] in inodes:
                held.add(pid)
                break
    return held


def check_udp_port(port: int, info: dict[str, Any], what: str) -> None:
    """LookupError (one line) unless a process of the registered flight ``info`` holds the UDP ``port``."""
    pids = [p for p in (info.get("pids") or {}).values() if isinstance(p, int) and not isinstance(p, bool)]
    held = udp_port_holders(port, pids)
    if held is not None and not held:
        raise LookupError(
            f"run {info.get('run_id')}: its {what} (udp port {port}) is held by none of its processes "
            f"({', '.join(map(str, sorted(pids))) or 'none registered'}): another process took it; refusing it"
        )


def open_sealed_bus(spec: BusSpec, sysid: int, planes: Sequence[str], sim_key: bytes | None) -> Bus:
    """:func:`open_bus`, its sim planes sealed with ``sim_key`` (:class:`~sitl_formation.transport.sealed.SealedBus`) unless
    it is None: how a tool (``link``, ``monitor``) talks to a flight (its key: :func:`sitl_formation.host.keys.client_sim_key`)."""
    bus = open_bus(spec, sysid, planes)
    if sim_key is None:
        return bus
    from sitl_formation.transport.sealed import SealedBus

    return SealedBus(bus, sim_key, sysid)


def emit(line: str) -> bool:
    """Print ``line`` on stdout, for the launcher (readiness, progress). A reader that vanished (the pipe
    closed: the launcher was killed) is no error: stdout goes to ``/dev/null`` from then on, so that no later
    write or the exit's flush raises either, and the process flies on. False when this line found the reader gone."""
    try:
        print(line, flush=True)
        return True
    except (OSError, ValueError):  # BrokenPipeError, EIO from a hung-up terminal, a closed file
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
        except (OSError, ValueError):
            pass
        return False


def ready_line(role: str, sysid: int) -> str:
    """The line a process prints on stdout when it is ready (the launcher waits for it)."""
    return f"{READY} {role} {sysid}"


def add_common_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="paper", help="packaged name or TOML path (default: paper)")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--duration", type=float, help="override duration_s")
    p.add_argument("--solver", choices=SOLVERS, help="override the scenario's solver")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario field, as `sitl-formation run --set` (repeatable, applied in order, "
        "then --seed and --duration)",
    )
    p.add_argument("--transport", choices=("zenoh", "udp"), default="zenoh")
    p.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to (repeatable)")
    p.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on (repeatable)")
    p.add_argument(
        "--zenoh-mode",
        choices=("peer", "client"),
        default="peer",
        help="peer: join the mesh (default); client: reach the others through the router --connect names",
    )
    p.add_argument("--udp-base-port", type=int, default=0, help="first port of the UDP layout")
    p.add_argument(
        "--zenoh-config",
        help="a zenoh JSON5 configuration file handed through ({sysid} in the path: this process's sysid)",
    )
    p.add_argument("--run-id", default="default", help="names this flight on the bus")
    p.add_argument("--key-file", type=Path, help="signing key file (else $SITL_FORMATION_KEY; else unsigned)")


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The scenario overrides of a command line, in the order they apply: every ``--set KEY=VALUE``
    (:func:`~sitl_formation.config.load.parse_overrides`), then ``--seed`` and ``--duration``, which win.

    The one reading of these options for the ``sitl-formation`` command and every process it starts,
    so that they all fly the same scenario; the ground records the result in ``events.jsonl``.
    ScenarioError (one line) for a ``--set`` that is not ``KEY=VALUE``.
    """
    from sitl_formation.config.load import parse_overrides

    overrides: dict[str, Any] = parse_overrides(getattr(args, "set", None) or ())
    for key, value in (("seed", getattr(args, "seed", None)), ("duration_s", getattr(args, "duration", None))):
        if value is not None:
            overrides.pop(key, None)
            overrides[key] = value
    return overrides


def scenario_from_args(args: argparse.Namespace) -> Any:
    from sitl_formation.config.load import load_scenario

    return load_scenario(args.scenario, overrides=overrides_from_args(args) or None)


def bus_spec_from_args(args: argparse.Namespace, sysids: Sequence[int], zenoh_config: str | None = None) -> BusSpec:
    """The bus of a process; ``zenoh_config`` (the scenario's ``[transport] zenoh_config``) is used
    when the command line gives no ``--zenoh-config`` (the command line wins)."""
    if args.transport == "udp" and not args.udp_base_port:
        raise ValueError("--udp-base-port: required with --transport udp")
    return BusSpec(
        transport=args.transport,
        run_id=args.run_id,
        sysids=tuple(sysids),
        connect=tuple(args.connect),
        listen=tuple(args.listen) or ("tcp/127.0.0.1:0",),
        udp_base_port=args.udp_base_port,
        zenoh_config=args.zenoh_config or zenoh_config,
        zenoh_mode=args.zenoh_mode,
    )


def key_from_args(args: argparse.Namespace) -> bytes | None:
    """The fleet's signing key: ``--key-file``, else ``$SITL_FORMATION_KEY``, else None (unsigned)."""
    import os

    from sitl_formation.messages.signing import key_from_env, load_key

    if args.key_file is not None:
        return load_key(args.key_file)
    if os.environ.get(KEY_ENV):
        return key_from_env(KEY_ENV)
    return None


def setup_from_args(args: argparse.Namespace, who: str) -> tuple[Any, bytes | None, BusSpec]:
    """The scenario, signing key and bus of a process, or SystemExit(2) with one line naming the problem."""
    import sys

    from sitl_formation.errors import ScenarioError

    try:
        sc = scenario_from_args(args)
        return (
            sc,
            key_from_args(args),
            bus_spec_from_args(args, [v.sysid for v in sc.vehicles], sc.transport.zenoh_config),
        )
    except ScenarioError as e:
        print(str(e), file=sys.stderr)
    except (OSError, ValueError) as e:
        print(f"{who}: {e}", file=sys.stderr)
    raise SystemExit(2)
