"""``python tests/netdelay.py LISTEN_PORT TARGET_HOST TARGET_PORT DELAY_S LOSS SEED``: a TCP relay that makes a
slow, lossy link, for the tests of a fleet over hosts on a kernel without ``sch_netem``.

It listens on ``127.0.0.1:LISTEN_PORT`` and relays every connection to the target, both ways, each chunk read
delivered ``DELAY_S`` late, in order; with probability ``LOSS`` a chunk is also held back 0.2 s more (Linux's
smallest TCP retransmission timeout: what a lost segment costs a TCP stream), and everything behind it waits
too. That is what netem's ``delay`` and ``loss`` do to a TCP stream as the two ends see it; it prints
``READY relay`` once it listens and runs until killed. Tests start it in a network namespace; it imports only
the standard library.
"""

from __future__ import annotations

import contextlib
import random
import socket
import sys
import threading
import time
from collections import deque

RETRANSMIT_S = 0.2


def pump(src: socket.socket, dst: socket.socket, delay_s: float, loss: float, rng: random.Random) -> None:
    """Chunks from ``src`` to ``dst``, each ``delay_s`` late (a lost one later still), in order, until EOF."""
    queue: deque[tuple[float, bytes]] = deque()
    ready = threading.Condition()
    done = [False]

    def send() -> None:
        while True:
            with ready:
                while not queue and not done[0]:
                    ready.wait()
                if not queue:
                    break
                due, data = queue[0]
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            with ready:
                queue.popleft()
            try:
                dst.sendall(data)
            except OSError:
                break
        _shutdown_write(dst)

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    last = 0.0
    while True:
        try:
            data = src.recv(65536)
        except OSError:
            data = b""
        with ready:
            if not data:
                done[0] = True
                ready.notify()
                break
            due = time.monotonic() + delay_s + (RETRANSMIT_S if rng.random() < loss else 0.0)
            last = max(last, due)  # in order: nothing overtakes a chunk held back
            queue.append((last, data))
            ready.notify()
    sender.join()


def _shutdown_write(s: socket.socket) -> None:
    with contextlib.suppress(OSError):
        s.shutdown(socket.SHUT_WR)


def main(argv: list[str]) -> int:
    port, host, target_port, delay_s, loss, seed = argv
    rng = random.Random(int(seed))
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", int(port)))
    server.listen(64)
    print("READY relay", flush=True)
    while True:
        client, _ = server.accept()
        upstream = socket.create_connection((host, int(target_port)))
        for s in (client, upstream):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for a, b in ((client, upstream), (upstream, client)):
            threading.Thread(
                target=pump, args=(a, b, float(delay_s), float(loss), random.Random(rng.random())), daemon=True
            ).start()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
