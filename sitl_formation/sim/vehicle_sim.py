"""A simulated vehicle's body: its true plant and its sensors, with their seeded random streams.

``simulate`` and the UAV process both use :class:`VehicleSim`, so a vehicle's noise is the same draw wherever it
flies. Random streams are per vehicle and per purpose, ``default_rng([seed, stream, sysid])``. It imports the
plant, the configuration and the brain's input type; never a transport, a process host or analysis.
"""

from __future__ import annotations

import numpy as np

from sitl_formation.brain.vehicle import Readings
from sitl_formation.config.scenario import Scenario, initial_state
from sitl_formation.plant.model import plant_step
from sitl_formation.plant.sensors import OwnSensorNoise, RadarConfig, own_measurement, radar_measurements
from sitl_formation.state import IX, IY, FloatArray

STREAM_PLANT, STREAM_OWN_SENSORS, STREAM_RADAR = 1, 2, 3
"""The random streams of a vehicle, ``default_rng([seed, stream, sysid])`` (the radio model's is 4)."""


class VehicleSim:
    """What a host adds to a brain: the vehicle's true plant and its sensors, with their seeded streams.

    ``simulate`` and the UAV process both use it, so a vehicle's noise is the same draw wherever it flies.
    """

    def __init__(self, scenario: Scenario, sysid: int) -> None:
        n = scenario.noise
        self.sysid = sysid
        self.ts = scenario.ts_s
        streams = (STREAM_PLANT, STREAM_OWN_SENSORS, STREAM_RADAR)
        self.rng = {p: np.random.default_rng([scenario.seed, p, sysid]) for p in streams}
        self.own_noise = OwnSensorNoise(n.gps_std_m, n.speed_std_mps, n.heading_std_rad)
        self.radar_cfg = RadarConfig(n.radar_std_m, n.radar_range_m)
        self.w_std = np.asarray(n.process_std, dtype=float)
        self.x: FloatArray = initial_state(scenario, sysid)

    def readings(self, other_ids: np.ndarray, other_pos: FloatArray) -> Readings:
        """Own sensors on the true state, and the radar on the others' true positions (K,), (K, 2)."""
        z = own_measurement(self.x, self.own_noise, self.rng[STREAM_OWN_SENSORS])
        r_ids, r_z = radar_measurements(
            self.x[IX : IY + 1], other_ids, other_pos, self.radar_cfg, self.rng[STREAM_RADAR]
        )
        return Readings(z, r_ids, r_z)

    def advance(self, command: FloatArray) -> FloatArray:
        """Fly the plant one sample under ``command``; the new true state."""
        self.x = plant_step(self.x, command, self.ts, self.w_std, self.rng[STREAM_PLANT])
        return self.x
