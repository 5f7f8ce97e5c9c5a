"""How a node's part of a run ends early: each reason a user can act on, as an exception."""

from __future__ import annotations

import re

#: How `vanished_reason` names the node; `vanished_node` reads it back out of a relayed reason.
_VANISHED = re.compile(r"^\w+ node '([^']+)' vanished")


class RunEnded(Exception):
    """The run cannot go on; `reason` says why in words a user can act on."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


class StartTimeout(RunEnded):
    """The nodes a run needs did not all appear in time."""


class StartRefused(RunEnded):
    """The run's set-up is inconsistent (other scenario, mode or a USV hosted twice)."""


class PeerLost(RunEnded):
    """A member's liveliness token vanished before it finished."""


def vanished_reason(role: str, name: str, token: str) -> str:
    """The reason of a `PeerLost` for the member `name` whose liveliness token `token` went."""
    return f"{role} node '{name}' vanished (its liveliness token {token} is gone)"


def vanished_node(reason: str) -> str | None:
    """The node a `vanished_reason` names (also as another node's abort relays it), else None."""
    match = _VANISHED.match(reason)
    return match.group(1) if match else None


class InputTimeout(RunEnded):
    """A connected member stopped sending what this node needs."""


class RunAborted(RunEnded):
    """Another member ended the run and said why: `source` is that node, `cause` its own reason."""

    def __init__(self, reason: str, source: str | None = None, cause: str | None = None):
        super().__init__(reason)
        self.source, self.cause = source, cause


class Terminated(RunEnded):
    """This node was asked to stop (SIGTERM or Ctrl-C)."""


class SafeStopAsked(RunEnded):
    """A person asked the operator for a safe stop (`usv-swarm console`): the run ends as on any abort."""
