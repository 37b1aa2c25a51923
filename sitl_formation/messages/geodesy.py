"""Positions on the map: the local frame (x north, y east, metres from home) to latitude and longitude and back.

A flat earth (the local tangent plane at home) on a sphere, as PX4's map projection: what the GLOBAL_POSITION_INT
frames of the ground's log and of the GCS bridge carry. It imports the standard library only.
"""

from __future__ import annotations

import math

EARTH_RADIUS_M = 6_371_000.0
"""Mean Earth radius of the flat-earth conversion (the sphere PX4's map projection uses)."""


def local_to_global(x_north_m: float, y_east_m: float, home_lat_deg: float, home_lon_deg: float) -> tuple[float, float]:
    """(lat_deg, lon_deg) of the local point (x north, y east) metres from home.

    Flat earth (local tangent plane at home) on a sphere of radius
    :data:`EARTH_RADIUS_M`: ``lat = lat0 + x / R``, ``lon = lon0 + y / (R cos lat0)``
    (radians). Good to well under a metre within a few km of home, which is what a
    ground-station map needs. Longitude is wrapped to [-180, 180).
    """
    _check_home(home_lat_deg, home_lon_deg)
    lat = home_lat_deg + math.degrees(x_north_m / EARTH_RADIUS_M)
    lon = home_lon_deg + math.degrees(y_east_m / (EARTH_RADIUS_M * math.cos(math.radians(home_lat_deg))))
    return lat, (lon + 180.0) % 360.0 - 180.0


def global_to_local(lat_deg: float, lon_deg: float, home_lat_deg: float, home_lon_deg: float) -> tuple[float, float]:
    """(x_north_m, y_east_m) of (lat, lon) from home: the inverse of :func:`local_to_global`."""
    _check_home(home_lat_deg, home_lon_deg)
    dlon = (lon_deg - home_lon_deg + 180.0) % 360.0 - 180.0
    x = math.radians(lat_deg - home_lat_deg) * EARTH_RADIUS_M
    y = math.radians(dlon) * EARTH_RADIUS_M * math.cos(math.radians(home_lat_deg))
    return x, y


def _check_home(home_lat_deg: float, home_lon_deg: float) -> None:
    if not (math.isfinite(home_lat_deg) and abs(home_lat_deg) <= 89.0):
        raise ValueError(
            f"home latitude {home_lat_deg!r} deg: must be finite and within +-89 deg for a flat-earth frame"
        )
    if not (math.isfinite(home_lon_deg) and abs(home_lon_deg) <= 180.0):
        raise ValueError(f"home longitude {home_lon_deg!r} deg: must be finite and within +-180 deg")
