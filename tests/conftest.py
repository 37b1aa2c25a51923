"""Fixtures shared by every test module, and the layer each test belongs to.

``numba_kernels``: the suite's first test compiles the numba kernels into numba's cache once, over the cores
(:mod:`sitl_formation.launch.precompile`), as ``sitl-formation run`` does on a cold cache, so that no test's flight has
every one of its processes compile them at once. With the cache warm it costs a few stat calls.

``run_flight``: starts ``sitl-formation run ARGS`` as a :class:`helpers.Flight` (its own process group) and kills
every group it started when the test ends, passed or failed. ``fake_clock``: a fixed wall clock.

Layers (markers registered in pyproject.toml, ``--strict-markers``): ``unit`` (numerics and pure parts in one
process), ``closedloop`` (seeded flights in one process: simulate, the in-memory bus) and ``integration`` (real
processes, sockets, Zenoh sessions). A test keeps a layer marker it carries; otherwise one that uses a fixture of
``INTEGRATION_FIXTURES`` is ``integration``, and the rest take their module's layer from ``LAYERS`` (a module missing there is an error:
a new module says what it tests). ``pytest -m "not integration"`` runs the first two layers.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import signal
import tempfile
from collections.abc import Callable, Iterator, Mapping
from contextlib import nullcontext
from pathlib import Path

import pytest
from helpers import FakeClock, Flight

from sitl_formation.launch import precompile as warmup

pytest_plugins = ["no_skip"]  # SITL_FORMATION_NO_SKIP=1 (.ci/run) makes a skip a failure

LAYER_MARKERS = ("unit", "closedloop", "integration")
INTEGRATION_FIXTURES = {"run_flight", "real_run"}  # a test that uses one of these runs real processes

LAYERS: dict[str, str] = {
    "test_bus": "integration",  # real Zenoh sessions, UDP sockets, a router process
    "test_cli": "unit",
    "test_clock": "unit",
    "test_closed_loop": "closedloop",
    "test_codec": "unit",
    "test_control": "unit",
    "test_duplicate_sysid": "unit",
    "test_estimation": "unit",
    "test_examples": "integration",  # runs the examples as scripts
    "test_extras": "unit",
    "test_floods": "integration",
    "test_faults": "closedloop",
    "test_faults_live": "integration",  # real-time flights with processes killed, frozen, squatted
    "test_gcs": "integration",  # a GCS bridge on real UDP sockets
    "test_gcs_commands": "integration",  # the GCS bridge's orders on real UDP sockets
    "test_gcs_orders": "integration",  # a ground station flies the leader of a lockstep flight
    "test_ground_parts": "unit",
    "test_guidance": "unit",
    "test_guided": "closedloop",  # and a lockstep run over both transports (run_flight: integration)
    "test_hosts": "unit",
    "test_import_graph": "unit",
    "test_integration": "integration",
    "test_kernels": "unit",
    "test_logreport": "closedloop",
    "test_model": "unit",
    "test_monitor": "unit",
    "test_multihost": "integration",  # network namespaces as hosts, real processes in them
    "test_orders": "closedloop",  # and a mission flown in simulate
    "test_no_skip": "integration",  # fresh pytest processes
    "test_radio": "unit",
    "test_receivers": "unit",
    "test_report": "closedloop",
    "test_runs": "unit",
    "test_scale": "closedloop",
    "test_scenario": "unit",
    "test_seal": "unit",
    "test_seal_live": "integration",
    "test_security": "integration",
    "test_sensors": "unit",
    "test_signing": "unit",
    "test_sim_messages": "unit",
    "test_supervisor": "unit",
    "test_sweep": "closedloop",  # short seeded sweeps in process
    "test_tlog": "unit",
    "test_tree": "unit",
    "test_tree_flight": "closedloop",
    "test_tree_live": "integration",  # a tree flown as real processes in lockstep
    "test_tuning": "unit",
    "test_turn_tracker": "unit",
    "test_imm_tracker": "unit",
    "test_radar_separation": "unit",
    "test_vehicle_imports": "integration",  # fresh interpreters that import a vehicle process
    "test_vehicle_parts": "unit",
    "test_vehicle_process": "unit",
    "test_warmup": "integration",  # fresh interpreters compiling numba's cache
    "test_zenoh_security": "integration",
}


def pytest_configure(config: pytest.Config) -> None:
    """Under pytest-xdist, each worker gets a flight registry of its own (``$XDG_RUNTIME_DIR``, inherited by the
    flights and tools it starts): the flights of one worker are never among another's ``ps``, ``stop`` or
    ``link`` candidates, as two users' flights are not.

    SIGINT as at a terminal, even where the suite was started with it ignored (a background job of a script
    inherits SIG_IGN, and a launcher keeps an ignored signal ignored): the tests that stop a flight by Ctrl-C
    send SIGINT and must see it taken, and the flights they start inherit this disposition."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker is not None:
        xdg = Path(tempfile.mkdtemp(prefix=f"sitl-formation-tests-{worker}-"))  # 0700, this user's
        os.environ["XDG_RUNTIME_DIR"] = str(xdg)
        config.add_cleanup(lambda: shutil.rmtree(xdg, ignore_errors=True))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if any(item.get_closest_marker(m) is not None for m in LAYER_MARKERS):
            continue
        if INTEGRATION_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.integration)
            continue
        module = item.path.stem
        if module not in LAYERS:
            raise pytest.UsageError(f"tests/conftest.py: {module} has no layer in LAYERS ({', '.join(LAYER_MARKERS)})")
        item.add_marker(getattr(pytest.mark, LAYERS[module]))


@pytest.fixture(scope="session", autouse=True)
def numba_kernels(tmp_path_factory: pytest.TempPathFactory) -> None:
    # pytest-xdist's workers share the parent of their base temp dirs (one per session): the first to take
    # the lock compiles, the others wait and then find the cache warm. Without workers there is nobody to wait for.
    workers = "PYTEST_XDIST_WORKER" in os.environ
    with open(tmp_path_factory.getbasetemp().parent / "numba_kernels.lock", "a") if workers else nullcontext() as lock:
        if lock is not None:
            fcntl.flock(lock, fcntl.LOCK_EX)
        if warmup.is_warm() is False:
            warmup.compile_kernels()


@pytest.fixture
def run_flight(tmp_path: Path) -> Iterator[Callable[..., Flight]]:
    """``run_flight(*ARGS, name="run", env=None, figures=False)``: ``sitl-formation run ARGS`` with its run
    folder at ``tmp_path/name``, ``env`` changing the test's environment for it (None removes a variable),
    the figures drawn only when asked."""
    started: list[Flight] = []

    def start(
        *args: str, name: str = "run", env: Mapping[str, str | None] | None = None, figures: bool = False
    ) -> Flight:
        f = Flight(tmp_path / name, args, env, figures=figures)
        started.append(f)
        return f

    yield start
    for f in started:  # torn down even when the test failed
        f.kill()


@pytest.fixture
def fake_clock() -> FakeClock:
    return FakeClock()
