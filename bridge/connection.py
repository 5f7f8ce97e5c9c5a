"""Opening a MAVLink 2 connection from a URL; the errors a link raises, and MAVLink commands and results by name."""

from __future__ import annotations

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.config import LinkConfig

_RESULT_NAMES = {entry: value.name.removeprefix("MAV_RESULT_")
                 for entry, value in mavlink2.enums["MAV_RESULT"].items()}


class LinkError(RuntimeError):
    """A link failed; the message names its URL."""


class LinkOpenError(LinkError):
    """The connection URL could not be opened."""


def command_name(command: int) -> str:
    entry = mavlink2.enums["MAV_CMD"].get(command)
    return entry.name if entry else f"command {command}"


def result_name(result: int) -> str:
    return _RESULT_NAMES.get(result, f"result {result}")


class HeartbeatTimeout(LinkError, TimeoutError):
    """No HEARTBEAT from the vehicle in time."""


class CommandTimeout(LinkError, TimeoutError):
    """No COMMAND_ACK after every attempt."""


class CommandRefused(LinkError):
    """The vehicle answered a command with a result other than ACCEPTED."""

    def __init__(self, message: str, *, command: int, result: int):
        super().__init__(message)
        self.command = command
        self.result = result
        self.result_name = result_name(result)


class NotConfirmed(LinkError, TimeoutError):
    """The vehicle accepted a command, but its HEARTBEAT does not show the result."""


class SigningRequired(LinkError):
    """The vehicle signs its frames and ignores the bridge's unsigned ones: the bridge has no key."""


def connect(device: str, *, source_system: int, source_component: int, baud: int = 115200):
    """A pymavlink connection to `device` (mavutil syntax) that speaks MAVLink 2 with the ardupilotmega dialect."""
    conn = mavutil.mavlink_connection(device, baud=baud, source_system=source_system,
                                      source_component=source_component, retries=1)
    # mavutil starts in whichever protocol its process-wide dialect says and switches on
    # the first frame it sees, replacing its MAVLink object (and any signing set on it);
    # a MAVLink 2 object from the start, with the switch disabled, avoids both.
    conn.mav = mavlink2.MAVLink(conn, srcSystem=source_system, srcComponent=source_component)
    conn.mav.robust_parsing = True
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    conn.first_byte = False
    return conn


def open_connection(link: LinkConfig):
    """`connect` to `link.url`; `LinkOpenError` naming the URL when it cannot be opened."""
    url = link.connection
    try:
        return connect(url.mavutil_device, baud=url.baud, source_system=link.own_system,
                       source_component=link.own_component)
    except ModuleNotFoundError as exc:
        raise LinkOpenError(f"cannot open {link.url}: {exc.name} is not installed "
                            f"(serial links need pyserial)") from None
    except (OSError, ValueError) as exc:
        raise LinkOpenError(f"cannot open {link.url}: {exc}") from None
