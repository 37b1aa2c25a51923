"""sitl-formation: leader-follower UAV formation flight under communication failure.

The library holds everything a process is made of and runs no process of its own.
The numerics (``model``, ``sensors``, ``estimation``, ``control``, ``guidance``,
``vehicle``) are pure: they do no I/O, read no clock and log nothing.
"""

__version__ = "0.1.0"
