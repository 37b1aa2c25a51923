"""What vehicles say to each other: typed values, and their MAVLink 2 wire form.

* :mod:`.types` -- :class:`PeerReport` and :class:`ModeChange`, the values the
  brain speaks in (re-exported here, so ``from sitl_formation.messages import
  PeerReport`` keeps working and imports nothing of pymavlink).
* :mod:`.codec` -- ``Encoder`` / ``Decoder``: typed values <-> bytes of MAVLink 2
  frames of the common dialect, no sockets; the only module that sees pymavlink
  message objects.
* :mod:`.signing` -- MAVLink 2 signing verification done by us, signing
  timestamps and key loading.

The codec and signing modules are imported explicitly by the processes that need
them, so the numerics that only need the types never load the generated dialect.
"""

from __future__ import annotations

from .types import ModeChange, PeerReport

__all__ = ["ModeChange", "PeerReport"]
