"""Hosts for tests on one machine: Linux network namespaces on one switch, made by the test and removed after it.

:class:`Hosts` makes a namespace per host name, each with its loopback and one interface ``eth0`` at
``10.77.0.N/24`` (N from 1, in the order named), all of them cabled to a bridge in a namespace of their own (the
switch): nothing is added to the machine's own network, and the addresses exist only inside the namespaces.
:meth:`Hosts.run` gives the prefix that runs a command on a host (``ip netns exec NS``), :meth:`Hosts.slow_link` delays
and drops a host's traffic (``tc netem`` on its ``eth0``, or a relay where the kernel has no netem). Leaving the ``with`` block kills every process still in
a namespace and deletes the namespaces (their interfaces go with them); :meth:`Hosts.leftovers` says what of them is
still there (nothing, after the block). :func:`unavailable` says why namespaces cannot be made here (not root, no
``ip``, a kernel or container that refuses), for a skip. Tests use this module; it imports only the standard library.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

SUBNET = "10.77.0"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


def unavailable() -> str | None:
    """Why this machine cannot make network namespaces for a test, or None when it can."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2) on this machine"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"sfprobe{os.getpid()}"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


class Hosts:
    """Namespaces named ``sf<pid>-<name>`` for ``names``, on one switch (the module doc)."""

    def __init__(self, names: Sequence[str]) -> None:
        tag = f"sf{os.getpid()}"
        self.ns = {name: f"{tag}-{name}" for name in names}
        self.switch = f"{tag}-switch"
        self.addr = {name: f"{SUBNET}.{i + 1}" for i, name in enumerate(names)}
        self.relays: list[subprocess.Popen[str]] = []  # of slow_link, ended by remove()

    def __enter__(self) -> Hosts:
        try:
            _ip("netns", "add", self.switch)
            _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.switch, "link", "set", "br0", "up")
            for i, (name, ns) in enumerate(self.ns.items()):
                _ip("netns", "add", ns)
                _ip("-n", ns, "link", "set", "lo", "up")
                _ip("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", f"p{i}", "netns", self.switch)
                _ip("-n", self.switch, "link", "set", f"p{i}", "master", "br0", "up")
                _ip("-n", ns, "addr", "add", f"{self.addr[name]}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
        except BaseException:
            self.remove()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()

    def run(self, name: str) -> list[str]:
        """The prefix that runs a command on host ``name``."""
        return ["ip", "netns", "exec", self.ns[name]]

    def slow_link(self, name: str, to: str, port: int, delay_s: float, loss: float) -> tuple[str, str]:
        """Make what host ``name`` sends to host ``to`` late by ``delay_s`` and lost with probability ``loss``;
        the address and port its processes reach ``to``'s ``port`` at then, and how it was made.

        With ``tc netem`` on ``name``'s ``eth0`` where the kernel has it (``sch_netem``): the address of ``to``
        itself. Else through a relay on ``name`` (``tests/netdelay.py``: each chunk late, a lost one as late as a
        TCP retransmission makes it) at ``127.0.0.1:port``."""
        netem = subprocess.run(
            [*self.run(name), "tc", "qdisc", "add", "dev", "eth0", "root", "netem", "delay", f"{1000 * delay_s}ms",
             "loss", f"{100.0 * loss}%"],
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
        if netem.returncode == 0:
            return f"{self.addr[to]}:{port}", "netem"
        relay = subprocess.Popen(
            [*self.run(name), sys.executable, str(Path(__file__).with_name("netdelay.py")), str(port),
             self.addr[to], str(port), repr(delay_s), repr(loss), "1"],
            stdout=subprocess.PIPE, text=True, start_new_session=True,
        )  # fmt: skip
        self.relays.append(relay)
        assert relay.stdout is not None and relay.stdout.readline().startswith("READY"), "the relay did not start"
        return f"127.0.0.1:{port}", f"relay (no netem here: {netem.stderr.strip()})"

    def pids(self) -> set[int]:
        """The processes in any of the namespaces."""
        out: set[int] = set()
        for ns in (*self.ns.values(), self.switch):
            listed = _ip("netns", "pids", ns, check=False)
            out |= {int(p) for p in listed.stdout.split() if p.isdigit()}
        return out

    def remove(self) -> None:
        """Kill what runs in the namespaces, then delete them (their interfaces go with them)."""
        for _ in range(50):
            pids = self.pids()
            if not pids:
                break
            for pid in pids:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            time.sleep(0.1)
        for relay in self.relays:
            with contextlib.suppress(subprocess.TimeoutExpired):
                relay.wait(timeout=5)
            if relay.stdout is not None:
                relay.stdout.close()
        for ns in (*self.ns.values(), self.switch):
            _ip("netns", "del", ns, check=False)

    def leftovers(self) -> list[str]:
        """What of these hosts is still there: namespaces of theirs, processes in them."""
        listed = _ip("netns", "list", check=False).stdout.split()
        left = [ns for ns in (*self.ns.values(), self.switch) if ns in listed]
        return left + [f"pid {p}" for p in sorted(self.pids())] if left else []
