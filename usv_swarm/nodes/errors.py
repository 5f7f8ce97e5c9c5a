"""How a node's part of a run ends early: each reason a user can act on, as an exception."""

from __future__ import annotations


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


class InputTimeout(RunEnded):
    """A connected member stopped sending what this node needs."""


class RunAborted(RunEnded):
    """Another member ended the run and said why."""


class Terminated(RunEnded):
    """This node was asked to stop (SIGTERM or Ctrl-C)."""


class SafeStopAsked(RunEnded):
    """A person asked the operator for a safe stop (`usv-swarm console`): the run ends as on any abort."""
