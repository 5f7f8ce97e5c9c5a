"""Hardware in the loop: the bridge node as the plant node of the scenario's `mavlink` USVs.

A USV with ``[[usv]] plant = "mavlink"`` is served by the bridge instead of an FMU
plant node. In a realtime distributed run the bridge then takes that node's part in
the start handshake (`runtime.handshake`): it declares a plant token
``keys.alive("plant", name)``, answers the hull queryable ``keys.hull(name)`` with
the `[bridge.hull]` parameters, probes its STATE key and listens to the TAU key.
After ``go`` it publishes, at each tick of the run's clock, one STATE message of
step k on ``keys.state(name)`` with every mavlink USV's latest telemetry (in the
order of the hull reply), while it keeps streaming setpoints to the autopilots at
their own rate. The unchanged controller node closes the loop on the autopilots.

Lockstep cannot wait on a real boat: a mavlink plant needs the realtime mode.
A tick where some vehicle's telemetry is stale publishes nothing: the controller
then sees no new state, stops sending TAU, and the bridge zeroes the setpoints
and asks for HOLD once TAU is stale, as it does for any silent controller.
"""

from __future__ import annotations

import json
import logging
import threading
import time

import numpy as np
import zenoh

from bridge.clock import Clock
from bridge.config import BridgeConfig
from bridge.params import HullParams
from bridge.stream import Bridge, Phase
from plants import HULL_PARAMETER_ROLES
from runtime.clocks import Clock as TickClock
from runtime.node import START_TIMEOUT_S, Node, RunScenario
from runtime.errors import RunEnded, Terminated
from runtime.handshake import await_start
from runtime.wire import STATE_DTYPE, Keys, MsgType, StateFlag, encode

logger = logging.getLogger(__name__)

#: How often the loop wakes at most while it waits, so a stop request is seen promptly [s].
_MAX_WAIT_S = 0.05


class HilConfigError(ValueError):
    """The scenario cannot run with mavlink plants as asked (mode, missing links)."""


class BoatsNotAtStart(HilConfigError):
    """Some boats are farther from their `[[usv]]` start than `[bridge] start_tolerance_m`."""


def start_offsets(bridge: Bridge, scenario: RunScenario, usv_ids, timeout_s: float) -> dict[int, float]:
    """How far [m] each boat of `usv_ids` is from its scenario start, from its first telemetry.

    `HilConfigError` naming the silent boats if some send no telemetry within `timeout_s`.
    """
    starts = {u.id: np.array(u.initial_state[:2]) for u in scenario.usvs}
    offsets: dict[int, float] = {}
    deadline_s = time.monotonic() + timeout_s
    while True:
        for usv in usv_ids:
            telemetry = bridge.streamers[usv].link.telemetry()
            if usv not in offsets and telemetry is not None:
                offsets[usv] = float(np.hypot(telemetry.state.x - starts[usv][0], telemetry.state.y - starts[usv][1]))
        if len(offsets) == len(usv_ids):
            return offsets
        if time.monotonic() > deadline_s:
            silent = [usv for usv in usv_ids if usv not in offsets]
            raise HilConfigError(f"USV {', '.join(map(str, silent))}: no position telemetry (GLOBAL_POSITION_INT "
                                 f"and ATTITUDE) within {timeout_s:g} s of the link's start")
        time.sleep(_MAX_WAIT_S)


def check_start_positions(bridge: Bridge, scenario: RunScenario, usv_ids, timeout_s: float) -> None:
    """Refuse to start (`BoatsNotAtStart`) unless every boat is within `start_tolerance_m` of its start.

    The controller's first command depends on where it believes the boats are; a boat far
    from its start is a wrong origin, a wrong link or a boat somewhere else. With
    `[bridge] start_anywhere` the run takes the boats where they are, and says so.
    """
    config = bridge.config
    offsets = start_offsets(bridge, scenario, usv_ids, timeout_s)
    report = ", ".join(f"USV {usv} {offset:.1f} m" for usv, offset in sorted(offsets.items()))
    if config.start_anywhere:
        logger.info("boats taken where they are ([bridge] start_anywhere); from their starts: %s", report)
        return
    far = {usv: offset for usv, offset in sorted(offsets.items()) if offset > config.start_tolerance_m}
    if far:
        raise BoatsNotAtStart(
            "; ".join(f"USV {usv} is {offset:.1f} m from its [[usv]] start" for usv, offset in far.items())
            + f" (more than [bridge] start_tolerance_m = {config.start_tolerance_m:g} m): bring the boats to "
            "their starts, check [geo] origin and the links, or set [bridge] start_anywhere = true")
    logger.info("every boat within %g m of its start: %s", config.start_tolerance_m, report)


def hil_usv_ids(scenario: RunScenario | None, config: BridgeConfig) -> tuple[int, ...]:
    """The USVs this bridge serves as their plant: the scenario's mavlink USVs; `HilConfigError` if unlinked."""
    if scenario is None:
        return ()
    ids = scenario.mavlink_usv_ids
    linked = {link.usv for link in config.links}
    missing = [u for u in ids if u not in linked]
    if missing:
        raise HilConfigError(f"USV {missing} have plant = \"mavlink\" but no [[bridge.links]] entry")
    return ids


def hull_reply(name: str, usv_ids, hull: HullParams) -> str:
    """The hull queryable's answer: the `[bridge.hull]` model for every mavlink USV, as a plant node gives it."""
    return json.dumps({"node": name, "usv": [int(u) for u in usv_ids],
                       "parameters": {role: [float(getattr(hull, role))] * len(usv_ids)
                                      for role in HULL_PARAMETER_ROLES}})


def state_records(bridge: Bridge, usv_ids, now_s: float) -> np.ndarray | None:
    """One STATE record per USV of `usv_ids` (in that order) from fresh telemetry; None if any is stale."""
    records = np.zeros(len(usv_ids), dtype=STATE_DTYPE)
    for row, usv in enumerate(usv_ids):
        streamer = bridge.streamers[usv]
        telemetry = streamer.link.telemetry()
        if telemetry is None or now_s - telemetry.received_s > bridge.config.staleness_timeout_s:
            return None
        s = telemetry.state
        records[row] = (usv, s.x, s.y, s.psi, s.u, s.v, s.r,
                        0 if streamer.phase is Phase.STREAMING else StateFlag.ZERO_THRUST)
    return records


def run_hil(session: zenoh.Session, keys: Keys, name: str, scenario: RunScenario, bridge: Bridge,
            usv_ids, clock: Clock, stop: threading.Event, *, mode: str = "realtime",
            start_timeout_s: float = START_TIMEOUT_S, input_timeout_s: float = 5.0,
            scenario_digest: str = "") -> dict:
    """Take part in the run as the plant node of `usv_ids`; return the node's stats once the run is done.

    The links are open and started (mode, telemetry requested) before this is called,
    so the token only appears once the vehicles answer. Raises `RunEnded` (after
    announcing ``abort``) if the run ends early; the caller then shuts the links down.
    """
    if mode != "realtime":
        raise HilConfigError(f"mavlink plants need --mode realtime, got {mode!r} "
                             "(lockstep cannot wait on a real boat)")
    check_start_positions(bridge, scenario, usv_ids, bridge.config.heartbeat_timeout_s)
    node = Node(session, keys=keys, role="plant", name=name, mode=mode, scenario=scenario, digest=scenario_digest,
                log=logging.getLogger(f"bridge.hil.{name}"), start_timeout_s=start_timeout_s,
                input_timeout_s=input_timeout_s)
    reply = hull_reply(name, usv_ids, bridge.config.hull)
    hull_key = keys.hull(name)
    node._decl.append(session.declare_queryable(hull_key, lambda q: q.reply(hull_key, reply)))
    tau_input = node.ring(keys.tau, MsgType.TAU)
    state_pub = node.publisher(keys.state(name), MsgType.STATE, len(usv_ids))
    node.declare_alive()
    try:
        await_start(node, lambda plan: {("tau", "tau")})
        stats = _loop(node, bridge, usv_ids, tau_input, state_pub, clock, stop)
    except RunEnded as exc:
        node.log.error("%s", exc.reason)
        if node.plan is not None and not isinstance(exc, Terminated):
            node.event("abort", reason=exc.reason)
        node.close()
        raise
    node.finish_run(stats)
    return stats


def _loop(node: Node, bridge: Bridge, usv_ids, tau_input, state_pub: zenoh.Publisher, clock: Clock,
          stop: threading.Event) -> dict:
    plan = node.plan
    ticks = TickClock(plan.t0_wall_ns, plan.step_s)
    last_tau = None
    published = stale_ticks = 0
    stale = False
    k = 0
    while k <= plan.n_steps:
        if stop.is_set():
            raise Terminated("stopped by a signal")
        now_s = clock.now_s()
        latest = tau_input.pull()
        if latest is not None and latest is not last_tau:
            last_tau = latest
            bridge.receive_tau(latest, now_s)
        next_send_s = bridge.step(now_s)
        deadline = ticks.deadline(k)
        if time.monotonic() >= deadline:
            ticks.lateness.add((time.monotonic() - deadline) * 1e6)
            records = state_records(bridge, usv_ids, clock.now_s())
            if records is None:
                stale_ticks += 1
                if not stale:
                    node.log.warning("tick %d: stale telemetry; no STATE until it is fresh again", k)
                    node.event("stale_telemetry", step=k)
            else:
                if stale:
                    node.log.info("tick %d: telemetry fresh again", k)
                state_pub.put(encode(MsgType.STATE, records, epoch_ns=plan.epoch_ns, step=k,
                                     t_s=k * plan.step_s, wall_ns=time.time_ns()))
                published += 1
            stale = records is None
            node.step = k
            skip = ticks.late_ticks(k)
            ticks.skipped += skip
            k += 1 + skip
            continue
        wait_s = min(deadline - time.monotonic(), next_send_s - clock.now_s(), _MAX_WAIT_S)
        node.next(max(0.0, wait_s))  # control events; a lost member raises here
    return {"tick_lateness": ticks.lateness.as_dict(), "ticks_skipped": ticks.skipped,
            "states_published": published, "stale_telemetry_ticks": stale_ticks}
