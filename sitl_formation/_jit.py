"""The decorator every numba kernel of the package is compiled with.

``njit(cache=True, nogil=True)``: compiled lazily on the first call (importing a
kernel module compiles nothing), the machine code kept in numba's on-disk cache
so that the next process only loads it (see :func:`sitl_formation.brain.warmup.warmup`). Where numba
finds no writable cache directory at all (a read-only install and HOME), the
kernel is compiled in memory instead, silently. No ``fastmath``: the kernels do
the IEEE arithmetic of the numpy formulations they replace.

This module itself does not import numba (only the decorators do, when a kernel
module is imported), so numerics modules can use :func:`kernel_array` at no
import cost.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray


def make_jit(error_model: Literal["python", "numpy"] = "python") -> Callable[[Callable[..., Any]], Any]:
    """The decorator, with numba's ``error_model``: "python" raises ZeroDivisionError on a division by
    zero, "numpy" gives inf or NaN as the numpy code a kernel replaces does."""

    def deco(fn: Callable[..., Any]) -> Any:
        from numba import njit  # type: ignore[import-untyped, unused-ignore]

        try:
            return njit(cache=True, nogil=True, error_model=error_model)(fn)
        except RuntimeError:
            # "cannot cache function ...: no locator available": no writable
            # cache dir anywhere; compile in memory instead.
            return njit(cache=False, nogil=True, error_model=error_model)(fn)

    return deco


jit = make_jit()
"""``fn`` as a numba kernel, with the on-disk cache where there is one (Python's error model)."""

jit_numpy_errors = make_jit("numpy")
"""As :data:`jit`, with numpy's error model: the kernels that replace numpy formulations."""


def kernel_array(value: object, dtype: type[np.generic] = np.float64) -> NDArray[Any]:
    """``value`` as a C-contiguous, writeable array of ``dtype``: one numba specialization per kernel.

    numba compiles a kernel again for every new layout (C, F, strided) and for
    read-only arrays; this copies only an input that is not already so.
    """
    arr = np.ascontiguousarray(value, dtype=dtype)
    if not arr.flags.writeable:
        arr = arr.copy()
    return arr
