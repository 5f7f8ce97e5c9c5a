"""The roles of a distributed run, one OS process each: plant, controller, operator and recorder.

Each role's `main` takes a Zenoh config and the node's arguments and runs its part of the run on
the runtime's machinery (`runtime.node`: the inbox, the start handshake, clocks, the recorder
feed); the command line that starts them is `usv_swarm.cli.nodes`. The MAVLink bridge's node
(`bridge.node`) takes part as a plant.
"""

from __future__ import annotations

import hashlib
import json

from usv_swarm.scenario import Scenario, scenario_to_dict


def scenario_digest(scenario: Scenario) -> str:
    """A short hash of the resolved scenario; FMU paths are left out as they differ between hosts."""
    doc = scenario_to_dict(scenario)
    hulls = [doc["hull"], *doc.get("hulls", {}).values()]
    for hull in hulls:
        hull.pop("fmu", None)
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]
