"""sitl-formation: leader-follower UAV formation flight under communication failure.

The library holds everything a process is made of and runs no process of its own.
The numerics (``model``, ``sensors``, ``estimation``, ``control``, ``guidance``,
``vehicle``) are pure: they do no I/O, read no clock and log nothing.
``__version__`` is the installed distribution's version (``pyproject.toml`` is the
one place it is written), read from its metadata when first asked for.

It imports nothing: a process imports only the modules it uses.
"""

from __future__ import annotations

DISTRIBUTION = "sitl-formation"
"""The name this package is installed under (``pip show sitl-formation``)."""

__version__: str


def version() -> str:
    """The version of the installed distribution :data:`DISTRIBUTION`, from its metadata;
    ``"0+unknown"`` when the sources run without being installed."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version(DISTRIBUTION)
    except PackageNotFoundError:
        return "0+unknown"


def __getattr__(name: str) -> str:
    # ``__version__`` on demand: a UAV process imports this package and need not read metadata.
    if name == "__version__":
        return version()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
