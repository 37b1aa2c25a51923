"""What several test modules share: the real-process launcher (:class:`Flight`), the fake wall clock, the short
scenario and the check that a lockstep run is the flight ``simulate`` flies (:func:`assert_same_flight`).

:class:`Flight` starts ``sitl-formation run ARGS`` in a process group of its own, its console in a file beside
its run folder (a file, not a pipe: a chatty flight never blocks on a full pipe nobody reads), and waits on the
flight's own events: ``ground: start`` in its ground.log, the sim time its ground reports (the launcher writes it
into the run's registry entry twice a second), its exit. :meth:`Flight.kill` kills the launcher's group and
every child's group, whatever state the flight is in; the ``run_flight`` fixture of ``tests/conftest.py`` calls it
for every flight a test started, the test passed or not. Tests use this module, the library never does; it
imports nothing of ``vehicles`` or ``ground``.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
SHORT = Path(__file__).parent / "scenarios" / "short.toml"
"""The paper's join-up with a kill at 10 s and a restore at 16 s inside 24 s of flight."""
KEY_ENV = "SITL_FORMATION_KEY"
START_TIMEOUT_S = 90.0  # a cold numba cache on a loaded 2-core machine: tens of seconds before "ground: start"
WAIT_TIMEOUT_S = 120.0
WALL = 1_750_000_000.0  # a fixed wall clock (Unix s) for signing timestamps


class FakeClock:
    """A wall clock (Unix s) for codecs and bridges: reads ``t``, moved on by ``step`` at every read (0: never),
    and by the test (``clock.t += 61.0``)."""

    def __init__(self, t: float = WALL, step: float = 0.0) -> None:
        self.t = t
        self.step = step

    def __call__(self) -> float:
        self.t += self.step
        return self.t


def alive(pid: int) -> bool:
    """``pid`` exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def wait_for(what: str, cond: Any, timeout_s: float = WAIT_TIMEOUT_S, poll_s: float = 0.05) -> None:
    """Until ``cond()`` is true; an AssertionError naming ``what`` after ``timeout_s`` (a hang, not a slow machine)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not after {timeout_s:.0f} s")
        time.sleep(poll_s)


class Flight:
    """``sitl-formation run ARGS --out OUT --no-progress [--no-figures]`` in its own process group.

    ``env``: changes to the test's environment for the launcher (a value of None removes the variable);
    ``figures``: let the ground draw the figures (off by default: a test that looks at them asks);
    ``command``: ``run``, or ``join`` (the vehicles of a flight whose ground is elsewhere; no figures to skip);
    ``prefix``: what the command runs under (``ip netns exec NS``: on another "host")."""

    def __init__(
        self,
        out: Path,
        args: Sequence[str],
        env: Mapping[str, str | None] | None = None,
        *,
        figures: bool = False,
        command: str = "run",
        prefix: Sequence[str] = (),
    ) -> None:
        self.out = out
        full = dict(os.environ)
        for k, v in (env or {}).items():
            if v is None:
                full.pop(k, None)
            else:
                full[k] = v
        out.parent.mkdir(parents=True, exist_ok=True)
        self.console_path = out.parent / f"{out.name}.console.txt"
        self._console = open(self.console_path, "w")  # noqa: SIM115 - the child's stdout until kill() or wait()
        self.proc = subprocess.Popen(
            [
                *prefix,
                sys.executable,
                "-m",
                "sitl_formation",
                command,
                *args,
                "--out",
                str(out),
                "--no-progress",
                *(() if figures or command == "join" else ("--no-figures",)),
            ],
            stdout=self._console,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=full,
            cwd=REPO,
            start_new_session=True,
        )
        self._run_id: str | None = None

    # ---------------------------------------------------------------- what it wrote

    def console(self) -> str:
        return self.console_path.read_text(errors="replace")

    def log(self, name: str) -> str:
        p = self.out / "logs" / f"{name}.log"
        return p.read_text(errors="replace") if p.exists() else ""

    def children(self) -> dict[str, int]:
        """The launcher's children by name (``ground``, ``vehicle-N``, ``router``), from its processes.json."""
        p = self.out / "logs" / "processes.json"
        try:
            return {k: int(v) for k, v in json.loads(p.read_text()).items()}
        except (OSError, ValueError):  # not written yet, or being rewritten
            return {}

    @property
    def run_id(self) -> str:
        if self._run_id is None:
            self._run_id = str(json.loads((self.out / "logs" / "launch.json").read_text())["run_id"])
        return self._run_id

    def registry(self) -> dict[str, Any]:
        """The run's registry entry (``launch.runs_dir()/RUN_ID.json``)."""
        from sitl_formation.launch.launcher import runs_dir

        return dict(json.loads((runs_dir() / f"{self.run_id}.json").read_text()))

    def summary(self) -> dict[str, Any]:
        return dict(json.loads((self.out / "summary.json").read_text()))

    def events(self) -> list[dict[str, Any]]:
        return [json.loads(line) for line in (self.out / "events.jsonl").read_text().splitlines()]

    # ---------------------------------------------------------------- waiting on the flight's own events

    def _check_running(self, what: str) -> None:
        if self.proc.poll() is not None:
            raise AssertionError(
                f"the launcher exited ({self.proc.returncode}) before {what}:\n{self.console()}\n{self.log('ground')}"
            )

    def wait_started(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Until ``ground: start`` is in the ground's log: every process is up and tick 0 is going out."""
        deadline = time.monotonic() + timeout_s
        while "ground: start" not in self.log("ground"):
            self._check_running("the flight started")
            if time.monotonic() > deadline:
                raise AssertionError(f"no 'ground: start' after {timeout_s} s:\n{self.log('ground')}")
            time.sleep(0.05)

    def sim_time(self) -> float | None:
        """The flight's sim time as its ground last reported it (twice a second; None: not reported yet)."""
        try:
            t = self.registry().get("t_s")
        except (OSError, ValueError, KeyError):  # no registry entry yet, or the run's over
            return None
        return None if t is None else float(t)

    def wait_sim_time(self, t_s: float, timeout_s: float = WAIT_TIMEOUT_S) -> float:
        """Until the flight has flown ``t_s`` of sim time (by its ground's clock, however loaded the machine);
        the sim time reported then (at most half a second of sim time later in real time)."""
        deadline = time.monotonic() + timeout_s
        while True:
            t = self.sim_time()
            if t is not None and t >= t_s - 1e-9:
                return t
            self._check_running(f"sim time {t_s} s (at {t})")
            if time.monotonic() > deadline:
                raise AssertionError(f"sim time {t_s} s not reached after {timeout_s} s (at {t})")
            time.sleep(0.05)

    def wait(self, timeout_s: float = WAIT_TIMEOUT_S) -> tuple[int, str]:
        """The launcher's exit code and its console, once it has exited."""
        rc = self.proc.wait(timeout=timeout_s)
        if not self._console.closed:
            self._console.close()
        return rc, self.console()

    def finish(self, timeout_s: float = WAIT_TIMEOUT_S) -> dict[str, Any]:
        """Wait for a flight that must end well (exit 0); its summary."""
        rc, out = self.wait(timeout_s)
        assert rc == 0, f"launcher exit {rc}:\n{out}\n{self.log('ground')}"
        return self.summary()

    def assert_all_gone(self, timeout_s: float = 5.0) -> None:
        """Every process the launcher started has ended (within ``timeout_s`` of its exit)."""
        kids = self.children()
        assert kids, "the launcher recorded no processes"
        deadline = time.monotonic() + timeout_s
        while any(alive(p) for p in kids.values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [n for n, p in kids.items() if alive(p)]

    # ---------------------------------------------------------------- teardown

    def kill(self) -> None:
        """SIGKILL the launcher's group and every child's group; idempotent, whatever state the flight is in."""
        from sitl_formation.launch.launcher import runs_dir

        with contextlib.suppress(OSError, ValueError, KeyError):  # a killed launcher leaves its registry entry
            (runs_dir() / f"{self.run_id}.json").unlink(missing_ok=True)
            (runs_dir() / f"{self.run_id}.key").unlink(missing_ok=True)  # and its sim key file
        for pid in (self.proc.pid, *self.children().values()):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=10)
        if not self._console.closed:
            self._console.close()


def assert_same_flight(run: Mapping[str, Any], simulated: Mapping[str, Any]) -> None:
    """A lockstep run's summary against simulate's for the same scenario and seed: the same flight."""
    assert run["lockstep_timeouts"] == 0  # every v2v bundle arrived in time: the flight can equal simulate's
    assert run["duration_s"] == simulated["duration_s"]
    assert [a["sysid"] for a in run["vehicles"]] == [b["sysid"] for b in simulated["vehicles"]]
    for a, b in zip(run["vehicles"], simulated["vehicles"], strict=True):
        assert a["total_cost"] == pytest.approx(b["total_cost"], rel=1e-9, abs=1e-9)
        for key in ("formation_error_rms_m", "formation_error_max_m"):
            assert (a.get(key) is None) == (b.get(key) is None)
            if b.get(key) is not None:
                assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-9)
        assert a["iterations_total"] == b["iterations_total"]
        assert a["mode_changes"] == b["mode_changes"]
        assert a["v2v_delivered"] == b["v2v_delivered"]
