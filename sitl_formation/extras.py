"""The optional dependencies: what a vehicle process does without, and the one-line error when they are missing.

A UAV process needs numpy, numba, pymavlink and Zenoh only (the package's dependencies). The ground process
and the commands that analyse or show flights (figures, Table I's intervals, the monitor, the progress bar)
also need the ``analysis`` extra: scipy, matplotlib and rich. ``pip install "sitl-formation[analysis]"``
installs them; the README's ``pip install -e ".[test]"`` does too. This module imports nothing of
``sitl_formation`` and none of the extras (it only asks whether they can be found).
"""

from __future__ import annotations

import importlib.util
from typing import Final

ANALYSIS: Final = ("scipy", "matplotlib", "rich")
"""The modules of the ``analysis`` extra."""


def missing_analysis(what: str) -> str | None:
    """One line saying that ``what`` needs the modules of :data:`ANALYSIS` that cannot be found, and how to
    install them; None when all can be found."""
    missing = [name for name in ANALYSIS if not _found(name)]
    if not missing:
        return None
    return (
        f"{what} needs {', '.join(missing)} (the analysis extra), not installed here: "
        'pip install "sitl-formation[analysis]"'
    )


def _found(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):  # a finder that refuses it, or a broken entry in sys.modules
        return False
