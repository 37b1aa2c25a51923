"""Fixtures shared by every test module.

``numba_kernels``: the suite's first test compiles the numba kernels into numba's cache once, over the cores
(:mod:`sitl_formation.warmup`), as ``sitl-formation run`` does on a cold cache, so that no test's flight has
every one of its processes compile them at once. With the cache warm it costs a few stat calls.
"""

from __future__ import annotations

import pytest

from sitl_formation import warmup


@pytest.fixture(scope="session", autouse=True)
def numba_kernels() -> None:
    if warmup.is_warm() is False:
        warmup.compile_kernels()
