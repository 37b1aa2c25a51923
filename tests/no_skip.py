"""A pytest plugin that turns every skip into a failure when ``SITL_FORMATION_NO_SKIP=1`` (``.ci/run`` sets it).

On the machines CI runs on every test can run (the test extra installs what each needs), so a skip there is a
missing dependency or a broken guard, never a pass. Without the switch a skip stays a skip, for a developer on a
machine that cannot run everything. Registered by tests/conftest.py; imports only pytest and the standard library.
"""

from __future__ import annotations

import os

import pytest

NO_SKIP_ENV = "SITL_FORMATION_NO_SKIP"


def _enforced() -> bool:
    return os.environ.get(NO_SKIP_ENV) == "1"


def _as_failure(report: pytest.TestReport | pytest.CollectReport) -> None:
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    report.outcome = "failed"
    report.longrepr = f"skipped ({reason}), and {NO_SKIP_ENV}=1 makes a skip a failure"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> object:
    outcome = yield
    report: pytest.TestReport = outcome.get_result()  # type: ignore[attr-defined]
    if _enforced() and report.skipped and not hasattr(report, "wasxfail"):
        _as_failure(report)
    return None


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector: pytest.Collector) -> object:
    outcome = yield
    report: pytest.CollectReport = outcome.get_result()  # type: ignore[attr-defined]
    if _enforced() and report.skipped:
        _as_failure(report)
    return None
