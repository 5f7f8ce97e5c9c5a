"""The recorder's step assembly: the pieces of each step, from every sender, into whole steps in order.

Step k is whole once the STATE k of every plant node, the TAU k and the operator's COMMAND
and OBSTACLES are in. Lockstep waits for every piece; realtime writes a step whose pieces are
not all in `grace` steps after a later step's states are complete with what there is (TAU:
the latest one before it, the one the plants held) or skips it if states are missing.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from runtime.checks import float_view
from runtime.clocks import Clock
from runtime.node import OPERATOR_LEAD, PROGRESS_EVERY
from runtime.wire import MsgType, TauFlag


@dataclass
class ReadySteps:
    """Consecutive written steps that share one obstacle set, as arrays with a leading step axis."""

    #: Step numbers k (B,): in lockstep consecutive, in realtime without the skipped ones.
    steps: np.ndarray
    #: States of every USV, in the scenario's order (B, n, 6).
    states: np.ndarray
    #: TAU, COMMAND and OBSTACLES records (B, n), (B,), (B, m): a step's own or the one held before it.
    tau: np.ndarray
    command: np.ndarray
    obstacles: np.ndarray
    #: When each step's states were all in (time.monotonic), or None for a step written without them.
    arrival: list
    #: The senders' own stamps (wall_ns) of each step: the last plant's STATE, and the step's own TAU
    #: (None where it was held): when the step happened, whenever the recorder got to it.
    state_sent_ns: list
    tau_sent_ns: list


class StepAssembler:
    """Collects the pieces of each step and hands out complete steps in order, a block at a time."""

    #: Lockstep: how far past the next step to write a message may be: the operator's lead on
    #: the recorder's ``progress``, which lags the writes by up to one progress interval.
    LOCKSTEP_AHEAD = OPERATOR_LEAD + PROGRESS_EVERY

    def __init__(self, usv_ids, plants: dict[str, list[int]], n_steps: int, strict: bool, grace: int,
                 clock: Clock | None = None):
        self.usv_ids = tuple(usv_ids)
        self._usv_ids_wire = np.array(usv_ids, dtype=np.uint32)
        #: Realtime: the run's clock, which bounds the steps a message may be for.
        self.clock = clock
        row_of = {int(u): i for i, u in enumerate(usv_ids)}
        self.rows = {p: np.array([row_of[u] for u in ids]) for p, ids in plants.items()}
        self.ids = {p: np.array(ids, dtype=np.uint32) for p, ids in plants.items()}
        self.n_steps = n_steps
        self.strict = strict
        self.grace = grace
        self.next_step = 0
        #: Records by step: STATE also by plant node.
        self.states: dict[int, dict[str, np.ndarray]] = {}
        self.state_arrival: dict[int, float] = {}
        self.state_sent_ns: dict[int, int] = {}
        self.tau_sent_ns: dict[int, int] = {}
        self.tau: dict[int, np.ndarray] = {}
        self.command: dict[int, np.ndarray] = {}
        self.obstacles: dict[int, np.ndarray] = {}
        self.newest_complete = -1
        self.held_tau: np.ndarray | None = None
        self.held = {"command": None, "obstacles": None}
        self.steps_with_held_tau = 0
        self.steps_skipped = 0

    def add(self, kind: str, source: str, steps: np.ndarray, records: np.ndarray,
            wall_ns: np.ndarray | None = None) -> list[tuple[int, str]]:
        """Store messages of one key, steps (N,), records (N, n) and the senders' stamps (N,); return
        (index, why) of those refused.

        A message for a step after `latest_step()` (the furthest any producer can be ahead) is
        refused, so the messages held stay bounded whatever their headers say.
        """
        latest_step = self.latest_step()
        refused: dict[int, str] = {}
        for i in np.flatnonzero(steps < self.next_step):
            refused[int(i)] = f"{kind} for step {steps[i]}, already recorded"
        for i in np.flatnonzero(steps > latest_step):
            refused.setdefault(int(i), f"{kind} for step {steps[i]}, beyond step {latest_step} "
                                       "(no producer can be there yet)")
        for unfit, why in self._checks(kind, source, records):
            for i in np.flatnonzero(unfit):
                refused.setdefault(int(i), why)
        now = time.monotonic()
        sent = [None] * len(steps) if wall_ns is None else wall_ns.tolist()
        for i, k in enumerate(steps.tolist()):
            if i in refused:
                continue
            if kind == "tau" and sent[i] is not None:
                self.tau_sent_ns[k] = sent[i]
            if kind != "state":
                getattr(self, kind)[k] = records[i]
                continue
            if sent[i] is not None:
                self.state_sent_ns[k] = max(sent[i], self.state_sent_ns.get(k, sent[i]))
            got = self.states.setdefault(k, {})
            got[source] = records[i]
            if len(got) == len(self.ids):
                self.state_arrival[k] = now
                self.newest_complete = max(self.newest_complete, k)
        return sorted(refused.items())

    def _checks(self, kind: str, source: str, records: np.ndarray):
        """(unfit, why) of messages of `kind` from `source`: bool (N,) of those to refuse, and why."""
        none = np.zeros(len(records), dtype=bool)
        if kind == "state":
            expected = self.ids.get(source)
            fits = (none if expected is None or records.shape[1] != len(expected)
                    else (records["usv"] == expected).all(axis=1))
            yield ~fits, "STATE from a node or with USVs not in the run's plan"
        elif kind == "tau":
            yield ((records["flags"][:, 0] & TauFlag.SAFE_STOP) != 0 if records.shape[1] else none,
                   "a safe-stop TAU is not a control result")
            fits = (none if records.shape[1] != len(self._usv_ids_wire)
                    else (records["usv"] == self._usv_ids_wire).all(axis=1))
            yield ~fits, "TAU whose USVs are not the scenario's"

    def latest_step(self) -> int:
        """The last step a message may be for now (lockstep: by the window; realtime: by the clock)."""
        return self.clock.latest_acceptable_step() if self.clock else self.next_step + self.LOCKSTEP_AHEAD

    def ready(self) -> list[ReadySteps]:
        """The steps writable now, in order: blocks of steps that share one obstacle set."""
        written = []
        while self.next_step <= self.n_steps:
            k = self.next_step
            have_states = len(self.states.get(k, {})) == len(self.ids)
            complete = have_states and k in self.tau and k in self.command and k in self.obstacles
            expired = not self.strict and self.newest_complete >= k + self.grace
            if not complete and not expired:
                break
            for kind in ("command", "obstacles"):
                records = getattr(self, kind).pop(k, None)
                if records is not None:
                    self.held[kind] = records
            tau = self.tau.pop(k, None)
            states = self.states.pop(k, None)
            arrival = self.state_arrival.pop(k, None)
            state_sent, tau_sent = self.state_sent_ns.pop(k, None), self.tau_sent_ns.pop(k, None)
            self.next_step += 1
            if tau is not None:
                self.held_tau = tau
            if not have_states or self.held_tau is None or any(r is None for r in self.held.values()):
                self.steps_skipped += 1
                continue
            self.steps_with_held_tau += tau is None
            written.append((k, states, self.held_tau, self.held["command"], self.held["obstacles"], arrival,
                            state_sent if have_states else None, tau_sent))
        obstacle_sets = [w[4]["obstacle"].tobytes() for w in written]
        starts = [i for i in range(len(written)) if i == 0 or obstacle_sets[i] != obstacle_sets[i - 1]]
        return [self._block(written[a:b]) for a, b in zip(starts, starts[1:] + [len(written)])]

    def _block(self, steps: list[tuple]) -> ReadySteps:
        states = np.empty((len(steps), len(self.usv_ids), 6))
        for plant, rows in self.rows.items():
            states[:, rows] = float_view(MsgType.STATE, _stack([s[1][plant] for s in steps]))
        return ReadySteps(steps=np.array([s[0] for s in steps]), states=states,
                          tau=_stack([s[2] for s in steps]), command=_stack([s[3] for s in steps])[:, 0],
                          obstacles=_stack([s[4] for s in steps]), arrival=[s[5] for s in steps],
                          state_sent_ns=[s[6] for s in steps], tau_sent_ns=[s[7] for s in steps])

    def missing(self) -> list[str]:
        k = self.next_step
        got = self.states.get(k, {})
        out = [f"STATE from plant '{p}'" for p in self.ids if p not in got]
        out += [f"{kind} from the {who}" for kind, who, have in
                (("TAU", "controller", self.tau), ("COMMAND", "operator", self.command),
                 ("OBSTACLES", "operator", self.obstacles)) if k not in have]
        return out


def _stack(rows: list[np.ndarray]) -> np.ndarray:
    """Records (n,) of one dtype as one (B, n) array, by their bytes (np.stack goes field by field)."""
    return np.frombuffer(b"".join([r.tobytes() for r in rows]), dtype=rows[0].dtype).reshape(len(rows), len(rows[0]))
