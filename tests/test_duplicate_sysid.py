"""A second vehicle claiming a sysid already in use: the Decoder's duplicate_sysid rule, and the supervisor's
on_ready (two processes saying ready as one sysid).

The rule (``sitl_formation/messages/dupsysid.py``, module doc): per sender, the last RECENT_REPORTS report
times taken are remembered with the bytes of each plan part; a different report for one of those times is
refused as ``duplicate_sysid`` (the first one seen is kept), an exact copy is ``stale`` as before, and
genuine senders, whose reports arrive in order per sender but interleaved across senders, never trip it.
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from helpers import WALL, FakeClock

from ground.supervisor import MAX_PIDS, Supervisor
from sitl_formation.config.load import load_scenario
from sitl_formation.messages.codec import Decoder, Encoder, ReportDecoded
from sitl_formation.messages.dupsysid import RECENT_REPORTS
from sitl_formation.messages.types import PeerReport

KEY = bytes(range(32))
SHORT = Path(__file__).parent / "scenarios" / "short.toml"


def report(rng: np.random.Generator, sysid: int, time_ms: int, n: int = 50) -> PeerReport:
    x = np.array([rng.uniform(15, 30), rng.uniform(-math.pi, math.pi), rng.uniform(-5e3, 5e3), rng.uniform(-5e3, 5e3)])
    return PeerReport.make(sysid, time_ms, x, rng.normal(scale=2.0, size=(n, 2)))


def frames_of(data: bytes) -> list[bytes]:
    out, i = [], 0
    while i < len(data):
        n = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        out.append(data[i : i + n])
        i += n
    return out


def reports(items: list) -> list[PeerReport]:
    return [it.report for it in items if isinstance(it, ReportDecoded)]


def same(a: PeerReport, b: PeerReport) -> bool:
    return (
        (a.sysid, a.time_ms) == (b.sysid, b.time_ms)
        and a.x.tobytes() == b.x.tobytes()
        and a.u_plan.tobytes() == b.u_plan.tobytes()
    )


# --------------------------------------------------------------------------- the Decoder


@pytest.mark.parametrize("pymavlink_decode", [False, True], ids=["fast", "pymavlink"])
def test_a_second_report_for_a_time_taken_is_refused_and_counted(pymavlink_decode: bool) -> None:
    rng = np.random.default_rng(1)
    first, second = Encoder(2), Encoder(2)  # two processes started with --id 2
    dec = Decoder(own_sysid=1, pymavlink_decode=pymavlink_decode)
    a, b = report(rng, 2, 100), report(rng, 2, 100)
    got = reports(dec.feed(first.report(a)))
    assert len(got) == 1 and same(got[0], a)
    assert reports(dec.feed(second.report(b))) == []
    assert dec.rejected == {("duplicate_sysid", 2): 2}  # both plan parts (N = 50: two DEBUG_FLOAT_ARRAYs)
    # whoever is first for a time is kept: here the second process, for 200
    b2, a2 = report(rng, 2, 200), report(rng, 2, 200)
    assert [same(r, b2) for r in reports(dec.feed(second.report(b2)))] == [True]
    assert reports(dec.feed(first.report(a2))) == []
    assert dec.rejected == {("duplicate_sysid", 2): 4}
    # and the senders' next reports still come through (the later time wins, as before)
    a3 = report(rng, 2, 300)
    assert [same(r, a3) for r in reports(dec.feed(first.report(a3)))] == [True]


def test_with_signing_the_duplicate_is_refused_for_its_content() -> None:
    """Both processes hold the fleet key and share one signing stream; the second one's frames that pass
    the replay check (its clock later) are refused for their content, and change no signing state."""
    rng = np.random.default_rng(2)
    c1, c2 = FakeClock(), FakeClock(WALL + 1.0)
    first, second = Encoder(2, key=KEY, link_id=2, wall_clock=c1), Encoder(2, key=KEY, link_id=2, wall_clock=c2)
    dec = Decoder(KEY, own_sysid=1, wall_clock=c1)
    a, b = report(rng, 2, 100), report(rng, 2, 100)
    assert len(reports(dec.feed(first.report(a)))) == 1
    plan_b = frames_of(second.report(b))[2:]
    for f in plan_b:
        assert dec.feed(f) == []
    assert dec.rejected == {("duplicate_sysid", 2): 2}
    c1.t += 0.1  # the first one's next report is no replay: the refused frames recorded no timestamp
    a2 = report(rng, 2, 200)
    assert [same(r, a2) for r in reports(dec.feed(first.report(a2)))] == [True]


def test_one_differing_part_is_enough() -> None:
    rng = np.random.default_rng(3)
    enc = Encoder(2)
    dec = Decoder()
    a = report(rng, 2, 100, n=120)  # five parts
    parts = frames_of(enc.report(a))[2:]
    assert len(reports(dec.feed(b"".join(parts)))) == 1
    u = np.array(a.u_plan)
    u[-1, 1] += 0.5  # only the last part differs
    parts_b = frames_of(Encoder(2).report(PeerReport.make(2, 100, a.x, u)))[2:]
    for p in parts_b:
        dec.feed(p)
    assert dec.rejected == {("stale", 2): 4, ("duplicate_sysid", 2): 1}
    # a second sender with another horizon (another part count) for the same time
    parts_c = frames_of(Encoder(2).report(PeerReport.make(2, 100, a.x, u[:50])))[2:]
    dec.feed(parts_c[0])
    assert dec.rejected[("duplicate_sysid", 2)] == 2


def test_an_exact_repeat_is_handled_as_before() -> None:
    rng = np.random.default_rng(4)
    enc = Encoder(2)
    dec = Decoder()
    a = report(rng, 2, 100)
    data = enc.report(a)
    parts = frames_of(data)[2:]
    assert dec.feed(parts[0]) == [] and dec.feed(parts[0]) == []  # a copy of a pending part: taken silently
    assert not dec.rejected and dec.pending_plans == 1
    assert len(reports(dec.feed(parts[1]))) == 1
    assert reports(dec.feed(data)) == []  # the whole report again: its plan parts are stale, as before
    assert dec.rejected == {("stale", 2): 2}
    # signed: a copy is a replay, before its content is read
    clock = FakeClock()
    enc_s = Encoder(2, key=KEY, link_id=2, wall_clock=clock)
    dec_s = Decoder(KEY, wall_clock=clock)
    data_s = enc_s.report(a)
    assert len(reports(dec_s.feed(data_s))) == 1
    assert reports(dec_s.feed(data_s)) == [] and dec_s.rejected == {("replay", 2): 4}


def test_older_times_and_times_out_of_memory_are_stale() -> None:
    """Time going back is refused as before (stale): a late or reordered genuine frame looks the same."""
    rng = np.random.default_rng(5)
    first, second = Encoder(2), Encoder(2)
    dec = Decoder()
    for t in range(100, 100 * (RECENT_REPORTS + 3), 100):
        assert len(reports(dec.feed(first.report(report(rng, 2, t))))) == 1
    newest = 100 * (RECENT_REPORTS + 2)
    dec.feed(second.report(report(rng, 2, newest - 50)))  # between two taken times: never taken by anyone
    assert dec.rejected == {("stale", 2): 2}
    dec.feed(second.report(report(rng, 2, 100)))  # taken, but no longer remembered
    assert dec.rejected == {("stale", 2): 4}
    dec.feed(second.report(report(rng, 2, newest - 100 * (RECENT_REPORTS - 1))))  # the oldest remembered
    assert dec.rejected == {("stale", 2): 4, ("duplicate_sysid", 2): 2}


def test_interleaved_parts_of_two_senders_drop_that_time() -> None:
    """The first report is incomplete when a differing part comes: the parts can no longer be told apart,
    so nothing of that time is delivered (a report made of both is one neither vehicle sent)."""
    rng = np.random.default_rng(6)
    a_parts = frames_of(Encoder(2).report(report(rng, 2, 100)))[2:]
    b_parts = frames_of(Encoder(2).report(report(rng, 2, 100)))[2:]
    dec = Decoder()
    out = []
    for f in (a_parts[0], b_parts[0], b_parts[1], a_parts[1]):
        out += dec.feed(f)
    assert reports(out) == [] and dec.pending_plans == 0
    assert dec.rejected == {("duplicate_sysid", 2): 3}
    nxt = report(rng, 2, 200)
    assert [same(r, nxt) for r in reports(dec.feed(Encoder(2).report(nxt)))] == [True]


def _interleave(rng: np.random.Generator, streams: dict[int, list[bytes]]) -> list[bytes]:
    """One datagram list: every stream's datagrams in their order, the streams randomly interleaved."""
    pos = dict.fromkeys(streams, 0)
    out = []
    while pos:
        s = list(pos)[int(rng.integers(len(pos)))]
        out.append(streams[s][pos[s]])
        pos[s] += 1
        if pos[s] == len(streams[s]):
            del pos[s]
    return out


@pytest.mark.parametrize("pymavlink_decode", [False, True], ids=["fast", "pymavlink"])
def test_interleaved_genuine_senders_are_never_refused(pymavlink_decode: bool) -> None:
    """Ten senders, their reports interleaved (per sender in order), some as parts in separate datagrams
    (within a report in any order), some sent twice, some lost: every report sent whole arrives, bit-exact,
    in order per sender; copies are stale; nothing is a duplicate_sysid."""
    rng = np.random.default_rng(7)
    streams: dict[int, list[bytes]] = {}
    sent: dict[int, list[PeerReport]] = {}
    copies = Counter[int]()
    for s in range(1, 11):
        enc = Encoder(s)
        streams[s], sent[s] = [], []
        for k in range(60):
            r = report(rng, s, 100 * k, n=int(rng.choice([1, 26, 27, 50, 120])))
            data = enc.report(r)
            roll = rng.random()
            if roll < 0.1:
                continue  # lost
            sent[s].append(r)
            if roll < 0.4:  # parts one by one, shuffled within the report
                frames = frames_of(data)
                head, plan = frames[:2], frames[2:]
                streams[s] += head + [plan[i] for i in rng.permutation(len(plan))]
            else:
                streams[s].append(data)
            if rng.random() < 0.15:  # the whole report once more (a transport's duplicate)
                streams[s].append(data)
                copies[s] += len(frames_of(data)) - 2
    assert sum(copies.values()) > 50
    dec = Decoder(own_sysid=200, pymavlink_decode=pymavlink_decode)
    got: dict[int, list[PeerReport]] = {s: [] for s in streams}
    for datagram in _interleave(rng, streams):
        for r in reports(dec.feed(datagram)):
            got[r.sysid].append(r)
    for s in streams:
        assert len(got[s]) == len(sent[s]) and all(same(a, b) for a, b in zip(got[s], sent[s], strict=True)), s
    assert dec.rejected == {("stale", s): n for s, n in copies.items()}
    assert dec.pending_plans == 0
    assert dec.remembered_reports == 10 * RECENT_REPORTS


def test_memory_stays_bounded() -> None:
    rng = np.random.default_rng(8)
    dec = Decoder()
    enc = Encoder(2)
    x, u = np.array([20.0, 0.1, 0.0, 0.0]), rng.normal(size=(50, 2))
    for k in range(2000):
        dec.feed(enc.report(PeerReport.make(2, 100 * k, x, u)))
    assert dec.remembered_reports == RECENT_REPORTS
    # every sysid a byte can name, each with a run of reports and of contested times
    dec = Decoder()
    for s in range(1, 256):
        a, b = Encoder(s), Encoder(s)
        for k in range(RECENT_REPORTS + 4):
            ra = PeerReport.make(s, 100 * k, x, u)
            rb = PeerReport.make(s, 100 * k, x + 1.0, u + 1.0)
            pa, pb = frames_of(a.report(ra))[2:], frames_of(b.report(rb))[2:]
            if k % 2:
                dec.feed(pa[0] + pb[0] + pa[1])  # contested before either was whole
            else:
                dec.feed(pa[0] + pa[1] + pb[0] + pb[1])
    assert dec.remembered_reports == 255 * RECENT_REPORTS
    assert dec.pending_plans == 0
    senders = {s for _, s in dec.rejected}
    assert senders == set(range(1, 256)) and {r for r, _ in dec.rejected} == {"duplicate_sysid"}


# --------------------------------------------------------------------------- the supervisor


def test_on_ready_reports_a_second_process_on_a_sysid_once() -> None:
    sup = Supervisor(load_scenario(SHORT))
    assert sup.on_ready(2, 4242) is None  # the first claim
    assert sup.on_ready(2, 4242) is None  # a vehicle repeats its ready every 0.5 s until the first tick
    assert sup.on_ready(3, 4343) is None
    event = sup.on_ready(2, 5151)
    assert event == {"event": "duplicate_sysid", "t_s": 0.0, "sysid": 2, "pids": [4242, 5151]}
    assert sup.on_ready(2, 5151) is None and sup.on_ready(2, 4242) is None  # only the first time
    assert sup.on_ready(2, 6161) is None  # a third claimant: counted, no new event
    assert sup.summary()["duplicate_sysids"] == {"2": [4242, 5151, 6161]}


def test_on_ready_ignores_what_it_cannot_use_and_stays_bounded() -> None:
    sup = Supervisor(load_scenario(SHORT))
    for sysid, pid in ((9, 1), (2, 0), (2, -5), (2, True), (2, "77"), (2, 1.5), (2, None), ("2", 5)):
        assert sup.on_ready(sysid, pid) is None  # type: ignore[arg-type]
    assert sup.summary()["duplicate_sysids"] == {}
    assert sup.on_ready(2, 10) is None and sup.on_ready(2, 11) is not None
    for pid in range(12, 1000):  # an unsigned sim plane: a flood of made-up pids
        assert sup.on_ready(2, pid) is None
    assert len(sup.summary()["duplicate_sysids"]["2"]) == MAX_PIDS


def test_a_new_pid_for_a_lost_vehicle_is_a_restart() -> None:
    sup = Supervisor(load_scenario(SHORT), lost_after_s=3.0)
    for s in (1, 2, 3):
        assert sup.on_ready(s, 100 + s) is None
    events = sup.advance(3100, 0.0)  # no HEARTBEAT from anyone: all lost after 3 s of sim time
    assert {e["sysid"] for e in events if e["event"] == "vehicle_lost"} == {1, 2, 3}
    assert sup.on_ready(2, 202) is None  # vehicle 2 restarted: a new process, the old one is gone
    assert sup.summary()["duplicate_sysids"] == {}


def test_duplicate_sysid_refusals_reach_the_snapshot_and_the_summary() -> None:
    """The ground's telemetry decoder counts them; on_rejected carries them, as every other reason."""
    rng = np.random.default_rng(9)
    sup = Supervisor(load_scenario(SHORT))
    dec = Decoder(None, own_sysid=255)
    dec.feed(Encoder(3).report(report(rng, 3, 100)))
    dec.feed(Encoder(3).report(report(rng, 3, 100)))
    sup.on_rejected(dec.rejected)
    row = next(v for v in sup.snapshot(100, 1.0, 0.0)["vehicles"] if v["sysid"] == 3)
    assert row["rejected"] == {"duplicate_sysid": 2}
    assert sup.summary()["rejected_by_sender"] == {"3": {"duplicate_sysid": 2}}
