"""The decorator every numba kernel of the package is compiled with.

``njit(cache=True, nogil=True)``: compiled lazily on the first call (importing a
kernel module compiles nothing), the machine code kept in numba's on-disk cache
so that the next process only loads it (see ``control.warmup``). Where numba
finds no writable cache directory at all (a read-only install and HOME), the
kernel is compiled in memory instead, silently. No ``fastmath``: the kernels do
the IEEE arithmetic of the numpy formulations they replace.

This module itself does not import numba (only :func:`jit` does, when a kernel
module is imported), so numerics modules can use :func:`kernel_array` at no
import cost.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray


def jit(fn: Callable[..., Any]) -> Any:
    """``fn`` as a numba kernel, with the on-disk cache where there is one."""
    from numba import njit  # type: ignore[import-untyped, unused-ignore]

    try:
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError:
        # "cannot cache function ...: no locator available": no writable
        # cache dir anywhere; compile in memory instead.
        return njit(cache=False, nogil=True)(fn)


def kernel_array(value: object, dtype: type[np.generic] = np.float64) -> NDArray[Any]:
    """``value`` as a C-contiguous, writeable array of ``dtype``: one numba specialization per kernel.

    numba compiles a kernel again for every new layout (C, F, strided) and for
    read-only arrays; this copies only an input that is not already so.
    """
    arr = np.ascontiguousarray(value, dtype=dtype)
    if not arr.flags.writeable:
        arr = arr.copy()
    return arr
