"""numba twin of :func:`sitl_formation.state.wrap_angles`, for the kernels of the model and the EKF.

The same arithmetic, ``pi - mod(pi - a, 2 pi)``, on one float (Python's float ``%`` is numpy's ``mod``),
checked against the numpy function bit for bit in the tests. Imports numba (through :mod:`._jit`) and
nothing of ``sitl_formation`` above :mod:`.state`.

It imports numba (through :mod:`sitl_formation._jit`) only.
"""

from __future__ import annotations

import numpy as np

from sitl_formation._jit import jit_numpy_errors as jit


@jit
def wrap_angle(a):  # type: ignore[no-untyped-def]
    """``a`` wrapped to (-pi, pi]: ``pi - mod(pi - a, 2 pi)``."""
    return np.pi - (np.pi - a) % (2.0 * np.pi)
