"""A local run's private rendezvous: its folder, its secret, its node endpoints, and the registry teleop reads.

`usv-swarm run` makes one `LocalRun` per run, in a folder only this user can open
(``$XDG_RUNTIME_DIR/usv-swarm/<run id>``, else ``/tmp/usv-swarm-<uid>/<run id>``):

- ``auth``: Zenoh's user/password dictionary holding one fresh 256-bit secret (mode 0600).
  Every node of the run authenticates with it; a process without it cannot open a Zenoh
  session with any node, so it can neither subscribe nor publish.
- one Unix socket per node, its only Zenoh listener: no TCP port, so two runs never race for
  one and nothing is reachable from the network.
- ``run.json``: swarm, run id, scenario, results folder, the launcher's pid and the operator's
  endpoint, for `usv-swarm teleop` to find the run.

The nodes learn the folder from the environment variable `RUN_DIR_ENV`, never from their
command line (which every user of the host can read). docs/security.md has the threat model.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path

#: Environment variable naming the run folder of a node started by `usv-swarm run`.
RUN_DIR_ENV = "USV_SWARM_RUN_DIR"
_AUTH_FILE = "auth"
_INFO_FILE = "run.json"
#: Unix socket paths are limited to 108 bytes (sun_path); longer run folders fall back to /tmp.
_SUN_PATH_MAX = 107


class LocalRunError(RuntimeError):
    """The run folder cannot be made or trusted, or the run teleop asks for is not there."""


def registry_dir() -> Path:
    """The folder of this user's runs, made private (0700) if it is new; refused if anyone else can enter it."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(runtime) / "usv-swarm" if runtime and Path(runtime).is_dir() else None
    if base is None or len(str(base)) > _SUN_PATH_MAX - 40:
        base = Path(tempfile.gettempdir()) / f"usv-swarm-{os.getuid()}"
    base.mkdir(mode=0o700, parents=True, exist_ok=True)
    info = base.lstat()
    if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid() or info.st_mode & 0o077:
        raise LocalRunError(f"{base} must be a folder owned by this user with mode 0700 "
                            f"(found mode {stat.filemode(info.st_mode)}, owner uid {info.st_uid}); "
                            "remove it and run again")
    return base


@dataclass(frozen=True)
class RunAuth:
    """What a node needs to join a local run: Zenoh's usrpwd user, password and dictionary file."""

    user: str
    password: str
    dictionary_file: Path

    @classmethod
    def from_run_dir(cls, run_dir: str | Path) -> "RunAuth":
        path = Path(run_dir) / _AUTH_FILE
        try:
            user, password = path.read_text(encoding="utf-8").strip().split(":", 1)
        except (OSError, ValueError) as exc:
            raise LocalRunError(f"cannot read the run's secret {path}: {exc}") from None
        return cls(user, password, path)

    def zenoh_json(self) -> dict:
        return {"user": self.user, "password": self.password, "dictionary_file": str(self.dictionary_file)}


class LocalRun:
    """One run's folder: made with a fresh id and secret, removed by `close`."""

    def __init__(self, swarm: str, scenario: str, out_dir: str | Path, mode: str = ""):
        """`mode`: the run's (lockstep, realtime), recorded in run.json for whoever finds the run."""
        self.run_id = f"r{secrets.token_hex(6)}"
        self.dir = registry_dir() / self.run_id
        self.dir.mkdir(mode=0o700)
        auth = self.dir / _AUTH_FILE
        fd = os.open(auth, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(f"{self.run_id}:{secrets.token_hex(32)}\n")
        self.auth = RunAuth.from_run_dir(self.dir)
        self.swarm = swarm
        self._info = {"run_id": self.run_id, "swarm": swarm, "scenario": str(scenario),
                      "out": str(Path(out_dir).resolve()), "pid": os.getpid(), "mode": mode, "endpoints": {}}

    def socket(self, node: str) -> Path:
        """The Unix socket node `node` listens on."""
        return self.dir / f"{node}.sock"

    def endpoint(self, node: str) -> str:
        """The Zenoh endpoint of `socket`."""
        return f"unixsock-stream/{self.socket(node)}"

    def publish(self, endpoints: dict[str, str]):
        """Write run.json with the nodes' endpoints: from now on teleop can find this run."""
        self._info["endpoints"] = dict(endpoints)
        tmp = self.dir / (_INFO_FILE + ".tmp")
        tmp.write_text(json.dumps(self._info, indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, self.dir / _INFO_FILE)

    def environment(self) -> dict[str, str]:
        return {RUN_DIR_ENV: str(self.dir)}

    def close(self):
        shutil.rmtree(self.dir, ignore_errors=True)


@dataclass(frozen=True)
class RunInfo:
    """A live local run as teleop sees it."""

    run_id: str
    swarm: str
    scenario: str
    out: str
    pid: int
    endpoints: dict
    dir: Path
    #: lockstep or realtime ("" for a run.json that does not say).
    mode: str = ""

    def describe(self) -> str:
        mode = f"{self.mode}, " if self.mode else ""
        return f"run {self.run_id} of swarm '{self.swarm}' ({mode}{self.scenario} -> {self.out}, pid {self.pid})"


def live_runs() -> list[RunInfo]:
    """This user's runs on this host whose launcher is still alive, oldest first."""
    runs = []
    for path in sorted(registry_dir().glob(f"*/{_INFO_FILE}"), key=lambda p: p.stat().st_mtime):
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            info = RunInfo(str(doc["run_id"]), str(doc["swarm"]), str(doc["scenario"]), str(doc["out"]),
                           int(doc["pid"]), dict(doc["endpoints"]), path.parent, str(doc.get("mode", "")))
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if _alive(info.pid):
            runs.append(info)
    return runs


def find_run(run_id: str | None = None, swarm: str | None = None) -> RunInfo:
    """The one live run matching `run_id` and `swarm` (either may be None); `LocalRunError` unless exactly one."""
    runs = [r for r in live_runs() if (run_id is None or r.run_id == run_id) and (swarm is None or r.swarm == swarm)]
    wanted = " and ".join(f"{what} {v!r}" for what, v in (("run id", run_id), ("swarm", swarm)) if v) or "any"
    if not runs:
        others = live_runs()
        raise LocalRunError(f"no live run on this host for {wanted} (looked in {registry_dir()})"
                            + (f"; live: {'; '.join(r.describe() for r in others)}" if others else ""))
    if len(runs) > 1:
        raise LocalRunError(f"{len(runs)} live runs match {wanted}: {'; '.join(r.describe() for r in runs)}; "
                            "name one with --run-id")
    return runs[0]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
