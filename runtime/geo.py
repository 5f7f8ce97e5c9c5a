"""WGS-84 positions in a scenario's NED frame: the local tangent plane at the scenario's `[geo] origin`.

The frame: north and east axes of the plane tangent to the WGS-84 ellipsoid at the origin,
down along its normal. A point on the sea surface (ellipsoidal height 0) is taken to ECEF
and rotated into that frame, which is exact (no flat-earth or small-angle step); its
(north, east) are the scenario's (x, y). Heights are ignored: boats and marks are on the
water, and taking both the origin and the point at height 0 keeps the geoid (MSL versus
ellipsoid, up to 100 m) out of the horizontal position. Within 10 km of the origin a
point's horizontal distance in the plane differs from its geodesic distance by under 5 mm.

Velocities reported in a vehicle's own local NED (GLOBAL_POSITION_INT) are rotated into
the origin's frame exactly as well: the two frames differ by the angle between the
ellipsoid normals, about 1.6 mrad per 10 km.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: WGS-84 semi-major axis [m] and flattening.
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
_E2 = WGS84_F * (2.0 - WGS84_F)


def ecef_from_geodetic(lat_deg, lon_deg, height_m=0.0) -> np.ndarray:
    """Earth-centred, earth-fixed coordinates [m], shape (..., 3), of WGS-84 geodetic positions."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    sin_lat = np.sin(lat)
    prime_vertical_m = WGS84_A_M / np.sqrt(1.0 - _E2 * sin_lat ** 2)
    return np.stack([(prime_vertical_m + height_m) * np.cos(lat) * np.cos(lon),
                     (prime_vertical_m + height_m) * np.cos(lat) * np.sin(lon),
                     (prime_vertical_m * (1.0 - _E2) + height_m) * sin_lat], axis=-1)


def geodetic_from_ecef(ecef_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lat_deg, lon_deg, height_m) of ECEF positions; Bowring's iteration, converged to < 1e-9 m at sea level."""
    x, y, z = np.moveaxis(np.asarray(ecef_m, dtype=float), -1, 0)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - _E2))
    for _ in range(5):
        sin_lat = np.sin(lat)
        prime_vertical_m = WGS84_A_M / np.sqrt(1.0 - _E2 * sin_lat ** 2)
        lat = np.arctan2(z + _E2 * prime_vertical_m * sin_lat, p)
    sin_lat, cos_lat = np.sin(lat), np.cos(lat)
    prime_vertical_m = WGS84_A_M / np.sqrt(1.0 - _E2 * sin_lat ** 2)
    height_m = p * cos_lat + z * sin_lat - WGS84_A_M ** 2 / prime_vertical_m
    return np.degrees(lat), np.degrees(np.arctan2(y, x)), height_m


def ned_rotation(lat_deg: float, lon_deg: float) -> np.ndarray:
    """The 3x3 rotation taking ECEF vectors into the local NED frame at (lat, lon)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-sl * co, -sl * so, cl],
                     [-so, co, 0.0],
                     [-cl * co, -cl * so, -sl]])


@dataclass(frozen=True)
class GeoOrigin:
    """The WGS-84 point whose tangent plane is the scenario's NED frame (`[geo] origin`)."""

    lat_deg: float
    lon_deg: float

    def __post_init__(self):
        object.__setattr__(self, "_ecef", ecef_from_geodetic(self.lat_deg, self.lon_deg))
        object.__setattr__(self, "_rotation", ned_rotation(self.lat_deg, self.lon_deg))

    def ned_from_geodetic(self, lat_deg, lon_deg) -> np.ndarray:
        """(north, east, down) [m], shape (..., 3), of sea-surface points in this origin's frame."""
        return (ecef_from_geodetic(lat_deg, lon_deg) - self._ecef) @ self._rotation.T

    def north_east(self, lat_deg, lon_deg) -> np.ndarray:
        """(north, east) [m], shape (..., 2): the scenario's (x, y) of sea-surface points."""
        return self.ned_from_geodetic(lat_deg, lon_deg)[..., :2]

    def geodetic_from_north_east(self, north_m, east_m) -> tuple[np.ndarray, np.ndarray]:
        """(lat_deg, lon_deg) of the sea-surface points whose (north, east) in this frame are given.

        The inverse of `north_east`: the point's down coordinate is found by iteration
        (it is the plane's drop below the surface, d^2 / 2R, 8 m at 10 km).
        """
        north_m, east_m = np.broadcast_arrays(np.asarray(north_m, float), np.asarray(east_m, float))
        down_m = np.zeros_like(north_m)
        for _ in range(4):
            ned = np.stack([north_m, east_m, down_m], axis=-1)
            lat, lon, height_m = geodetic_from_ecef(self._ecef + ned @ self._rotation)
            # Up is -down to within the normals' angle: move along it by the height left over.
            down_m = down_m + height_m
        return lat, lon

    def velocity_ned(self, lat_deg: float, lon_deg: float, velocity_local_ned) -> np.ndarray:
        """A velocity given in the local NED at (lat, lon), in this origin's NED frame."""
        return self._rotation @ (ned_rotation(lat_deg, lon_deg).T @ np.asarray(velocity_local_ned, float))

    def velocity_local_ned(self, lat_deg: float, lon_deg: float, velocity_ned) -> np.ndarray:
        """A velocity given in this origin's NED frame, in the local NED at (lat, lon) (inverse of `velocity_ned`)."""
        return ned_rotation(lat_deg, lon_deg) @ (self._rotation.T @ np.asarray(velocity_ned, float))
