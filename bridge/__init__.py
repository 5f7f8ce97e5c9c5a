"""The MAVLink bridge: the swarm's tau as setpoints an autopilot accepts, telemetry back, tlog export.

See docs/mavlink.md. It imports only the layers below it (`plants`, `runtime`); its command
line (``usv-swarm node bridge``, ``usv-swarm export-mavlink``) is `usv_swarm.cli.bridge`.
"""

from bridge.config import BridgeConfig, BridgeConfigError, LinkConfig, parse_bridge_config
from bridge.export import EXPORT_EPOCH_US, ExportError, export_tlogs
from bridge.hub import HeartbeatPump
from bridge.connection import LinkError, LinkOpenError
from bridge.link import CommandRefused, CommandTimeout, HeartbeatTimeout, MavlinkLink, NotConfirmed
from bridge.params import PAPER_HULL_13M, AutopilotParams, HullParams, RcChannel, RoverMode, VesselState
from bridge.profiles import PROFILES, Profile, UnknownProfileError, get_profile
from bridge.signing import SignatureGuard, SigningKeyError, load_signing_key
from bridge.stream import Bridge, BridgeStartError, start_links
from bridge.vehicle_params import ParameterMismatch, ParameterTimeout, VehicleParamsError

__all__ = [
    "BridgeConfig", "BridgeConfigError", "LinkConfig", "parse_bridge_config",
    "EXPORT_EPOCH_US", "ExportError", "export_tlogs",
    "CommandRefused", "CommandTimeout", "HeartbeatPump", "HeartbeatTimeout", "LinkError", "LinkOpenError",
    "MavlinkLink", "NotConfirmed",
    "PAPER_HULL_13M", "AutopilotParams", "HullParams", "RcChannel", "RoverMode", "VesselState",
    "PROFILES", "Profile", "UnknownProfileError", "get_profile",
    "SignatureGuard", "SigningKeyError", "load_signing_key",
    "Bridge", "BridgeStartError", "start_links",
    "ParameterMismatch", "ParameterTimeout", "VehicleParamsError",
]
