"""``python -m sitl_formation.transport.zenoh_router --listen ENDPOINT``: the router of a routed run.

A Zenoh session in router mode (:class:`~.zenoh_bus.ZenohRendezvous` with
``mode="router"``) that listens on ``ENDPOINT`` and does nothing else: the ground
and the vehicles connect to it as clients and it forwards their messages (see
the topologies in :mod:`.zenoh_bus`). ``sitl-formation run`` starts it for a
large fleet, in a process of its own, so that the v2v links do not depend on the
ground: a ground that dies in a real-time flight leaves the vehicles talking.

It runs on zenoh's own runtime, whatever ``$ZENOH_RUNTIME`` it inherited (see
:class:`~.zenoh_bus.ZenohRendezvous`). It prints ``READY router`` once it listens, and ends on SIGTERM or SIGINT, or
when the process that started it is gone. Exit codes: 0 when asked to stop, 1
when its parent went away, 2 for a bad argument or an endpoint it cannot listen on.

It imports Zenoh and the Zenoh bus's configuration only.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from typing import Any

PARENT_POLL_S = 1.0
"""How often the router looks whether the process that started it is still there."""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m sitl_formation.transport.zenoh_router", description=__doc__.splitlines()[0]
    )
    p.add_argument("--listen", required=True, help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-config", help="a zenoh JSON5 configuration file (TLS, access control) for the router")
    args = p.parse_args(argv)
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    os.environ.pop("ZENOH_RUNTIME", None)  # before zenoh starts its runtime: zenoh's defaults, not ours
    from sitl_formation.transport.zenoh_bus import ZenohRendezvous

    parent = os.getppid()
    try:
        router = ZenohRendezvous(args.listen, mode="router", config_file=args.zenoh_config)
    except (OSError, ValueError) as e:
        print(f"zenoh router: {e}", file=sys.stderr, flush=True)
        return 2
    with router:
        print("READY router", flush=True)
        while not stop.wait(PARENT_POLL_S):
            if os.getppid() != parent:
                print("zenoh router: the process that started it is gone; stopping", file=sys.stderr, flush=True)
                return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
