"""The start handshake (docs/protocol.md): every node declares its subscribers, then its token.

The controller waits until an operator, a recorder and plant nodes hosting every USV of
the scenario are present, then publishes ``start`` with the run's epoch and its members.
From then until ``go`` every member sends probes (messages of step `PROBE_STEP`, zeros of the real size) on
each of its data keys. A member answers ``ready`` once it sees every member's token and
has heard a probe on each of its inputs from each sender, and the controller publishes
``go`` once every member is ready and its own inputs are heard. A visible token alone is
not enough: Zenoh tells a publisher about a new peer's subscriptions separately from its
tokens, so messages sent right after a token appears can be lost.
"""

from __future__ import annotations

import json
import math
import time

import zenoh

from runtime.node import Node, RunPlan
from runtime.errors import PeerLost, StartRefused, StartTimeout
from runtime.inbox import Item

#: How often the controller repeats ``start`` while it waits for the members' ``ready``.
_START_REPEAT_S = 0.5
#: How often members probe their data keys during the handshake.
_PROBE_PERIOD_S = 0.05
#: How much longer than the controller the other nodes wait for a start, so the
#: controller's own timeout (which names what is missing) reaches them first.
_FOLLOWER_EXTRA_WAIT_S = 3.0


def _plan_from_start(node: Node, doc: dict) -> RunPlan:
    problems = []
    if doc.get("scenario") != node.digest:
        problems.append(f"the controller runs another scenario (digest {doc.get('scenario')}, "
                        f"this node's {node.digest}); give every node the same file")
    if doc.get("mode") != node.mode:
        problems.append(f"the controller runs mode {doc.get('mode')!r}, this node {node.mode!r}")
    members = {str(k): str(v) for k, v in doc.get("members", {}).items()}
    if node.name not in members:
        problems.append(f"this node ('{node.name}') is not a member of the run: "
                        f"{', '.join(sorted(members))}")
    if problems:
        raise StartRefused("; ".join(problems))
    return RunPlan(epoch_ns=int(doc["epoch_ns"]), mode=doc["mode"], n_steps=int(doc["n_steps"]),
                   step_s=float(doc["step_s"]), controller=doc["node"], members=members,
                   plants={str(k): [int(u) for u in v] for k, v in doc["plants"].items()})


def _next_in_handshake(node: Node, timeout_s: float) -> Item | None:
    """`Node.next`, keeping data items for the step loop instead of handing them to the handshake."""
    item = node.next(timeout_s)
    if item is not None and item.msg is not None:
        node.held.append(item)
        return None
    return item


def _missing_members(node: Node) -> list[str]:
    return sorted(f"{role} '{name}'" for name, role in node.plan.members.items()
                  if name != node.name and name not in node.present)


def _unheard(node: Node, expected) -> list[str]:
    """The inputs `expected(plan)` lists ((kind, source) pairs) that no probe arrived on yet."""
    for ring in node.rings:
        ring.pull()
    return sorted(f"{kind} from '{source}'" for kind, source in expected(node.plan) - node.heard)


def await_start(node: Node, expected) -> RunPlan:
    """A member's side of the handshake: wait for ``start``, probe, answer ``ready``, wait for ``go``.

    `expected(plan)` is the set of (kind, source) inputs this node needs, e.g. ("tau", "tau").
    """
    deadline = time.monotonic() + node.start_timeout_s + _FOLLOWER_EXTRA_WAIT_S
    ready_sent = False
    next_probe = 0.0
    while True:
        now = time.monotonic()
        if node.plan is not None:
            if now >= next_probe:
                node.send_probes()
                next_probe = now + _PROBE_PERIOD_S
            if not ready_sent and not _missing_members(node) and not _unheard(node, expected):
                node.event("ready")
                ready_sent = True
        if now >= deadline:
            raise StartTimeout(_follower_timeout_reason(node, expected))
        wait = min(deadline, next_probe) - now if node.plan is not None else deadline - now
        item = _next_in_handshake(node, min(wait, _START_REPEAT_S))
        if item is None or item.kind != "event" or item.role != "controller":
            continue
        doc = item.data
        if doc["event"] == "start" and (node.plan is None or doc["epoch_ns"] != node.plan.epoch_ns):
            node.plan = _plan_from_start(node, doc)
            node.heard.clear()
            ready_sent = False
        elif doc["event"] == "start":
            ready_sent = False
        elif doc["event"] == "go" and node.plan is not None and doc["epoch_ns"] == node.plan.epoch_ns:
            node.plan.t0_wall_ns = int(doc["t0_wall_ns"])
            node.backlog.extend(node.held)
            node.held.clear()
            node.watching = True
            for name in _missing_members(node):
                raise PeerLost(f"member {name} is gone at the start")
            return node.plan


def _follower_timeout_reason(node: Node, expected) -> str:
    waited = node.start_timeout_s + _FOLLOWER_EXTRA_WAIT_S
    controllers = [n for n, r in node.present.items() if r == "controller"]
    if not controllers:
        return (f"timed out after {waited:g} s waiting for the run to start: no controller node "
                f"(no liveliness token on {node.keys.alive('controller', '*')}); start one, or check "
                f"--connect/--listen and the swarm name '{node.keys.swarm}'")
    if node.plan is None:
        return (f"timed out after {waited:g} s waiting for the run to start: controller "
                f"'{controllers[0]}' is present but has not started the run (it waits for the "
                f"other nodes; its log names the missing ones)")
    unseen = _missing_members(node) + _unheard(node, expected)
    return (f"timed out after {waited:g} s waiting for the run to start: no token or data from "
            f"{', '.join(unseen) or 'nobody (no go from the controller)'} (no data path; check the endpoints)")


def coordinate_start(node: Node, expected, before_start=None) -> tuple[RunPlan, dict[str, dict]]:
    """The controller's side of the handshake; returns the plan and each plant's hull reply.

    `expected(plan)` lists the controller's inputs as for `await_start`; `before_start(plan)`
    may declare subscribers that depend on the members (they are probed like the others).
    """
    scenario = node.scenario
    wanted = set(scenario.usv_ids)
    deadline = time.monotonic() + node.start_timeout_s
    hulls: dict[str, dict] = {}
    queried: dict[str, float] = {}
    while True:
        now = time.monotonic()
        for name, role in list(node.present.items()):
            # Asked again until it answers: a new peer's queryable may not be known yet.
            if role == "plant" and name not in hulls and now - queried.get(name, -math.inf) > _START_REPEAT_S:
                _query_hull(node, name)
                queried[name] = now
        for name in set(hulls) - set(node.present):
            del hulls[name]
        plan_or_missing = _membership(node, hulls, wanted)
        if isinstance(plan_or_missing, RunPlan):
            plan = plan_or_missing
            break
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            present = ", ".join(sorted(f"{r} '{n}'" for n, r in node.present.items())) or "none"
            raise StartTimeout(f"timed out after {node.start_timeout_s:g} s waiting for the nodes of "
                               f"swarm '{node.keys.swarm}': missing {'; '.join(plan_or_missing)} "
                               f"(present: {present})")
        item = node.next(min(remaining, _START_REPEAT_S))
        if item is not None and item.kind == "hull":
            hulls[item.source] = item.data

    node.plan = plan
    if before_start is not None:
        before_start(plan)
    start_doc = {k: v for k, v in plan.as_event(node.digest).items() if k != "event"}
    ready: set[str] = set()
    others = {n for n in plan.members if n != node.name}
    deadline = time.monotonic() + node.start_timeout_s
    next_start = next_probe = 0.0
    node.watching = True
    while ready != others or _unheard(node, expected):
        now = time.monotonic()
        if now >= deadline:
            waiting = [f"'ready' from {n}" for n in sorted(others - ready)] + _unheard(node, expected)
            raise StartTimeout(f"timed out after {node.start_timeout_s:g} s waiting for {', '.join(waiting)} "
                               "(no data path between some members; check the endpoints)")
        if now >= next_start:
            node.event("start", **start_doc)
            next_start = now + _START_REPEAT_S
        if now >= next_probe:
            node.send_probes()
            next_probe = now + _PROBE_PERIOD_S
        item = _next_in_handshake(node, min(deadline, next_start, next_probe) - now)
        if item is not None and item.kind == "event" and item.data["event"] == "ready" \
                and plan.members.get(item.source) == item.role:
            ready.add(item.source)
    plan.t0_wall_ns = time.time_ns() + int(0.2e9)
    node.backlog.extend(node.held)
    node.held.clear()
    node.event("go", t0_wall_ns=plan.t0_wall_ns)
    return plan, hulls


def _membership(node: Node, hulls: dict[str, dict], wanted: set[int]) -> RunPlan | list[str]:
    """The run's plan if the present nodes make a complete run, else what is missing."""
    missing = []
    members = {node.name: "controller"}
    for role in ("operator", "recorder"):
        names = sorted(n for n, r in node.present.items() if r == role)
        if len(names) > 1:
            raise StartRefused(f"{len(names)} {role} nodes present ({', '.join(names)}); a run has one")
        if names:
            members[names[0]] = role
        else:
            missing.append(f"{role} node (no liveliness token on {node.keys.alive(role, '*')})")
    hosted: dict[int, str] = {}
    for name, reply in sorted(hulls.items()):
        for uid in reply["usv"]:
            if uid in hosted:
                raise StartRefused(f"USV {uid} is hosted by both plant '{hosted[uid]}' and plant '{name}'")
            if uid not in wanted:
                raise StartRefused(f"plant '{name}' hosts USV {uid}, which the scenario does not have "
                                   f"(its USVs: {sorted(wanted)})")
            hosted[uid] = name
    unhosted = sorted(wanted - set(hosted))
    if unhosted:
        waiting = sorted(n for n, r in node.present.items() if r == "plant" and n not in hulls)
        missing.append(f"USV {', '.join(map(str, unhosted))} (no plant node hosts "
                       f"{'it' if len(unhosted) == 1 else 'them'}"
                       + (f"; no hull reply yet from {', '.join(waiting)}" if waiting else "") + ")")
    if missing:
        return missing
    plants = {name: [int(u) for u in reply["usv"]] for name, reply in sorted(hulls.items())}
    members.update({name: "plant" for name in plants})
    return RunPlan(epoch_ns=time.time_ns(), mode=node.mode, n_steps=node.scenario.run.n_steps,
                   step_s=node.scenario.run.step_s, controller=node.name, members=members, plants=plants)


def _query_hull(node: Node, plant: str):
    put = node.inbox.put

    def on_reply(reply: zenoh.Reply):
        if reply.ok is None:
            return
        try:
            doc = json.loads(reply.ok.payload.to_bytes())
            doc = {"usv": [int(u) for u in doc["usv"]],
                   "parameters": {str(r): [float(v) for v in vals] for r, vals in doc["parameters"].items()}}
        except (ValueError, KeyError, TypeError):
            return
        put(("hull", plant, doc))

    node.session.get(node.keys.hull(plant), on_reply, timeout=_START_REPEAT_S)
