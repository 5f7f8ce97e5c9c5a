"""`usv-swarm run --mode lockstep|realtime`: every node as its own OS process on this host, over Zenoh.

By default the run is closed to every other process (`runtime.localrun`): each node
listens only on a Unix socket in the run's private folder, connects to the nodes started
before it (a full mesh without a router or multicast), and authenticates with the run's
secret; every key carries the run's fresh id. `usv-swarm teleop` finds the run in this
user's registry of live runs. With `--zenoh-config` (the multi-host secure configuration,
docs/security.md) the nodes instead use that file alone: no listener of their own.
All nodes share one process group,
which is terminated, then killed, when the run ends, fails or is interrupted;
the nodes also die with this process (PR_SET_PDEATHSIG) if it is killed.
Each node's log goes to ``<out>/logs/<node>.log``. USVs with ``[[usv]] plant = "mavlink"``
are served by a MAVLink bridge node (``python -m usv_swarm.cli.bridge``, realtime only) instead of a
plant node; see docs/mavlink.md.
"""

from __future__ import annotations

import os
import secrets
import selectors
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Sequence

import numpy as np

import controller
from runtime.localrun import RUN_DIR_ENV, LocalRun
from usv_swarm.results import close_abandoned
from usv_swarm.scenario import Scenario, load_scenario

_TERMINATE_WAIT_S = 5.0
_KILL_WAIT_S = 2.0
_PROJECT_ROOT = Path(__file__).resolve().parent.parent


class DistributedRunError(RuntimeError):
    """The run could not start or its nodes failed before recording anything; the message says why."""


@dataclass
class NodeProcess:
    role: str
    name: str
    endpoint: str
    proc: subprocess.Popen
    log_path: Path

    def last_error(self) -> str:
        """The node's last ERROR log line, which states why it stopped."""
        try:
            lines = self.log_path.read_text(encoding="utf-8", errors="replace").splitlines()
        except OSError:
            return ""
        errors = [ln.split(" ERROR: ", 1)[1] for ln in lines if " ERROR: " in ln]
        return errors[-1] if errors else (lines[-1] if lines else "")


class Cluster:
    """Node processes of one run on this host, linked over the run's private sockets, stopped together.

    Call order: `add` each node (each connects to the nodes added before it), then
    `publish` (teleop can find the run from then on), then `supervise` or wait on the
    processes, then `stop` (also on errors). With `zenoh_config` the nodes take their
    endpoints and credentials from that file; with ``local=False`` every `add` names
    its endpoints (nodes in other network namespaces, a router).
    """

    def __init__(self, scenario_path: str | Path, mode: str, log_dir: str | Path, *,
                 swarm: str | None = None, zenoh_config: str | None = None, options: Sequence[str] = (),
                 local: bool | None = None, out_dir: str | Path | None = None):
        self.scenario_path = str(scenario_path)
        self.mode = mode
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.swarm = swarm
        self.zenoh_config = zenoh_config
        self.options = list(options)
        self.nodes: list[NodeProcess] = []
        self._pgid: int | None = None
        self._env = dict(os.environ)
        self._env.pop(RUN_DIR_ENV, None)
        self._env["PYTHONPATH"] = os.pathsep.join(
            [str(_PROJECT_ROOT)] + ([self._env["PYTHONPATH"]] if self._env.get("PYTHONPATH") else []))
        self._env.setdefault("RUST_LOG", "error")
        self.local_run: LocalRun | None = None
        if local if local is not None else zenoh_config is None:
            self.local_run = LocalRun(swarm or load_scenario(self.scenario_path).run.swarm, self.scenario_path,
                                      out_dir or self.log_dir.parent, mode)
            self._env.update(self.local_run.environment())
            self.run_id = self.local_run.run_id
        else:
            self.run_id = f"r{secrets.token_hex(6)}"

    def add(self, role: str, name: str, *role_args: str, stdout: int | IO | None = subprocess.DEVNULL,
            listen: str | None = None, connect: Sequence[str] | None = None,
            prefix: Sequence[str] = (), zenoh_config: str | Path | None = None) -> NodeProcess:
        """Start one node; locally it listens on its own socket and connects to the earlier nodes.

        `listen` and `connect` replace those endpoints; `prefix` goes before the command
        (e.g. ``ip netns exec NS`` to run the node in another network namespace);
        `zenoh_config` replaces the cluster's file for this node (each node of the secure
        set-up has its own certificate, docs/security.md).
        """
        argv = [sys.executable, "-m", "usv_swarm.cli.nodes", "node", role, "--scenario", self.scenario_path,
                "--name", name, "--mode", self.mode, "--exit-with-parent", str(os.getpid()), *self.options,
                *role_args]
        endpoint, links = self._links(name, listen, connect, zenoh_config)
        return self._spawn(role, name, [*prefix, *argv, *links], endpoint, stdout)

    def add_bridge(self, name: str, *role_args: str, stdout: int | IO | None = subprocess.DEVNULL) -> NodeProcess:
        """Start the MAVLink bridge node on the scenario (the plant node of its mavlink USVs), as `add` does."""
        options = [a for flag, value in zip(self.options[::2], self.options[1::2])
                   if flag in ("--start-timeout", "--input-timeout", "--realtime-priority") for a in (flag, value)]
        argv = [sys.executable, "-m", "usv_swarm.cli.bridge", self.scenario_path, "--name", name, "--mode", self.mode,
                "--exit-with-parent", str(os.getpid()), *options, *role_args]
        endpoint, links = self._links(name, None, None)
        return self._spawn("bridge", name, argv + links, endpoint, stdout)

    def add_router(self, name: str, listen: str | None = None, prefix: Sequence[str] = (),
                   zenoh_config: str | Path | None = None) -> NodeProcess:
        """Start `usv-swarm router` listening on `listen` or on its `zenoh_config`'s endpoints."""
        argv = [sys.executable, "-m", "usv_swarm.cli.nodes", "router", *(["--listen", listen] if listen else []),
                *(["--zenoh-config", str(zenoh_config)] if zenoh_config else [])]
        return self._spawn("router", name, [*prefix, *argv], listen or "", subprocess.DEVNULL)

    def _links(self, name: str, listen: str | None, connect: Sequence[str] | None,
               zenoh_config: str | Path | None = None) -> tuple[str, list[str]]:
        """(this node's endpoint, its Zenoh and run-id arguments)."""
        if listen is None and self.local_run is not None:
            listen = self.local_run.endpoint(name)
        if connect is None and self.local_run is not None:
            connect = [n.endpoint for n in self.nodes if n.role != "router"]
        args = ["--run-id", self.run_id]
        args += ["--listen", listen] if listen else []
        args += [a for ep in connect or () for a in ("--connect", ep)]
        if self.swarm:
            args += ["--swarm", self.swarm]
        if zenoh_config or self.zenoh_config:
            args += ["--zenoh-config", str(zenoh_config or self.zenoh_config)]
        return listen or "", args

    def wait_listening(self, timeout_s: float = 30.0) -> bool:
        """Wait until every node of a local run listens on its socket; False on timeout.

        A session that connects before a socket exists retries only after Zenoh's back-off
        (1 s and more), by when a short lockstep run may be over.
        """
        deadline = time.monotonic() + timeout_s
        sockets = [self.local_run.socket(n.name) for n in self.nodes if n.role != "router"] if self.local_run else []
        while not all(path.exists() for path in sockets):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True

    def publish(self):
        """Let `usv-swarm teleop` find this run (a local run only)."""
        if self.local_run is not None:
            self.local_run.publish({n.name: n.endpoint for n in self.nodes})

    def _spawn(self, role: str, name: str, argv: list[str], endpoint: str, stdout) -> NodeProcess:
        log_path = self.log_dir / f"{name}.log"
        with open(log_path, "w", encoding="utf-8") as log:
            proc = subprocess.Popen(argv, stdout=stdout, stderr=log, stdin=subprocess.DEVNULL,
                                    env=self._env, process_group=self._pgid or 0)
        if self._pgid is None:
            self._pgid = proc.pid
        node = NodeProcess(role, name, endpoint, proc, log_path)
        self.nodes.append(node)
        return node

    def node(self, name: str) -> NodeProcess:
        return next(n for n in self.nodes if n.name == name)

    def running(self) -> list[NodeProcess]:
        return [n for n in self.nodes if n.proc.poll() is None]

    def wait(self, timeout_s: float) -> bool:
        """Wait until every node has exited; False if some still run after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        for n in self.nodes:
            try:
                n.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                return False
        return True

    def stop(self, interrupted: bool = False):
        """Terminate the process group, then kill what is left; leaves no process behind, removes the run folder.

        `interrupted` (Ctrl-C in the launcher): the nodes get SIGINT first, so that the results say the
        run was interrupted, not stopped by SIGTERM.
        """
        if self._pgid is None:
            self._close_local_run()
            return
        steps = ((signal.SIGINT, _TERMINATE_WAIT_S),) if interrupted else ()
        for sig, wait_s in (*steps, (signal.SIGTERM, _TERMINATE_WAIT_S), (signal.SIGKILL, _KILL_WAIT_S)):
            if not self.running():
                break
            try:
                os.killpg(self._pgid, sig)
            except ProcessLookupError:
                break
            self.wait(wait_s)
        for n in self.nodes:
            if n.proc.stdout:
                n.proc.stdout.close()
        try:
            os.killpg(self._pgid, signal.SIGKILL)  # stragglers outside the nodes we track
        except ProcessLookupError:
            pass
        self._close_local_run()

    def _close_local_run(self):
        if self.local_run is not None:
            self.local_run.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        self.stop(interrupted=exc_type is not None and issubclass(exc_type, KeyboardInterrupt))


def split_usvs(usv_ids: Sequence[int], plant_nodes: int) -> list[list[int]]:
    """The USVs in `plant_nodes` contiguous groups of nearly equal size."""
    if not 1 <= plant_nodes <= len(usv_ids):
        raise ValueError(f"--plant-nodes must be between 1 and the number of USVs ({len(usv_ids)}), "
                         f"got {plant_nodes}")
    return [[int(u) for u in part] for part in np.array_split(np.array(usv_ids), plant_nodes)]


def start_run(cluster: Cluster, scenario: Scenario, out_dir: Path, plant_nodes: int = 1,
              progress: bool = True, parquet: str = "auto", mcap: str = "auto",
              foxglove_ws: str | None = None) -> NodeProcess:
    """Add the run's nodes to `cluster`; return the recorder (its stdout carries progress lines).

    The FMU USVs are split across `plant_nodes` plant nodes; the mavlink USVs (if any) get
    one bridge node writing its tlogs to ``out_dir/mavlink`` (`DistributedRunError` unless
    the run is realtime: lockstep cannot wait on a real boat).
    """
    if scenario.mavlink_usv_ids and cluster.mode != "realtime":
        raise DistributedRunError(f"USV {', '.join(map(str, scenario.mavlink_usv_ids))} have plant = \"mavlink\": "
                                  f"a real autopilot needs --mode realtime, not {cluster.mode}")
    cluster.add("controller", "controller")
    cluster.add("operator", "operator")
    recorder = cluster.add("recorder", "recorder", "--out", str(out_dir), "--parquet", parquet, "--mcap", mcap,
                           *(["--foxglove-ws", foxglove_ws] if foxglove_ws is not None else []),
                           *(["--progress"] if progress else []), stdout=subprocess.PIPE)
    if scenario.fmu_usv_ids:
        for ids in split_usvs(scenario.fmu_usv_ids, plant_nodes):
            cluster.add("plant", f"plant-{ids[0]}", "--usv", ",".join(map(str, ids)))
    if scenario.mavlink_usv_ids:
        cluster.add_bridge("bridge", "--out", str(out_dir))
    cluster.publish()
    return recorder


def supervise(cluster: Cluster, recorder: NodeProcess, n_steps: int, *, progress: bool = True,
              desc: str = "", grace_s: float = 10.0) -> list[NodeProcess]:
    """Follow the run until every node exited; return the nodes that failed.

    Progress comes from the recorder's ``progress <steps>`` lines. Once the recorder
    or any node has exited, the others get `grace_s` to finish on their own.
    """
    from tqdm import tqdm

    bar = tqdm(total=n_steps + 1, unit="step", disable=not progress, desc=desc, mininterval=0.5)
    sel = selectors.DefaultSelector()
    sel.register(recorder.proc.stdout, selectors.EVENT_READ)
    done = 0
    ending_since = None
    try:
        while cluster.running():
            for key, _ in sel.select(timeout=0.25):
                line = key.fileobj.readline()
                if not line:
                    sel.unregister(key.fileobj)
                    continue
                parts = line.split()
                if len(parts) == 2 and parts[0] == b"progress":
                    bar.update(int(parts[1]) - done)
                    done = int(parts[1])
            if ending_since is None and len(cluster.running()) < len(cluster.nodes):
                ending_since = time.monotonic()
            if ending_since is not None and time.monotonic() - ending_since > grace_s:
                break
    finally:
        bar.close()
        sel.close()
    cluster.stop()
    return [n for n in cluster.nodes if n.proc.returncode != 0]


def run_distributed(scenario: Scenario, out_dir: str | Path, mode: str, args=None) -> dict:
    """Run `scenario` with every node as its own process on this host; return the metrics document.

    `args` is the `run` command's namespace; optional attributes:
    ``zenoh_config``, ``plant_nodes`` (default 1), ``stale_periods``, ``start_timeout``,
    ``input_timeout``, ``realtime_priority``, ``quiet``, ``parquet``, ``mcap`` (default auto), ``foxglove_ws``. A run that fails
    part way returns its metrics marked incomplete; one that records nothing raises `DistributedRunError`.
    """
    out_dir = Path(out_dir)
    quiet = bool(getattr(args, "quiet", False))
    # Compiled here, once, so that no node compiles within its start timeout.
    controller.warm_up()
    options = []
    for attr in ("stale_periods", "start_timeout", "input_timeout", "realtime_priority"):
        if getattr(args, attr, None) is not None:
            options += [f"--{attr.replace('_', '-')}", str(getattr(args, attr))]
    cluster = Cluster(scenario.source, mode, out_dir / "logs", swarm=scenario.run.swarm,
                      zenoh_config=getattr(args, "zenoh_config", None), options=options, out_dir=out_dir)
    with cluster:
        recorder = start_run(cluster, scenario, out_dir, getattr(args, "plant_nodes", None) or 1,
                             progress=not quiet, parquet=getattr(args, "parquet", None) or "auto",
                             mcap=getattr(args, "mcap", None) or "auto", foxglove_ws=getattr(args, "foxglove_ws", None))
        if not quiet:
            print(f"run {cluster.run_id}: nodes {', '.join(n.name for n in cluster.nodes)}; "
                  f"logs in {cluster.log_dir}/", file=sys.stderr)
        failed = supervise(cluster, recorder, scenario.run.n_steps, progress=not quiet,
                           desc=f"{scenario.run.name} ({mode})")
    return collect_results(out_dir, failed)


def collect_results(out_dir: Path, failed: list[NodeProcess], quiet: bool = False) -> dict:
    """The metrics of a finished run, its reason completed from the failed nodes' logs if the recorder died."""
    errors = {n.name: n.last_error() for n in failed}
    # A node that only relays another's reason ("... ended the run: ...") is not the cause.
    causes = [n for n in failed if "ended the run:" not in errors[n.name]] or failed
    reasons = [f"{n.role} '{n.name}' (exit {n.proc.returncode}): {errors[n.name]}" for n in causes]
    for reason in reasons if not quiet else ():
        print(f"usv-swarm: {reason}", file=sys.stderr)
    # A recorder that died without closing the results: cut them back to the last flush and
    # say so in the folder itself.
    metrics = close_abandoned(out_dir, "recorder stopped without closing the results: " + "; ".join(reasons))
    if metrics is None:
        raise DistributedRunError("the run did not start: " + ("; ".join(reasons) or "no node said why"))
    if not metrics.get("steps"):
        raise DistributedRunError("the run recorded no step: " + metrics.get("incomplete_reason", "; ".join(reasons)))
    return metrics
