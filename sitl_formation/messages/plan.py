"""The NMPC plan on the wire: the layout of its DEBUG_FLOAT_ARRAY parts, the limits a receiver holds it to,
and the reasons a receiver refuses a frame.

A :class:`~sitl_formation.messages.types.PeerReport` travels as DEBUG_FLOAT_ARRAY
frames named "plan", one frame per part p: floats F = [V, psi, x, y, N, u_0_1,
u_0_2, ..., u_{N-1}_2] (float32), part p carries F[58p : 58p + 58] zero-padded,
array_id = p | (n_parts << 8). The encoder (:mod:`.codec`) writes that layout and
the assembler (:mod:`.dupsysid`) reads it back; both take it from here.

It imports the bounds (:mod:`sitl_formation.limits`) and the standard library only: no pymavlink, no codec.
"""

from __future__ import annotations

import struct
from typing import Literal

from sitl_formation.limits import PLAN_INPUTS_MAX

Reason = Literal[
    "bad_signature", "unsigned", "replay", "stale", "malformed", "bad_value", "own_sysid", "duplicate_sysid"
]
"""Why the :class:`~sitl_formation.messages.codec.Decoder` refused a frame (the keys of ``Decoder.rejected``
pair it with a sysid)."""

PLAN_NAME = "plan"
PLAN_FLOATS_PER_PART = 58
"""DEBUG_FLOAT_ARRAY carries 58 floats a frame."""
PLAN_HEADER_FLOATS = 5
"""[V, psi, x, y, N] before the inputs."""
N_MAX = PLAN_INPUTS_MAX
"""Longest plan (inputs) a report may carry (the scenario's horizon is bounded by the same constant)."""

PSI_MAX_RAD = 4.0
U_MAX = 1e3
"""Receiver-side limits: a report with 0 < V < V_MAX_MPS, |psi| <= PSI_MAX, |x|, |y| <= POS_MAX_M (those two
from :mod:`sitl_formation.limits`), |u| <= U_MAX."""

PLAN_PART = struct.Struct(f"<{PLAN_FLOATS_PER_PART}f")
"""DEBUG_FLOAT_ARRAY.data of one part: its floats as little-endian float32 bytes."""


def plan_parts(n_inputs: int) -> int:
    """How many DEBUG_FLOAT_ARRAY parts carry a plan of ``n_inputs`` inputs."""
    return -(-(PLAN_HEADER_FLOATS + 2 * n_inputs) // PLAN_FLOATS_PER_PART)


PARTS_MAX = plan_parts(N_MAX)
