"""The processes' Linux tuning: one switch turns all of it off, and on it does what it says."""

from __future__ import annotations

import gc
import subprocess
import sys

import pytest

from sitl_formation.host import tuning


@pytest.fixture
def off(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(tuning.SWITCH, "0")


def test_the_switch_turns_every_tuning_off(off: None, monkeypatch: pytest.MonkeyPatch) -> None:
    assert not tuning.enabled()
    name = "sitl_formation_no_such_module_to_keep_out"
    tuning.keep_out((name,))
    assert name not in sys.modules
    assert tuning.release_llvm_pages() == 0.0
    frozen = gc.get_freeze_count()
    with tuning.startup_gc():
        assert gc.isenabled()
        tuning.freeze_heap()
    assert gc.get_freeze_count() == frozen
    with pytest.raises(SystemExit) as ended:
        tuning.exit_now(4)
    assert ended.value.code == 4


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the tuning is Linux's")
def test_on_linux_it_is_on_by_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(tuning.SWITCH, raising=False)
    assert tuning.enabled()
    name = "sitl_formation_no_such_module_to_keep_out"
    monkeypatch.delitem(sys.modules, name, raising=False)
    tuning.keep_out((name,))
    with pytest.raises(ImportError):
        __import__(name)
    assert gc.isenabled()
    with tuning.startup_gc():
        assert not gc.isenabled()
    assert gc.isenabled()


@pytest.mark.parametrize(("switch", "rc"), [("1", 3), ("0", 5)])
def test_exit_now_leaves_with_its_code_and_stdout_written(switch: str, rc: int) -> None:
    code = f"from sitl_formation.host.tuning import exit_now; print('flown', end=''); exit_now({rc})"
    env = {"PATH": "/usr/bin:/bin", tuning.SWITCH: switch}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    assert (done.returncode, done.stdout) == (rc, "flown")
