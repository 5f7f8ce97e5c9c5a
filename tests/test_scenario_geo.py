"""`[geo] origin` and lat/lon positions in scenario files.

The projection is checked against Karney's geodesics (geographiclib), an implementation
independent of runtime.geo: a point's distance and bearing in the tangent plane are
its geodesic distance and initial azimuth, to the plane's own small departure.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
import tomli_w
from geographiclib.geodesic import Geodesic

from conftest import PROJECT_ROOT
from runtime.geo import WGS84_A_M, WGS84_F, GeoOrigin
from usv_swarm.inprocess import run_inprocess
from usv_swarm.scenario import ScenarioError, load_scenario, scenario_to_dict

WGS84 = Geodesic.WGS84
#: Origins at several latitudes, one beside the antimeridian so that points cross it.
ORIGINS = [(0.0, 0.0), (45.0, -4.5), (60.0, 25.0), (-33.0, 179.99)]
AZIMUTHS_DEG = [0.0, 30.0, 77.0, 90.0, 135.0, 180.0, -150.0, -90.0, -12.5]
DISTANCES_M = [1.0, 100.0, 2500.0, 10e3]


def _points(lat0, lon0):
    """(azimuth [deg], distance [m], lat, lon) of points at known geodesic azimuth and distance."""
    for azimuth in AZIMUTHS_DEG:
        for distance in DISTANCES_M:
            line = WGS84.Direct(lat0, lon0, azimuth, distance)
            yield azimuth, distance, line["lat2"], line["lon2"]


@pytest.mark.parametrize("lat0, lon0", ORIGINS)
def test_distance_and_bearing_in_the_plane_are_the_geodesic_ones(lat0, lon0):
    origin = GeoOrigin(lat0, lon0)
    for _, _, lat, lon in _points(lat0, lon0):
        north, east = origin.north_east(lat, lon)
        inverse = WGS84.Inverse(lat0, lon0, lat, lon)
        # The plane's distance falls short of the arc by about s^3 / (6 R^2): 4 mm at 10 km.
        assert math.hypot(north, east) == pytest.approx(inverse["s12"], abs=0.01)
        bearing_error = math.remainder(math.atan2(east, north) - math.radians(inverse["azi1"]), 2 * math.pi)
        assert abs(bearing_error) < 1e-4


@pytest.mark.parametrize("lat0, lon0", ORIGINS)
def test_geodetic_to_north_east_and_back(lat0, lon0):
    origin = GeoOrigin(lat0, lon0)
    points = list(_points(lat0, lon0))
    lat, lon = np.array([p[2] for p in points]), np.array([p[3] for p in points])
    north_east = origin.north_east(lat, lon)
    lat_back, lon_back = origin.geodetic_from_north_east(north_east[:, 0], north_east[:, 1])
    np.testing.assert_allclose(lat_back, lat, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.remainder(lon_back - lon + 180.0, 360.0) - 180.0, 0.0, rtol=0, atol=1e-9)


def test_one_arc_minute_on_the_equator_by_hand():
    # The meridian's radius of curvature at the equator is a (1 - e^2) = 6 335 439.33 m, so one
    # arc-minute of latitude is 6 335 439.33 x pi / 10800 = 1842.905 m; along the equator the
    # radius is a, and one arc-minute of longitude is 6 378 137 x pi / 10800 = 1855.325 m.
    assert WGS84_A_M * (1 - WGS84_F * (2 - WGS84_F)) == pytest.approx(6335439.33, abs=0.01)
    origin = GeoOrigin(0.0, 0.0)
    north, east = origin.north_east(1 / 60, 0.0)
    assert north == pytest.approx(1842.905, abs=1e-3) and abs(east) < 1e-9
    north, east = origin.north_east(0.0, 1 / 60)
    assert east == pytest.approx(1855.325, abs=1e-3) and abs(north) < 1e-9


ORIGIN = (43.0, 5.0)

SCENE = """
[run]
step_s = 0.05
duration_s = 1.0

[geo]
origin = [43.0, 5.0]

[operator]
sigma_m2 = 80.0
target_lat_lon = [[0.0, TARGET0], [1.0, TARGET1]]

[[usv]]
id = 1
lat_lon = [START1]

[[usv]]
id = 2
x = 0.0
y = -20.0

[[obstacle]]
id = 1
lat_lon = [ROCK]

[[obstacle]]
id = 2
track_lat_lon = [[0.0, SHIP0], [1.0, SHIP1]]
"""

#: Where each point of SCENE is, as (geodesic azimuth [deg], distance [m]) from the origin.
PLACES = {"TARGET0": (0.0, 0.0), "TARGET1": (45.0, 20.0), "START1": (90.0, 20.0), "ROCK": (200.0, 300.0),
          "SHIP0": (10.0, 2000.0), "SHIP1": (12.0, 2050.0)}


def _lat_lon(azimuth_deg, distance_m):
    line = WGS84.Direct(*ORIGIN, azimuth_deg, distance_m)
    return line["lat2"], line["lon2"]


def _expected_xy(name):
    azimuth_deg, distance_m = PLACES[name]
    return distance_m * math.cos(math.radians(azimuth_deg)), distance_m * math.sin(math.radians(azimuth_deg))


def scene(edits=None):
    """SCENE with `edits` (old -> new, on the template) made, then every place as its lat, lon."""
    text = SCENE
    for old, new in (edits or {}).items():
        assert old in text, old
        text = text.replace(old, new)
    for name, place in PLACES.items():
        text = text.replace(name, "{!r}, {!r}".format(*_lat_lon(*place)))
    return text


def write(tmp_path, text, name="geo.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_lat_lon_positions_load_in_metres_of_the_origin_frame(tmp_path):
    s = load_scenario(write(tmp_path, scene()))
    assert s.geo == GeoOrigin(*ORIGIN)
    target, rock, ship = s.operator.target, s.obstacles[0].track, s.obstacles[1].track
    got = {"TARGET0": (target.x_m[0], target.y_m[0]), "TARGET1": (target.x_m[1], target.y_m[1]),
           "START1": s.usvs[0].initial_state[:2], "ROCK": (rock.x_m[0], rock.y_m[0]),
           "SHIP0": (ship.x_m[0], ship.y_m[0]), "SHIP1": (ship.x_m[1], ship.y_m[1])}
    for name, xy in got.items():
        np.testing.assert_allclose(xy, _expected_xy(name), rtol=0, atol=0.01, err_msg=name)
    assert s.usvs[1].initial_state[:2] == (0.0, -20.0)  # metres beside lat/lon stay as they are
    assert target.t_s == (0.0, 1.0) and ship.t_s == (0.0, 1.0)
    assert ship.velocity(0.5) == pytest.approx(np.subtract(_expected_xy("SHIP1"), _expected_xy("SHIP0")), abs=0.02)


def test_a_scenario_without_geo_has_no_origin_and_writes_none(tmp_path):
    text = scene(NO_GEO)
    text = text.split("[operator]")[0] + ('[operator]\nsigma_m2 = 80.0\ntarget = [[0.0, 0.0, 0.0]]\n'
                                          '[[usv]]\nid = 1\nx = 0.0\ny = 20.0\n[[usv]]\nid = 2\nx = 0.0\ny = -20.0\n')
    s = load_scenario(write(tmp_path, text))
    assert s.geo is None and "geo" not in scenario_to_dict(s)


def test_the_results_scenario_toml_reloads_as_the_same_scenario(tmp_path):
    s = load_scenario(write(tmp_path, scene()))
    metrics = run_inprocess(s, tmp_path / "out", progress=False)
    assert metrics["complete"]
    saved = (tmp_path / "out" / "scenario.toml").read_text()
    assert "[geo]" in saved and "lat_lon" not in saved  # the origin, and positions in metres
    again = load_scenario(tmp_path / "out" / "scenario.toml")
    assert dataclasses.replace(again, source=s.source) == s
    # And once more through scenario_to_dict, as every node digests it.
    third = load_scenario(write(tmp_path, tomli_w.dumps(scenario_to_dict(again)), "third.toml"))
    assert scenario_to_dict(third) == scenario_to_dict(s)


NO_GEO = {"[geo]\norigin = [43.0, 5.0]\n": ""}


@pytest.mark.parametrize("edit, fragments", [
    (NO_GEO, ["operator.target_lat_lon = [[0.0, 43.0, 5.0]", "usv[0].lat_lon = [42.99999", "obstacle[0].lat_lon = [42.99",
              "obstacle[1].track_lat_lon = [[0.0, 43.01", "add [geo] origin = [lat_deg, lon_deg]"]),
    ({"x = 0.0\ny = -20.0": "x = 0.0\ny = -20.0\nlat_lon = [43.0, 5.001]"},
     ["usv[1] = {'x': 0.0, 'y': -20.0, 'lat_lon': [43.0, 5.001]}", "x and y [m] or lat_lon", "not both"]),
    ({"target_lat_lon": "target = [[0.0, 0.0, 0.0]]\ntarget_lat_lon"},
     ["operator = {'target': [[0.0, 0.0, 0.0]], 'target_lat_lon'", "target [m] or target_lat_lon [deg]"]),
    ({"lat_lon = [ROCK]": "x = 0.0\ny = 0.0\nlat_lon = [ROCK]"},
     ["obstacle[0] = {'x': 0.0, 'y': 0.0, 'lat_lon': [42.99", "not both"]),
    ({"track_lat_lon": "lat_lon = [43.0, 5.0]\ntrack_lat_lon"},
     ["obstacle[1] = {'lat_lon': [43.0, 5.0], 'track_lat_lon'", "a static obstacle", "a moving one"]),
    ({"x = 0.0\ny = -20.0\n": ""}, ["usv[1]: no start position", "x and y [m] or lat_lon"]),
    ({"target_lat_lon": "target_lat"}, ["operator.target: missing", "target_lat_lon = [[t_s, lat_deg, lon_deg]"]),
    ({"lat_lon = [START1]": "lat_lon = [43.0, 5.0, 0.0]"},
     ["usv[0].lat_lon = [43.0, 5.0, 0.0]: expected [lat_deg, lon_deg], two numbers"]),
    ({"[1.0, SHIP1]": "[1.0, 91.0, 5.0]"}, ["obstacle[1].track_lat_lon[1] = [1.0, 91.0, 5.0]: latitude 91.0"]),
])
def test_bad_lat_lon_forms_are_named(tmp_path, edit, fragments):
    path = write(tmp_path, scene(edit))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    text = str(info.value)
    assert str(path) in text
    for fragment in fragments:
        assert fragment in text


@pytest.mark.parametrize("origin, fragment", [
    ("[43.0]", "geo.origin = [43.0]: expected [lat_deg, lon_deg], two numbers"),
    ('"43N 5E"', "geo.origin = '43N 5E': expected [lat_deg, lon_deg]"),
    ("[true, 5.0]", "geo.origin = [True, 5.0]: expected [lat_deg, lon_deg]"),
    ("[nan, 5.0]", "geo.origin = [nan, 5.0]: must be finite"),
    ("[91.0, 5.0]", "geo.origin = [91.0, 5.0]: latitude 91.0 deg is outside [-90, 90]"),
    ("[43.0, 185.0]", "geo.origin = [43.0, 185.0]: longitude 185.0 deg is outside [-180, 180]"),
    ("[-89.5, 5.0]", "geo.origin = [-89.5, 5.0]: latitudes beyond +-89 deg are not supported"),
])
def test_a_bad_origin_is_named_once(tmp_path, origin, fragment):
    path = write(tmp_path, scene({"origin = [43.0, 5.0]": f"origin = {origin}"}))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(path) in str(info.value)
    # Once: not again at every lat/lon point, which cannot be placed without it.
    assert len(info.value.problems) == 1 and fragment in info.value.problems[0], info.value.problems


@pytest.mark.parametrize("edit, problem", [
    ({"origin = [43.0, 5.0]": ""}, "geo.origin: missing (required)"),
    ({"origin = [43.0, 5.0]": "origin = [43.0, 5.0]\ndatum = 'WGS-84'"},
     "geo.datum = 'WGS-84': unknown key (allowed here: origin)"),
])
def test_the_geo_table_has_one_key_origin(tmp_path, edit, problem):
    path = write(tmp_path, scene(edit))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert info.value.problems == [problem] and str(path) in str(info.value)


ANTIMERIDIAN = """
[run]
step_s = 0.05
duration_s = 1.0

[geo]
origin = [-89.0, 180.0]

[operator]
sigma_m2 = 80.0
target_lat_lon = [[0.0, -89.0, -179.9]]

[[usv]]
id = 1
x = 0.0
y = 20.0

[[usv]]
id = 2
x = 0.0
y = -20.0
"""


def test_an_origin_at_89_degrees_on_the_antimeridian_is_accepted(tmp_path):
    s = load_scenario(write(tmp_path, ANTIMERIDIAN))
    # 0.1 deg of longitude eastwards across the antimeridian, 1.9 km at 89 deg south.
    inverse = WGS84.Inverse(-89.0, 180.0, -89.0, -179.9)
    x, y = s.operator.target.x_m[0], s.operator.target.y_m[0]
    assert math.hypot(x, y) == pytest.approx(inverse["s12"], abs=0.01)
    assert math.atan2(y, x) == pytest.approx(math.radians(inverse["azi1"]), abs=1e-4)


@pytest.mark.parametrize("edit, fragment", [
    ({"lat_lon = [START1]": "lat_lon = [43.46, 5.0]"},
     "usv[0].lat_lon = [43.46, 5.0]: 51.1 km from the [geo] origin [43.0, 5.0]; lat/lon points must be within 50 km"),
    ({"[1.0, SHIP1]": "[1.0, 43.0, 5.7]"}, "obstacle[1].track_lat_lon[1] = [1.0, 43.0, 5.7]: 57.1 km from"),
    ({"lat_lon = [ROCK]": "lat_lon = [-43.0, -175.0]"}, "obstacle[0].lat_lon = [-43.0, -175.0]: 12736.5 km from"),
])
def test_points_far_from_the_origin_are_refused(tmp_path, edit, fragment):
    path = write(tmp_path, scene(edit))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(path) in str(info.value) and fragment in str(info.value)


def test_far_is_the_straight_line_from_the_origin_not_the_plane():
    # The distances refused above, by geographiclib: 51.1 km and 57.1 km.
    assert WGS84.Inverse(*ORIGIN, 43.46, 5.0)["s12"] == pytest.approx(51.1e3, abs=50)
    assert WGS84.Inverse(*ORIGIN, 43.0, 5.7)["s12"] == pytest.approx(57.1e3, abs=50)
    # The antipode is twice its distance from the earth's centre away in a straight line, but it
    # lies almost straight down: its (north, east) in the plane are within 50 km.
    antipode = GeoOrigin(*ORIGIN).ned_from_geodetic(-43.0, -175.0)
    a, b, lat = WGS84_A_M, WGS84_A_M * (1 - WGS84_F), math.radians(ORIGIN[0])
    centre_distance_m = math.sqrt(((a * a * math.cos(lat)) ** 2 + (b * b * math.sin(lat)) ** 2)
                                  / ((a * math.cos(lat)) ** 2 + (b * math.sin(lat)) ** 2))
    assert float(np.linalg.norm(antipode)) == pytest.approx(2 * centre_distance_m, abs=1e-3)
    assert float(np.hypot(*antipode[:2])) < 50e3


METRES_WITH_MAVLINK = """
[run]
step_s = 0.05
duration_s = 1.0

[operator]
sigma_m2 = 80.0
target = [[0.0, 0.0, 0.0]]

[[usv]]
id = 1
x = 0.0
y = 20.0

[[usv]]
id = 2
x = 0.0
y = -20.0
plant = "mavlink"

[bridge]
profile = "ardupilot-guided"

[[bridge.links]]
usv = 2
url = "udpout:127.0.0.1:14550"
target_system = 2
"""


def test_a_mavlink_plant_needs_the_geo_origin(tmp_path):
    path = write(tmp_path, METRES_WITH_MAVLINK)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(path) in str(info.value)
    assert info.value.problems == ["usv[1].plant = 'mavlink': mavlink plants report GPS positions: the scenario "
                                   "needs [geo] origin = [lat_deg, lon_deg] to put them in its frame"]
    with_geo = METRES_WITH_MAVLINK.replace("[operator]", "[geo]\norigin = [43.0, 5.0]\n\n[operator]")
    assert load_scenario(write(tmp_path, with_geo)).mavlink_usv_ids == (2,)


def test_cli_refuses_lat_lon_without_geo_before_running(tmp_path):
    path = write(tmp_path, scene(NO_GEO))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "usv_swarm", "run", str(path), "--mode", "inprocess",
                           "--out", str(out)], capture_output=True, text=True, cwd=PROJECT_ROOT, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"{path}: 4 problem(s)" in proc.stderr and "usv[0].lat_lon" in proc.stderr
    assert not out.exists()
