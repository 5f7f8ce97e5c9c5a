"""The [bridge] section: defaults, overrides, and every problem reported at once."""

import math
import tomllib
from pathlib import Path

import pytest

from bridge.config import BridgeConfigError, parse_bridge_config, parse_connection_url
from bridge.params import PAPER_HULL_13M, RcChannel

DOCS_EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "mavlink.md"


def minimal(**overrides):
    table = {"profile": "ardupilot-guided",
             "links": [{"usv": 0, "url": "udpout:127.0.0.1:14550", "target_system": 1}]}
    table.update(overrides)
    return table


def test_defaults():
    config = parse_bridge_config(minimal(), "scenarios/demo.toml")
    (link,) = config.links
    assert (link.own_system, link.own_component, link.target_component) == (255, 190, 1)
    assert link.stream_rate_hz == 10.0 and not link.telemetry
    assert link.autopilot.wp_speed_m_s == 2.0
    assert math.isclose(link.autopilot.max_yaw_rate_rad_s, math.radians(120))
    assert config.hull == PAPER_HULL_13M and config.signing_key_file is None
    assert config.set_mode and not config.arm


def test_bridge_level_values_are_link_defaults_and_links_override_them():
    table = minimal(stream_rate_hz=5, own_system=250, telemetry=True,
                    autopilot={"wp_speed_m_s": 3.0, "max_yaw_rate_deg_s": 30},
                    signing_key_file="keys/swarm.key")
    table["links"].append({"usv": 1, "url": "tcp:10.0.0.2:5760", "target_system": 2, "stream_rate_hz": 20,
                           "own_system": 255, "telemetry": False, "autopilot": {"wp_speed_m_s": 5.0}})
    config = parse_bridge_config(table, "scenarios/demo.toml")
    first, second = config.links
    assert (first.stream_rate_hz, first.own_system, first.telemetry) == (5.0, 250, True)
    assert (second.stream_rate_hz, second.own_system, second.telemetry) == (20.0, 255, False)
    assert (first.autopilot.wp_speed_m_s, second.autopilot.wp_speed_m_s) == (3.0, 5.0)
    assert math.isclose(second.autopilot.max_yaw_rate_rad_s, math.radians(30))  # inherited
    assert config.signing_key_file == Path("scenarios/keys/swarm.key")


@pytest.mark.parametrize("url, expected", [
    ("udpout:192.168.1.10:14550", ("udpout", "192.168.1.10", 14550)),
    ("udpin:0.0.0.0:14551", ("udpin", "0.0.0.0", 14551)),
    ("tcp:localhost:5760", ("tcp", "localhost", 5760)),
])
def test_network_urls(url, expected):
    parsed = parse_connection_url(url)
    assert (parsed.scheme, parsed.host, parsed.port) == expected
    assert parsed.mavutil_device == url


def test_serial_url():
    parsed = parse_connection_url("serial:/dev/ttyUSB0,57600")
    assert (parsed.device, parsed.baud, parsed.mavutil_device) == ("/dev/ttyUSB0", 57600, "/dev/ttyUSB0")
    assert parse_connection_url("serial:/dev/ttyACM0").baud == 115200


@pytest.mark.parametrize("url, reason", [
    ("http://boat:80", "unknown connection scheme 'http:'; use udpout:HOST:PORT"),
    ("udpout:127.0.0.1", "needs HOST:PORT"),
    ("tcp:127.0.0.1:99999", "port '99999' is not an integer in 1..65535"),
    ("serial:", "needs a device"),
    ("serial:/dev/ttyUSB0,fast", "baud rate 'fast'"),
])
def test_bad_url(url, reason):
    with pytest.raises(BridgeConfigError) as info:
        parse_bridge_config(minimal(links=[{"usv": 0, "url": url, "target_system": 1}]), "s.toml")
    assert f"bridge.links[0].url = {url!r}: " in str(info.value)
    assert reason in str(info.value)


def test_unknown_profile_lists_the_known_ones():
    with pytest.raises(BridgeConfigError, match=r"(?s)s\.toml: 1 problem.*bridge\.profile = 'mavros': unknown profile; "
                                                r"known profiles: ardupilot-guided, ardupilot-manual, "
                                                r"differential-thrust"):
        parse_bridge_config(minimal(profile="mavros"), "s.toml")


@pytest.mark.parametrize("key, value", [("target_system", 0), ("target_system", 256), ("own_system", -1)])
def test_system_id_out_of_range(key, value):
    link = {"usv": 0, "url": "udpout:127.0.0.1:14550", "target_system": 1, key: value}
    with pytest.raises(BridgeConfigError, match=rf"bridge\.links\[0\]\.{key} = {value}: "
                                                r"MAVLink system id must be in 1\.\.255"):
        parse_bridge_config(minimal(links=[link]), "s.toml")


def test_every_problem_is_reported_at_once():
    table = {
        "profile": "differential-thrust",
        "stream_rate_hz": 0,
        "staleness_timeout_s": -1.0,
        "arm": "yes",
        "sigining_key_file": "typo.key",
        "hull": {"m11": 1.0},
        "links": [
            {"usv": 0, "url": "udp:127.0.0.1:14550", "target_system": 300},
            {"usv": 0, "url": "tcp:127.0.0.1:5760", "target_system": 2, "stream_rate_hz": 0.2},
            {"url": "tcp:127.0.0.1:5760", "target_system": 3, "autopilot": {"rc_pwm_min_us": 1600}},
        ],
    }
    with pytest.raises(BridgeConfigError) as info:
        parse_bridge_config(table, "scenarios/bad.toml")
    message = str(info.value)
    expected = [
        "scenarios/bad.toml: ",
        "bridge.stream_rate_hz = 0: must be > 0.333 Hz",
        "bridge.staleness_timeout_s = -1.0: must be > 0",
        "bridge.arm = 'yes': expected true or false",
        "bridge.sigining_key_file: unknown key",
        "bridge.hull.m22: required key is missing",
        "bridge.links[0].url = 'udp:127.0.0.1:14550': unknown connection scheme 'udp:'",
        "bridge.links[0].target_system = 300: MAVLink system id must be in 1..255",
        "bridge.links[1].usv = 0: already used by bridge.links[0]",
        "bridge.links[1].stream_rate_hz = 0.2: must be > 0.333 Hz",
        "bridge.links[2].usv: required key is missing",
        "bridge.links[2].url = 'tcp:127.0.0.1:5760': already used by bridge.links[1]",
        "bridge.links[2].autopilot.rc_steering: needs min < trim - deadzone and trim + deadzone < max, got min "
        "1600, trim 1500, max 1900, deadzone 30 us",
        "bridge.links[2].autopilot.rc_throttle: needs min < trim - deadzone",
        "bridge.autopilot.thruster_spacing_m: required by profile 'differential-thrust' "
        "(missing for links[0], links[1], links[2])",
    ]
    for text in expected:
        assert text in message
    # the 14 above, the other 6 missing hull keys and thruster_max_force_n
    assert len(info.value.problems) == 21
    assert message.count("bridge.hull.") == 7


def test_refuses_a_table_that_is_not_a_table():
    with pytest.raises(BridgeConfigError, match=r"bridge\.links\[0\] = 'udpout:x:1': expected a table"):
        parse_bridge_config(minimal(links=["udpout:x:1"]), "s.toml")


def test_the_documented_example_parses():
    text = DOCS_EXAMPLE.read_text()
    block = text.split("```toml\n", 1)[1].split("```", 1)[0]
    config = parse_bridge_config(tomllib.loads(block)["bridge"], str(DOCS_EXAMPLE))
    assert config.profile == "ardupilot-guided" and len(config.links) == 3


def test_missing_hull_model_is_said_out_loud(caplog):
    from bridge.config import parse_bridge_config

    table = {"profile": "ardupilot-guided",
             "links": [{"usv": 1, "url": "udpout:127.0.0.1:14550", "target_system": 1}]}
    with caplog.at_level("WARNING", logger="bridge.config"):
        config = parse_bridge_config(table, "fleet.toml")
    assert "fleet.toml: no [bridge.hull]; tau is mapped through the paper's 13 m hull" in caplog.text
    assert config.hull.m11 == 120e3
    caplog.clear()
    table["hull"] = dict(m11=1.0, m22=1.0, m33=1.0, du=1.0, dv=1.0, dr=1.0, tau_u_max_n=1.0, tau_r_max_n_m=1.0)
    with caplog.at_level("WARNING", logger="bridge.config"):
        parse_bridge_config(table, "fleet.toml")
    assert "no [bridge.hull]" not in caplog.text


def test_start_keys_and_switches():
    config = parse_bridge_config(minimal(), "s.toml")
    assert (config.read_vehicle_params, config.disarm_at_end) == (True, True)
    assert (config.start_tolerance_m, config.start_anywhere) == (5.0, False)
    config = parse_bridge_config(minimal(read_vehicle_params=False, disarm_at_end=False, start_tolerance_m=12,
                                         start_anywhere=True), "s.toml")
    assert (config.read_vehicle_params, config.disarm_at_end) == (False, False)
    assert (config.start_tolerance_m, config.start_anywhere) == (12.0, True)
    with pytest.raises(BridgeConfigError) as info:
        parse_bridge_config(minimal(start_tolerance_m=0, start_anywhere="yes", read_vehicle_params=1), "s.toml")
    assert {"bridge.start_tolerance_m = 0: must be > 0", "bridge.start_anywhere = 'yes': expected true or false",
            "bridge.read_vehicle_params = 1: expected true or false"} == set(info.value.problems)


def test_the_autopilot_keys_given_are_recorded_as_explicit():
    table = minimal(autopilot={"wp_speed_m_s": 3.0, "rc_pwm_min_us": 1000, "rc_deadzone_us": 20,
                               "rc_throttle": {"trim_us": 1520, "deadzone_us": 40}})
    table["links"].append({"usv": 1, "url": "tcp:10.0.0.2:5760", "target_system": 2,
                           "autopilot": {"max_yaw_rate_deg_s": 90, "rc_steering_channel": 2}})
    first, second = (link.autopilot for link in parse_bridge_config(table, "s.toml").links)
    assert first.rc_steering == RcChannel(1000, 1500, 1900, 20)  # the shared keys
    assert first.rc_throttle == RcChannel(1000, 1520, 1900, 40)  # its own table over them
    assert first.explicit == {"wp_speed_m_s", "rc_steering.min_us", "rc_steering.deadzone_us", "rc_throttle.min_us",
                              "rc_throttle.trim_us", "rc_throttle.deadzone_us"}
    # A link's own keys add to the bridge-level ones it inherits.
    assert second.explicit == first.explicit | {"max_yaw_rate_rad_s", "rc_steering_channel"}
    assert (second.rc_steering_channel, second.rc_throttle) == (2, first.rc_throttle)
    assert parse_bridge_config(minimal(), "s.toml").links[0].autopilot.explicit == frozenset()


def test_rc_channel_problems_are_named():
    table = minimal(autopilot={"rc_deadzone_us": 250, "rc_steering": {"trim_us": 1200, "deadzone_us": 100,
                                                                       "dz": 3}})
    with pytest.raises(BridgeConfigError) as info:
        parse_bridge_config(table, "s.toml")
    assert set(info.value.problems) == {
        "bridge.autopilot.rc_deadzone_us = 250: RCn_DZ must be in 0..200",
        "bridge.autopilot.rc_steering.dz: unknown key; known keys: deadzone_us, max_us, min_us, trim_us",
        "bridge.autopilot.rc_steering: needs min < trim - deadzone and trim + deadzone < max, got min 1100, "
        "trim 1200, max 1900, deadzone 100 us",
    }
