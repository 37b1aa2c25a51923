"""Lockstep and real-time clocks, on a fake wall clock."""

import math

from sitl_formation.sim.clock import LockstepClock, RealTimeClock


def test_lockstep_waits_for_every_live_vehicle():
    c = LockstepClock([1, 2, 3])
    assert c.wait_s() == 0.0 and c.issue() == 0
    assert math.isinf(c.wait_s())
    c.finished(1, 0)
    c.finished(2, 0)
    assert c.pending() == {3} and math.isinf(c.wait_s())
    c.finished(3, 0)
    assert c.wait_s() == 0.0 and c.issue() == 1
    c.finished(1, 1)
    c.finished(2, 1)
    c.forget(3)  # lost: the clock stops waiting for it
    assert c.wait_s() == 0.0 and c.issue() == 2
    c.finished(1, 0)  # a stale report changes nothing
    assert c.pending() == {1, 2}


def test_lockstep_with_a_lead_hands_out_ticks_ahead():
    c = LockstepClock([1, 2], lead=3)
    assert [c.issue() for _ in range(3)] == [0, 1, 2]  # ticks 0..2 need nothing finished
    assert c.pending() == {1, 2} and math.isinf(c.wait_s())  # tick 3 waits for tick 0 of both
    c.finished(1, 0)
    assert c.pending() == {2}
    c.finished(2, 1)  # finished tick 1, so tick 0 as well
    assert c.wait_s() == 0.0 and c.issue() == 3
    assert c.pending() == {1}  # tick 4 waits for tick 1


def test_lockstep_lead_must_be_positive():
    import pytest

    with pytest.raises(ValueError, match="lead"):
        LockstepClock([1], lead=0)


class FakeWall:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_real_time_paces_by_the_wall_and_counts_overruns():
    wall = FakeWall()
    c = RealTimeClock([1], 0.1, wall)
    assert c.wait_s() == 0.0 and c.issue() == 0
    assert abs(c.wait_s() - 0.1) < 1e-12
    c.finished(1, 0)
    wall.t += 0.1
    assert c.wait_s() == 0.0 and c.issue() == 1 and c.overruns == 0
    # the vehicle has not finished tick 1 when tick 2 is due: an overrun
    wall.t += 0.1
    assert c.issue() == 2 and c.overruns == 1
    c.finished(1, 2)
    # a tick issued 50 ms late is an overrun too
    wall.t += 0.15
    assert c.issue() == 3 and c.overruns == 2
    assert abs(c.worst_late_s - 0.05) < 1e-9
