"""The defaults of the radar target trackers, defined once: the scenario's schema and the trackers read them.

This module imports nothing of ``sitl_formation``, so that the scenario (which must not load numba) can take
its defaults from here.
"""

from __future__ import annotations

from typing import Final

CONSTANT_Q_STD: Final = (3.0, 0.2, 0.5, 0.5)
"""Process-noise std [m/s^2, rad/s, m/s, m/s] of the paper's constant-speed, constant-heading target model."""

TURN_Q_STD: Final = (0.15, 0.01, 0.02, 0.1, 0.1)
"""Process-noise std [m/s^2, rad/s, rad/s^2, m/s, m/s] of the coordinated-turn target model: speed and turn
rate that wander slowly (a change of turn rate of 3 deg/s is followed in a few seconds), a little heading and
position noise for what the model leaves out. Chosen for the paper's 10 m radar at 10 Hz on a leader flying
the paper's path."""

IMM_SWITCH: Final = (0.005, 0.002)
"""Probabilities per radar sample (10 Hz) that a target of the IMM tracker goes from straight flight into a
turn, and out of a turn into straight flight: mean sojourns of 20 s and 50 s. The quicker way into a turn
shortens the lag at a turn's start, where the formation error is largest (``bench/bench_radar.py``: the same
RMS as a symmetric 0.002 and a 99th percentile 0.4 m lower on the paper scenario)."""

RADAR_MODE_R: Final = (0.2, 0.1)
"""Input weights ``R`` (u1, u2) of a wingman's NMPTC while it flies on radar: the forward input weighs twice
the paper's 0.1, so that the noise of a radar track does not become bang-bang u1 (the paper's ``R`` is kept
for the lateral input, which a turn needs at once)."""

OMEGA0_STD_RAD_S: Final = 0.1
"""Std of the turn rate of a new coordinated-turn track, which starts at 0 (two points say nothing of a turn)."""
