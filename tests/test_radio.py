"""The radio model and the in-memory bus: kill, restore, loss, latency, per directed link."""

import pytest

from sitl_formation.transport.memory import MemoryBus
from sitl_formation.transport.radio import RadioModel

TICK = 100


def _fly(bus, ticks, senders=(1, 2, 3), faults=None):
    got = {s: [] for s in bus.radio.sysids}
    for k in range(ticks):
        t = k * TICK
        for at, args in faults or []:
            if at == t:
                bus.radio.apply(*args)
        for dst, items in bus.deliver(t).items():
            got[dst].extend((t, it) for it in items)
        for s in senders:
            bus.broadcast(s, (s, t), t)
    return got


def test_frames_arrive_next_tick():
    bus = MemoryBus(RadioModel([1, 2, 3], seed=1), TICK)
    got = _fly(bus, 5)
    assert [(t, it) for t, it in got[2] if it[0] == 1] == [
        (100, (1, 0)),
        (200, (1, 100)),
        (300, (1, 200)),
        (400, (1, 300)),
    ]
    assert all(it[0] != 2 for _, it in got[2])  # nobody hears itself
    assert bus.counts.as_dict() == {"sent": 30, "delivered": 24, "dropped": 0}


def test_kill_drops_in_flight_and_later_frames_then_restore():
    bus = MemoryBus(RadioModel([1, 2], seed=1), TICK)
    got = _fly(bus, 10, senders=(1,), faults=[(300, ("kill", None, None)), (600, ("restore", None, None))])
    times = [t for t, _ in got[2]]
    assert times == [100, 200, 700, 800, 900]  # the frame sent at 200 was in flight at the kill
    assert bus.counts.dropped == 4


def test_kill_one_directed_link_only():
    bus = MemoryBus(RadioModel([1, 2, 3], seed=1), TICK)
    got = _fly(bus, 4, faults=[(0, ("kill", 1, 2))])
    assert not [it for _, it in got[2] if it[0] == 1]
    assert [it for _, it in got[3] if it[0] == 1]
    assert [it for _, it in got[1] if it[0] == 2]


def test_latency_rounds_up_to_ticks():
    bus = MemoryBus(RadioModel([1, 2], seed=1, latency_s=0.25), TICK)
    got = _fly(bus, 6, senders=(1,))
    assert got[2][0] == (300, (1, 0))


def test_loss_is_seeded_per_link_and_near_its_probability():
    def received(seed, extra_sender):
        bus = MemoryBus(RadioModel([1, 2, 3], seed=seed, loss=0.3), TICK)
        got = _fly(bus, 2001, senders=(1, 3) if extra_sender else (1,))
        return [it for _, it in got[2] if it[0] == 1]

    a = received(5, False)
    assert a == received(5, True)  # traffic on other links changes nothing on 1 -> 2
    assert a != received(6, False)
    assert len(a) / 2000 == pytest.approx(0.7, abs=0.03)


def test_bad_fault_values_are_refused():
    r = RadioModel([1, 2], seed=0)
    with pytest.raises(ValueError, match="loss"):
        r.apply("degrade", None, None, loss=1.5)
    with pytest.raises(ValueError, match="unknown link action"):
        r.apply("explode", None, None)


def test_the_radio_and_the_link_command_take_the_scenarios_latency_bound() -> None:
    from sitl_formation.launch.link import link_command
    from sitl_formation.limits import MAX_LATENCY_S

    radio = RadioModel([1, 2], seed=1)
    radio.degrade(1, 2, 0.0, MAX_LATENCY_S)
    assert radio.state(1, 2).latency_s == MAX_LATENCY_S
    with pytest.raises(ValueError, match="latency_s must be in"):
        radio.degrade(1, 2, 0.0, MAX_LATENCY_S + 1.0)
    assert link_command("degrade", 1, 2, 0.0, MAX_LATENCY_S, False).latency_s == MAX_LATENCY_S
    with pytest.raises(ValueError, match="--latency: must be in"):
        link_command("degrade", 1, 2, 0.0, MAX_LATENCY_S + 1.0, False)


def test_the_radio_queue_delivers_in_delivery_then_send_order_and_drops_on_a_link_now_down() -> None:
    from sitl_formation.transport.radio import RadioQueue

    radio = RadioModel([1, 2, 3], seed=1)
    radio.degrade(3, 1, 0.0, 0.25)  # three ticks late
    q: RadioQueue[str] = RadioQueue(radio, TICK)
    assert q.send(3, 1, "slow", 0) and q.send(2, 1, "a", 0) and q.send(2, 1, "b", 0) and q.send(1, 2, "c", 0)
    assert len(q) == 4
    assert q.deliver(50) == ([], 0)
    assert q.deliver(100) == ([(1, "a"), (1, "b"), (2, "c")], 0)
    radio.kill(3, 1)
    assert q.deliver(300) == ([], 1) and len(q) == 0
    assert not q.send(3, 1, "never", 300)
