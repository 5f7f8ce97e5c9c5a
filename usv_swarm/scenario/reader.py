"""Reading a scenario file's values: each check records its problem with the key path and goes on."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from runtime.geo import GeoOrigin
from usv_swarm.scenario.model import Track

#: How far from the `[geo] origin` a lat/lon point may be [m] (straight line). The tangent plane is
#: a local frame: at 50 km a point's distance in the plane is 0.5 m short of its geodesic distance,
#: and north at the point has turned from the frame's north by the meridians' convergence.
GEO_MAX_DISTANCE_M = 50e3
#: Origins nearer a pole are refused: the 50 km around them must keep well clear of the pole, where
#: north, and so a heading, is undefined (the pole is 111 km from 89 deg).
GEO_MAX_ORIGIN_LAT_DEG = 89.0
_ADD_GEO = "a lat/lon position needs the scenario's frame: add [geo] origin = [lat_deg, lon_deg]"


def _numbers(value: Any, count: int) -> bool:
    return (isinstance(value, list) and len(value) == count
            and all(not isinstance(c, bool) and isinstance(c, (int, float)) for c in value))


class Reader:
    """Walks the raw TOML, collecting problems with their key paths instead of stopping.

    After `read_geo`, lat/lon values are converted to metres in the frame of its origin.
    """

    def __init__(self, source: str):
        self.source = source
        self.problems: list[str] = []
        self.geo: GeoOrigin | None = None
        # With a [geo] table that has problems of its own, lat/lon values stay unconverted
        # without a second problem each telling to add the table.
        self._geo_given = False

    def problem(self, path: str, value: Any, why: str):
        self.problems.append(f"{path} = {value!r}: {why}")

    def table(self, raw: Any, path: str, allowed: set[str], required: set[str] = frozenset()) -> dict:
        if not isinstance(raw, dict):
            self.problem(path, raw, "expected a table")
            return {}
        for key in sorted(set(raw) - allowed):
            self.problem(f"{path}.{key}" if path else key, raw[key],
                         f"unknown key (allowed here: {', '.join(sorted(allowed))})")
        for key in sorted(required - set(raw)):
            self.problems.append(f"{path + '.' if path else ''}{key}: missing (required)")
        return raw

    def number(self, raw: dict, key: str, path: str, default: float | None = None, *,
               positive: bool = False, non_negative: bool = False) -> float:
        full = f"{path}.{key}" if path else key
        if key not in raw:
            if default is None:
                self.problems.append(f"{full}: missing (required)")
                return math.nan
            return default
        value = raw[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.problem(full, value, "expected a number")
            return math.nan
        value = float(value)
        if not math.isfinite(value):
            self.problem(full, value, "must be finite")
        elif positive and value <= 0:
            self.problem(full, value, "must be > 0")
        elif non_negative and value < 0:
            self.problem(full, value, "must be >= 0")
        return value

    def integer(self, raw: dict, key: str, path: str, default: int | None = None) -> int:
        full = f"{path}.{key}" if path else key
        if key not in raw:
            if default is None:
                self.problems.append(f"{full}: missing (required)")
                return -1
            return default
        value = raw[key]
        if isinstance(value, bool) or not isinstance(value, int):
            self.problem(full, value, "expected an integer")
            return -1
        return value

    def string(self, raw: dict, key: str, path: str, default: str | None = None) -> str:
        full = f"{path}.{key}" if path else key
        if key not in raw:
            if default is None:
                self.problems.append(f"{full}: missing (required)")
            return default or ""
        value = raw[key]
        if not isinstance(value, str) or not value:
            self.problem(full, value, "expected a non-empty string")
            return ""
        return value

    def read_geo(self, raw: Any) -> GeoOrigin | None:
        """The `[geo]` table: its origin, WGS-84, becomes the frame of every lat/lon value read after it."""
        self._geo_given = True
        raw = self.table(raw, "geo", {"origin"}, required={"origin"})
        if "origin" not in raw:
            return None
        value = raw["origin"]
        if not _numbers(value, 2):
            self.problem("geo.origin", value, "expected [lat_deg, lon_deg], two numbers")
            return None
        if self._geodetic_problem("geo.origin", value, *value):
            return None
        if abs(value[0]) > GEO_MAX_ORIGIN_LAT_DEG:
            self.problem("geo.origin", value, f"latitudes beyond +-{GEO_MAX_ORIGIN_LAT_DEG:g} deg are not supported: "
                                              "the area around the origin must keep clear of the pole, where north "
                                              "is undefined")
            return None
        self.geo = GeoOrigin(float(value[0]), float(value[1]))
        return self.geo

    def _geodetic_problem(self, path: str, value: Any, lat: float, lon: float) -> bool:
        if not (math.isfinite(lat) and math.isfinite(lon)):
            self.problem(path, value, "must be finite")
        elif not -90.0 <= lat <= 90.0:
            self.problem(path, value, f"latitude {lat} deg is outside [-90, 90]")
        elif not -180.0 <= lon <= 180.0:
            self.problem(path, value, f"longitude {lon} deg is outside [-180, 180]")
        else:
            return False
        return True

    def _has_frame(self, path: str, value: Any) -> bool:
        if self.geo is None and not self._geo_given:
            self.problem(path, value, _ADD_GEO)
        return self.geo is not None

    def _north_east(self, path: str, value: Any, lat: float, lon: float) -> tuple[float, float] | None:
        if self._geodetic_problem(path, value, lat, lon):
            return None
        ned = self.geo.ned_from_geodetic(lat, lon)
        distance_m = float(np.linalg.norm(ned))
        if distance_m > GEO_MAX_DISTANCE_M:
            self.problem(path, value, f"{distance_m / 1e3:.1f} km from the [geo] origin "
                                      f"[{self.geo.lat_deg}, {self.geo.lon_deg}]; lat/lon points must be within "
                                      f"{GEO_MAX_DISTANCE_M / 1e3:g} km of it (its tangent plane is a local frame)")
            return None
        return float(ned[0]), float(ned[1])

    def lat_lon(self, value: Any, path: str) -> tuple[float, float] | None:
        """A `[lat_deg, lon_deg]` point as the scenario's (x, y) [m]; None when it cannot be placed (its problem,
        or the [geo] table's, recorded)."""
        if not self._has_frame(path, value):
            return None
        if not _numbers(value, 2):
            self.problem(path, value, "expected [lat_deg, lon_deg], two numbers")
            return None
        return self._north_east(path, value, *value)

    def position(self, raw: dict, path: str) -> tuple[float, float] | None:
        """(x, y) [m] of a table that gives either x and y [m] or lat_lon [deg]; None when it gives neither."""
        metres, geodetic = "x" in raw or "y" in raw, "lat_lon" in raw
        if metres and geodetic:
            self.problem(path, {k: raw[k] for k in ("x", "y", "lat_lon") if k in raw},
                         "give the position once: x and y [m] or lat_lon = [lat_deg, lon_deg], not both")
            return math.nan, math.nan
        if geodetic:
            return self.lat_lon(raw["lat_lon"], f"{path}.lat_lon") or (math.nan, math.nan)
        if metres:
            return self.number(raw, "x", path), self.number(raw, "y", path)
        return None

    def track(self, raw: Any, path: str, *, geodetic: bool = False) -> Track | None:
        """Timed waypoints [[t_s, x_m, y_m], ...], or with `geodetic` [[t_s, lat_deg, lon_deg], ...]."""
        columns = "[t_s, lat_deg, lon_deg]" if geodetic else "[t_s, x_m, y_m]"
        if not isinstance(raw, list) or not raw:
            self.problem(path, raw, f"expected a non-empty array of {columns} points")
            return None
        if geodetic and not self._has_frame(path, raw):
            return None
        times, xs, ys = [], [], []
        for i, point in enumerate(raw):
            where = f"{path}[{i}]"
            if not _numbers(point, 3):
                self.problem(where, point, f"expected {columns}, three numbers")
                return None
            if not all(math.isfinite(c) for c in point):
                self.problem(where, point, "must be finite")
                return None
            if times and point[0] <= times[-1]:
                self.problem(f"{where}[0]", point[0],
                             f"waypoint times must increase (previous waypoint at t = {times[-1]} s)")
                return None
            xy = self._north_east(where, point, *point[1:]) if geodetic else (float(point[1]), float(point[2]))
            if xy is None:
                return None
            times.append(float(point[0]))
            xs.append(xy[0])
            ys.append(xy[1])
        return Track(tuple(times), tuple(xs), tuple(ys))

    def track_in(self, raw: dict, key: str, path: str) -> Track | None:
        """The track a table gives under `key` [m] or `<key>_lat_lon` [deg], exactly one; None without either."""
        geodetic_key = f"{key}_lat_lon"
        given = [k for k in (key, geodetic_key) if k in raw]
        if len(given) == 2:
            self.problem(path, {k: raw[k] for k in given}, f"give the track once: {key} [m] or {geodetic_key} [deg], "
                                                           "not both")
        if len(given) != 1:
            return None
        return self.track(raw[given[0]], f"{path}.{given[0]}", geodetic=given[0] == geodetic_key)
