"""What vehicles say to each other: typed values, and their MAVLink 2 wire form.

* :mod:`.types` -- :class:`PeerReport` and :class:`ModeChange`, the values the
  brain speaks in (it imports nothing of pymavlink).
* :mod:`.sim` -- the typed messages of the sim plane between the processes.
* :mod:`.tlog` -- the standard MAVLink telemetry log.
* :mod:`.codec` -- ``Encoder`` / ``Decoder``: typed values <-> bytes of MAVLink 2
  frames of the common dialect, no sockets; the only module that sees pymavlink
  message objects.
* :mod:`.framing` -- the X.25 CRC, the frame header and payload layouts, and the
  framer that finds whole, CRC-valid frames in bytes.
* :mod:`.plan` -- the plan's DEBUG_FLOAT_ARRAY layout, the receiver's limits on it,
  and the reasons a decoder refuses a frame.
* :mod:`.dupsysid` -- plan parts assembled into reports, and the duplicate-sysid
  policy (two vehicles claiming one sysid).
* :mod:`.geodesy` -- the local frame to latitude and longitude and back.
* :mod:`.signing` -- MAVLink 2 signing verification done by us, signing
  timestamps and key loading.

The codec and signing modules are imported explicitly by the processes that need
them, so the numerics that only need the types never load the generated dialect.
"""
