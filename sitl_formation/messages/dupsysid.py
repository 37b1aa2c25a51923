"""Plan parts into reports, and the duplicate-sysid policy: what a receiver does when two vehicles claim one sysid.

:class:`PlanAssembler` collects the DEBUG_FLOAT_ARRAY "plan" parts of each sender
(layout: :mod:`.plan`) into reports (:class:`~sitl_formation.messages.types.PeerReport`),
checking every value against the receiver's limits.

A second vehicle on a sysid already in use (a process started twice with one
``--id``, or an insider holding the fleet key) shows as two different reports
from that sysid for the same sim time. One sender's reports arrive in time
order (reports of different senders may interleave), and a genuine sender sends
one report per sim time, so the receiver keeps, per sender, the last
:data:`RECENT_REPORTS` report times it took with the bytes of each plan part. A
part for one of those times that differs from the part taken (or whose part
count differs) is refused as ``duplicate_sysid``; an exact copy is ``stale``, as
is any part older than the sender's newest report that is not remembered (a
late or reordered frame: it cannot be told from a duplicate, and is refused
either way; so the remembered parts only name the reason, they never decide
what is taken). The first report seen is kept: the receiver cannot know which sender is
genuine. (With signing, two such processes also share one signing stream,
(sysid, compid, link_id), so many of the second one's frames are refused as
``replay`` before their content is read.) If the two reports' parts interleave, so that the first is
still incomplete when a differing part arrives, that sim time is dropped for
the sender (its parts can no longer be told apart, and a report made of both
would be one neither vehicle sent) and every later part of it is refused as
``duplicate_sysid``. Memory stays bounded: at most :data:`RECENT_REPORTS`
reports' parts (232 bytes a part) and :data:`MAX_PENDING_PLANS` partial plans per
sysid, and sysids are one byte.

It imports the plan's layout, the bounds and the report type; no pymavlink, no framing, no codec.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sitl_formation.limits import POS_MAX_M, V_MAX_MPS
from sitl_formation.messages.plan import (
    N_MAX,
    PARTS_MAX,
    PLAN_FLOATS_PER_PART,
    PLAN_HEADER_FLOATS,
    PLAN_PART,
    PSI_MAX_RAD,
    U_MAX,
    Reason,
)
from sitl_formation.messages.types import PeerReport

MAX_PENDING_PLANS = 4
"""Partial plans kept per sender; a newer one evicts the oldest."""
RECENT_REPORTS = 16
"""Report times remembered per sender after delivery (1.6 s at 10 Hz), each with the bytes of every part,
to tell a second vehicle using the same sysid (a different report for a time already taken) from a late
copy of the one taken."""


@dataclass(slots=True)
class _Plan:
    n_parts: int
    parts: dict[int, tuple[float, ...]]
    raw: dict[int, bytes]
    """Each part's floats as little-endian float32 bytes."""
    n_inputs: int | None
    """N, known once part 0 is in."""


_Taken = tuple[int, tuple[bytes, ...]] | None
"""A report time a sender used: (its part count, each part's float32 bytes), or None for a time two
senders contested before either report was whole (nothing of it was delivered)."""


class PlanAssembler:
    """Collects DEBUG_FLOAT_ARRAY "plan" parts per (sysid, time_usec) into reports.

    :meth:`offer` either refuses a part (returning the reason, changing nothing,
    except that a part contradicting a partial plan drops that plan's time: see
    the module doc) or takes it. Parts may come in any order and more than once; a sender keeps
    at most ``max_pending`` partial plans (a newer one evicts the oldest); a
    delivered report evicts its sender's partial plans of that time and earlier,
    and later parts of those times are refused as stale, or as duplicate_sysid if
    they differ from the delivered report's (its last ``max_recent`` times are
    remembered with the bytes of each part; see the module doc).
    """

    def __init__(self, max_pending: int, max_recent: int = RECENT_REPORTS) -> None:
        if max_pending < 1 or max_recent < 1:
            raise ValueError(f"max_pending and max_recent must be >= 1, got {max_pending}, {max_recent}")
        self._max_pending = max_pending
        self._max_recent = max_recent
        self._pending: dict[int, dict[int, _Plan]] = {}
        self._delivered: dict[int, int] = {}
        self._taken: dict[int, dict[int, _Taken]] = {}
        """Per sender, its last report times taken (in time order), see :data:`_Taken`."""

    def pending(self) -> int:
        return sum(len(plans) for plans in self._pending.values())

    def remembered(self) -> int:
        return sum(len(times) for times in self._taken.values())

    def _late(self, sysid: int, time_usec: int, n: int, p: int, data: Sequence[float], raw: bytes | None) -> Reason:
        """Why a part for a time at or before the sender's last taken one is refused."""
        times = self._taken.get(sysid)
        if times is None or time_usec not in times:
            return "stale"
        taken = times[time_usec]
        if taken is None:
            return "duplicate_sysid"
        n_taken, parts = taken
        if n != n_taken:
            return "duplicate_sysid"
        if raw is None:
            raw = PLAN_PART.pack(*data)
        return "stale" if raw == parts[p] else "duplicate_sysid"

    def _take(self, sysid: int, time_usec: int, taken: _Taken) -> None:
        """Record ``time_usec`` as the sender's newest time taken: its partial plans up to it go."""
        plans = self._pending.get(sysid)
        if plans is not None:
            for t in [t for t in plans if t <= time_usec]:
                del plans[t]
            if not plans:
                del self._pending[sysid]
        self._delivered[sysid] = time_usec
        times = self._taken.setdefault(sysid, {})
        times[time_usec] = taken
        if len(times) > self._max_recent:
            del times[next(iter(times))]  # the oldest: times are taken in increasing order

    def offer(
        self, sysid: int, time_usec: int, array_id: int, data: Sequence[float], raw: bytes | None = None
    ) -> tuple[Reason | None, PeerReport | None]:
        """``data``: the part's floats as decoded (float32 values); ``raw``, if known, the same as the
        payload's little-endian float32 bytes."""
        p, n = array_id & 0xFF, array_id >> 8
        if not (1 <= n <= PARTS_MAX and p < n) or len(data) != PLAN_FLOATS_PER_PART or time_usec % 1000:
            return "bad_value", None
        last = self._delivered.get(sysid)
        if last is not None and time_usec <= last:
            return self._late(sysid, time_usec, n, p, data, raw), None
        values = data if type(data) is tuple else tuple(float(f) for f in data)
        # Every value must be finite and within its limits: the comparisons below are false for NaN.
        n_inputs: int | None = None
        if p == 0:
            v, psi, px, py, nf = values[:PLAN_HEADER_FLOATS]
            if not (0.0 < v < V_MAX_MPS and abs(psi) <= PSI_MAX_RAD and abs(px) <= POS_MAX_M and abs(py) <= POS_MAX_M):
                return "bad_value", None
            if not 1 <= nf <= N_MAX or nf != int(nf):
                return "bad_value", None
            n_inputs = int(nf)
            if -(-(PLAN_HEADER_FLOATS + 2 * n_inputs) // PLAN_FLOATS_PER_PART) != n:  # plan_parts(N)
                return "bad_value", None
            inputs = values[PLAN_HEADER_FLOATS:]
        else:
            inputs = values
        # max |u| <= U_MAX, all finite, in one C call mostly: hypot is NaN or inf if any u is, and
        # never below max |u| (it is within an ulp of the Euclidean norm, and the float32 values
        # nearest U_MAX are far more than an ulp from it); only above U_MAX is max |u| needed.
        norm = math.hypot(*inputs)
        if not norm <= U_MAX and (not math.isfinite(norm) or max(inputs) > U_MAX or min(inputs) < -U_MAX):
            return "bad_value", None

        plans = self._pending.get(sysid, {})
        plan = plans.get(time_usec)
        if plan is not None:
            # Two different reports for one (sysid, time): two senders. The parts taken so far may be
            # either's, so the time is dropped (see the module doc).
            old = plan.parts.get(p)
            if plan.n_parts != n or (old is not None and old != values):
                self._take(sysid, time_usec, None)
                return "duplicate_sysid", None
            if old is not None:
                return None, None  # an exact copy of a part already here
            if plan.n_inputs is not None:
                n_inputs = plan.n_inputs
        # The last part's padding must be zero; check it as soon as N and that part are both known.
        last_part = values if p == n - 1 else (plan.parts.get(n - 1) if plan is not None else None)
        if n_inputs is not None and last_part is not None:
            used = PLAN_HEADER_FLOATS + 2 * n_inputs - PLAN_FLOATS_PER_PART * (n - 1)
            if any(last_part[used:]):  # a float is true iff != 0.0 (-0.0 counts as zero)
                return "bad_value", None
        evict: int | None = None
        if plan is None and len(plans) >= self._max_pending:
            evict = min(plans)
            if time_usec < evict:
                return "stale", None

        # Every check passed: change state.
        if evict is not None:
            del plans[evict]
        if plan is None:
            plan = _Plan(n_parts=n, parts={}, raw={}, n_inputs=None)
            plans[time_usec] = plan
            self._pending[sysid] = plans
        plan.parts[p] = values
        plan.raw[p] = PLAN_PART.pack(*values) if raw is None else raw
        if p == 0:
            plan.n_inputs = n_inputs
        if len(plan.parts) < n or plan.n_inputs is None:
            return None, None
        parts = tuple([plan.raw[q] for q in range(n)])
        self._take(sysid, time_usec, (n, parts))
        # Views of one read-only float32 buffer: what PeerReport.make would copy them to.
        floats = np.frombuffer(b"".join(parts), dtype="<f4")
        nu = plan.n_inputs
        report = PeerReport(
            sysid,
            time_usec // 1000,
            floats[:4],
            floats[PLAN_HEADER_FLOATS : PLAN_HEADER_FLOATS + 2 * nu].reshape(nu, 2),
        )
        return None, report
