"""The `[bridge]` section of a scenario: profile, one MAVLink link per USV, autopilot and hull.

`parse_bridge_config` checks the whole table and reports every problem at once in one
`BridgeConfigError`, each naming the key path (``bridge.links[2].url``) and the bad
value. The section is documented with an example in docs/mavlink.md.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from bridge.params import PAPER_HULL_13M, AutopilotParams, HullParams, RcChannel
from bridge.profiles import PROFILES
from bridge.toml_table import Table, in_range, positive

_log = logging.getLogger(__name__)

#: ArduPilot drops a GUIDED target or an RC override 3 s after the last one
#: (GUID_TIMEOUT, RC_OVERRIDE_TIME); a slower stream would stop the boat between messages.
AUTOPILOT_TARGET_TIMEOUT_S = 3.0
#: MAV_GCS_SYSID's default: ArduPilot takes RC overrides only from this system id.
GCS_SYSTEM_ID = 255
#: MAV_COMP_ID_MISSIONPLANNER, the component id ground stations use.
GCS_COMPONENT_ID = 190
#: MAV_COMP_ID_AUTOPILOT1.
AUTOPILOT_COMPONENT_ID = 1

URL_FORMS = "udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or serial:DEVICE[,BAUD]"


class BridgeConfigError(ValueError):
    """Every problem of one `[bridge]` section; `problems` holds them one per line."""

    def __init__(self, source: str, problems: list[str]):
        self.source = source
        self.problems = tuple(problems)
        count = f"{len(problems)} problem{'s' if len(problems) > 1 else ''}"
        super().__init__(f"{source}: {count} in the [bridge] section:\n"
                         + "\n".join(f"  - {p}" for p in problems))


@dataclass(frozen=True)
class ConnectionUrl:
    """A parsed connection URL; `mavutil_device` is what pymavlink's mavlink_connection takes."""

    scheme: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 115200

    @property
    def mavutil_device(self) -> str:
        if self.scheme == "serial":
            return self.device
        return f"{self.scheme}:{self.host}:{self.port}"


def parse_connection_url(url: str) -> ConnectionUrl:
    """Parse one of `URL_FORMS`; `ValueError` saying what is wrong otherwise."""
    scheme, sep, rest = url.partition(":")
    if not sep or scheme not in ("udpout", "udpin", "tcp", "serial"):
        raise ValueError(f"unknown connection scheme {scheme + sep!r}; use {URL_FORMS}")
    if scheme == "serial":
        device, _, baud = rest.partition(",")
        if not device:
            raise ValueError("serial URL needs a device, e.g. serial:/dev/ttyUSB0,57600")
        if not baud:
            return ConnectionUrl(scheme, device=device)
        if not baud.isdigit() or int(baud) <= 0:
            raise ValueError(f"serial baud rate {baud!r} is not a positive integer")
        return ConnectionUrl(scheme, device=device, baud=int(baud))
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"{scheme}: URL needs HOST:PORT, e.g. {scheme}:127.0.0.1:14550")
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"port {port!r} is not an integer in 1..65535")
    return ConnectionUrl(scheme, host=host, port=int(port))


@dataclass(frozen=True)
class LinkConfig:
    """One USV's MAVLink link."""

    usv: int
    #: Connection URL, one of `URL_FORMS` ("" for a link that only exists in an offline export).
    url: str
    target_system: int
    target_component: int = AUTOPILOT_COMPONENT_ID
    own_system: int = GCS_SYSTEM_ID
    own_component: int = GCS_COMPONENT_ID
    stream_rate_hz: float = 10.0
    #: Publish this vehicle's LOCAL_POSITION_NED + ATTITUDE as its STATE on Zenoh.
    telemetry: bool = False
    autopilot: AutopilotParams = field(default_factory=AutopilotParams)

    @property
    def connection(self) -> ConnectionUrl:
        return parse_connection_url(self.url)


@dataclass(frozen=True)
class BridgeConfig:
    """The validated `[bridge]` section."""

    profile: str
    links: tuple[LinkConfig, ...]
    hull: HullParams = PAPER_HULL_13M
    #: tau older than this is stale: zero setpoints, then HOLD [s].
    staleness_timeout_s: float = 1.0
    #: How long to wait for each vehicle's first HEARTBEAT [s].
    heartbeat_timeout_s: float = 10.0
    #: How long to wait for a COMMAND_ACK before sending again [s].
    command_ack_timeout_s: float = 1.0
    #: COMMAND_LONG sends (confirmation 0, 1, ...) before giving up.
    command_attempts: int = 5
    #: How long after an ACCEPTED ack the vehicle's HEARTBEAT may take to show the result [s].
    confirm_timeout_s: float = 3.0
    #: Request the profile's mode (GUIDED or MANUAL) at start.
    set_mode: bool = True
    #: Arm each vehicle at start (after the mode change).
    arm: bool = False
    #: Read the parameters the mapping depends on from each vehicle at start (ArduPilot only).
    read_vehicle_params: bool = True
    #: Disarm each vehicle once it is confirmed in HOLD at the end.
    disarm_at_end: bool = True
    #: How far a boat may be from its scenario start when the run begins [m].
    start_tolerance_m: float = 5.0
    #: Take the boats where they are instead of checking their scenario starts.
    start_anywhere: bool = False
    #: 32-byte MAVLink 2 signing key; None: links are not signed.
    signing_key_file: Path | None = None
    #: Where the section came from, for messages.
    source: str = "<bridge config>"

    def with_signing_key(self, path: Path | None) -> BridgeConfig:
        return replace(self, signing_key_file=path)


def _stream_rate(value: float) -> str | None:
    if value * AUTOPILOT_TARGET_TIMEOUT_S <= 1.0:
        return (f"must be > {1 / AUTOPILOT_TARGET_TIMEOUT_S:.3g} Hz: the autopilot drops a target "
                f"{AUTOPILOT_TARGET_TIMEOUT_S:g} s old")
    return None


def _url(value: str) -> str | None:
    try:
        parse_connection_url(value)
    except ValueError as exc:
        return str(exc)
    return None


def _profile(value: str) -> str | None:
    return None if value in PROFILES else f"unknown profile; known profiles: {', '.join(sorted(PROFILES))}"


_SYSTEM_ID = in_range(1, 255, "MAVLink system id ")
_COMPONENT_ID = in_range(0, 255, "MAVLink component id ")
_RC_CHANNEL = in_range(1, 18, "RC_CHANNELS_OVERRIDE channel ")
_PWM = in_range(800, 2200, "PWM ")
_DEADZONE = in_range(0, 200, "RCn_DZ ")

_HULL_KEYS = tuple(f.name for f in fields(HullParams))


_RC_SHARED_KEYS = {"min_us": "rc_pwm_min_us", "trim_us": "rc_pwm_trim_us", "max_us": "rc_pwm_max_us",
                   "deadzone_us": "rc_deadzone_us"}


def _read_rc_channel(table: Table, name: str, base: RcChannel, shared: dict[str, int | None]
                     ) -> tuple[RcChannel, set[str]]:
    """The channel `name` (``rc_steering``): its own table's keys, else the shared ``rc_pwm_*`` keys, else `base`.

    Returns the channel and which of its fields the scenario set.
    """
    values = {key: shared[key] if shared[key] is not None else getattr(base, key) for key in _RC_SHARED_KEYS}
    given = {key for key in _RC_SHARED_KEYS if shared[key] is not None}
    if table.has(name):
        own = Table(table.take(name, "table"), table.key_path(name), table.problems)
        for key in _RC_SHARED_KEYS:
            if own.has(key):
                given.add(key)
            values[key] = own.take(key, "int", values[key], _DEADZONE if key == "deadzone_us" else _PWM)
        own.finish()
    channel = RcChannel(**values)
    if given and channel.problem():
        table.problems.append(f"{table.key_path(name)}: {channel.problem()}")
    return channel, {f"{name}.{key}" for key in given}


def _read_autopilot(table: Table, base: AutopilotParams) -> AutopilotParams:
    """AutopilotParams from `table`, each missing key falling back to `base`'s value.

    `explicit` records every vehicle parameter the table (or `base`) sets: at start
    those must match the vehicle, the others are taken from it.
    """
    given = {name for name in ("wp_speed_m_s", "rc_steering_channel", "rc_throttle_channel") if table.has(name)}
    if table.has("max_yaw_rate_deg_s"):
        given.add("max_yaw_rate_rad_s")
    yaw_rate_deg_s = table.take("max_yaw_rate_deg_s", "number", math.degrees(base.max_yaw_rate_rad_s),
                                positive)
    shared = {key: table.take(shared_key, "int", None, _DEADZONE if key == "deadzone_us" else _PWM)
              for key, shared_key in _RC_SHARED_KEYS.items()}
    rc_steering, steering_given = _read_rc_channel(table, "rc_steering", base.rc_steering, shared)
    rc_throttle, throttle_given = _read_rc_channel(table, "rc_throttle", base.rc_throttle, shared)
    params = replace(
        base,
        wp_speed_m_s=table.take("wp_speed_m_s", "number", base.wp_speed_m_s, positive),
        max_yaw_rate_rad_s=math.radians(yaw_rate_deg_s),
        speed_response_s=table.take("speed_response_s", "number", base.speed_response_s, positive),
        yaw_rate_response_s=table.take("yaw_rate_response_s", "number", base.yaw_rate_response_s,
                                       positive),
        thruster_spacing_m=table.take("thruster_spacing_m", "number", base.thruster_spacing_m, positive),
        thruster_max_force_n=table.take("thruster_max_force_n", "number", base.thruster_max_force_n,
                                        positive),
        rc_steering_channel=table.take("rc_steering_channel", "int", base.rc_steering_channel, _RC_CHANNEL),
        rc_throttle_channel=table.take("rc_throttle_channel", "int", base.rc_throttle_channel, _RC_CHANNEL),
        rc_steering=rc_steering,
        rc_throttle=rc_throttle,
        explicit=base.explicit | given | steering_given | throttle_given,
    )
    table.finish()
    if params.rc_steering_channel == params.rc_throttle_channel:
        table.problems.append(f"{table.path}: rc_steering_channel and rc_throttle_channel are both "
                              f"{params.rc_steering_channel}")
    return params


def _read_hull(table: Table) -> HullParams:
    values = {key: table.take(key, "number", check=positive) for key in _HULL_KEYS}
    table.finish()
    if any(value is None for value in values.values()):
        return PAPER_HULL_13M
    return HullParams(**values)


def parse_bridge_config(table: dict, source: str) -> BridgeConfig:
    """Validate the raw `[bridge]` table read from `source`; raise `BridgeConfigError` listing every problem.

    Relative paths (``signing_key_file``) are taken relative to the directory of `source`.
    """
    problems: list[str] = []
    top = Table(table, "bridge", problems)
    profile_name = top.take("profile", "str", check=_profile)
    defaults = LinkConfig(usv=0, url="", target_system=1)
    stream_rate_hz = top.take("stream_rate_hz", "number", defaults.stream_rate_hz, _stream_rate)
    own_system = top.take("own_system", "int", defaults.own_system, _SYSTEM_ID)
    own_component = top.take("own_component", "int", defaults.own_component, _COMPONENT_ID)
    telemetry = top.take("telemetry", "bool", defaults.telemetry)
    base = BridgeConfig(profile="", links=())
    settings = dict(
        staleness_timeout_s=top.take("staleness_timeout_s", "number", base.staleness_timeout_s, positive),
        heartbeat_timeout_s=top.take("heartbeat_timeout_s", "number", base.heartbeat_timeout_s, positive),
        command_ack_timeout_s=top.take("command_ack_timeout_s", "number", base.command_ack_timeout_s,
                                       positive),
        command_attempts=top.take("command_attempts", "int", base.command_attempts,
                                  lambda n: None if n >= 1 else "must be >= 1"),
        confirm_timeout_s=top.take("confirm_timeout_s", "number", base.confirm_timeout_s, positive),
        set_mode=top.take("set_mode", "bool", base.set_mode),
        arm=top.take("arm", "bool", base.arm),
        read_vehicle_params=top.take("read_vehicle_params", "bool", base.read_vehicle_params),
        disarm_at_end=top.take("disarm_at_end", "bool", base.disarm_at_end),
        start_tolerance_m=top.take("start_tolerance_m", "number", base.start_tolerance_m, positive),
        start_anywhere=top.take("start_anywhere", "bool", base.start_anywhere),
    )
    key_file = top.take("signing_key_file", "str", None,
                        lambda s: None if s else "must name a file")
    signing_key_file = Path(source).parent / key_file if key_file else None

    autopilot = AutopilotParams()
    if top.has("autopilot"):
        autopilot = _read_autopilot(Table(top.take("autopilot", "table"), "bridge.autopilot", problems),
                                    autopilot)
    hull = PAPER_HULL_13M
    if top.has("hull"):
        hull = _read_hull(Table(top.take("hull", "table"), "bridge.hull", problems))
    else:
        # The profiles turn forces into speeds through this model: a real boat that is not the
        # paper's hull gets wrong setpoints, so the fallback is said out loud, never silent.
        _log.warning("%s: no [bridge.hull]; tau is mapped through the paper's 13 m hull "
                     "(m11 = 120e3 kg ... dr = 802e4 kg.m2/s); give the boats' own model there", source)

    links: list[LinkConfig] = []
    raw_links = top.take("links", "array")
    if raw_links is not None and (not isinstance(raw_links, list) or not raw_links):
        top.problem("links", "expected a non-empty array of tables ([[bridge.links]])")
        raw_links = []
    first_path_of: dict[tuple[str, Any], str] = {}
    for index, raw in enumerate(raw_links or []):
        path = f"bridge.links[{index}]"
        entry = Table(raw, path, problems)
        if not entry.ok:
            continue
        link_autopilot = autopilot
        if entry.has("autopilot"):
            link_autopilot = _read_autopilot(Table(entry.take("autopilot", "table"), f"{path}.autopilot",
                                                    problems), autopilot)
        link = LinkConfig(
            usv=entry.take("usv", "int", check=lambda n: None if n >= 0 else "must be >= 0"),
            url=entry.take("url", "str", check=_url),
            target_system=entry.take("target_system", "int", check=_SYSTEM_ID),
            target_component=entry.take("target_component", "int", defaults.target_component, _COMPONENT_ID),
            own_system=entry.take("own_system", "int", own_system, _SYSTEM_ID),
            own_component=entry.take("own_component", "int", own_component, _COMPONENT_ID),
            stream_rate_hz=entry.take("stream_rate_hz", "number", stream_rate_hz, _stream_rate),
            telemetry=entry.take("telemetry", "bool", telemetry),
            autopilot=link_autopilot,
        )
        entry.finish()
        for key in ("usv", "url"):
            value = getattr(link, key)
            if value is None:
                continue
            if (key, value) in first_path_of:
                problems.append(f"{path}.{key} = {value!r}: already used by {first_path_of[key, value]}")
            else:
                first_path_of[key, value] = path
        links.append(link)
    top.finish()

    profile = PROFILES.get(profile_name)
    for required in profile.requires if profile else ():
        missing = [f"links[{i}]" for i, link in enumerate(links) if getattr(link.autopilot, required) is None]
        if missing:
            problems.append(f"bridge.autopilot.{required}: required by profile {profile_name!r} "
                            f"(missing for {', '.join(missing)}); set it in [bridge.autopilot] or per link")
    if problems:
        raise BridgeConfigError(source, problems)
    return BridgeConfig(profile=profile_name, links=tuple(links), hull=hull,
                        signing_key_file=signing_key_file, source=source, **settings)
