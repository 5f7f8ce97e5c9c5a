"""The secure multi-host set-up: mutual TLS to one router, whose access control admits each role only its keys.

Real processes on loopback: `usv-swarm certs` makes the CA, the certificates and the
configs into tmp_path, `usv-swarm router` and the nodes each run with their own config.
Attackers: a session with no certificate, one with only the CA, and sessions holding
valid certificates of roles that may not publish TAU, run control or another plant's
STATE. The run must equal the in-process run byte for byte, with nothing dropped.
"""

import json
import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from test_distributed_lockstep import assert_same_results, wait_for, write_scenario
from usv_swarm.distributed import Cluster, supervise
from usv_swarm.inprocess import run_inprocess
from usv_swarm.scenario import load_scenario
from runtime.wire import STATE_DTYPE, TAU_DTYPE, MsgType, encode, encode_block

PROJECT = Path(__file__).resolve().parent.parent
NODES = ("controller/controller", "operator/operator", "recorder/recorder", "plant/plant-1", "plant/plant-3",
         "teleop/teleop")
ENV = {**os.environ, "PYTHONPATH": str(PROJECT), "RUST_LOG": "error"}


def _cli(*args: str, timeout_s: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "usv_swarm", *args], capture_output=True, text=True,
                          timeout=timeout_s, cwd=PROJECT, env=ENV)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _make_pki(folder: Path, swarm: str) -> tuple[Path, int]:
    port = _free_port()
    done = _cli("certs", str(folder), "--swarm", swarm, "--router", "127.0.0.1", "--port", str(port),
                "--listen-host", "127.0.0.1", *[a for n in NODES for a in ("--node", n)])
    assert done.returncode == 0, done.stderr
    return folder, port


def _router_up(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=1).close()
        return True
    except OSError:
        return False


def _stranger(port: int, tls: dict) -> zenoh.Session:
    """A peer (it opens even without a link, so it can try to listen and publish) dialling the router."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(conf)


def _sockets(kind: str) -> dict[int, list[str]]:
    """pid -> local addresses of its sockets, from `ss` (kind: -ltn, -lun, -lxn listening; -tn established)."""
    out = subprocess.run(["ss", "-Hp", kind], capture_output=True, text=True, check=True).stdout
    found: dict[int, list[str]] = {}
    for line in out.splitlines():
        cols = line.split()
        for pid in re.findall(r"pid=(\d+)", line):
            found.setdefault(int(pid), []).append(" ".join(cols[3:5]))
    return found


def _forged(n_usv: int, epoch: int, step: int) -> dict[str, bytes]:
    tau = np.zeros(n_usv, dtype=TAU_DTYPE)
    tau["usv"] = np.arange(1, n_usv + 1)
    tau["tau_u"] = 5e5
    state = np.zeros(2, dtype=STATE_DTYPE)
    state["usv"] = [1, 2]
    state["x"] = 1e4
    header = dict(epoch_ns=epoch, step=step, t_s=0.0, wall_ns=time.time_ns())
    forged_tau, forged_state = encode(MsgType.TAU, tau, **header), encode(MsgType.STATE, state, **header)
    return {"tau": forged_tau, "state/plant-1": forged_state, "block/tau": encode_block([forged_tau]),
            "block/state/plant-1": encode_block([forged_state]),
            "event/controller/controller": json.dumps({"event": "abort", "node": "controller", "role": "controller",
                                                       "epoch_ns": epoch, "reason": "forged"}).encode()}


pytestmark = [pytest.mark.timeout(300)]


def test_certs_make_one_identity_per_node_and_a_default_deny_router(tmp_path):
    pki, port = _make_pki(tmp_path / "pki", "s1")
    assert (pki / "ca.key").stat().st_mode & 0o777 == 0o600
    cert = x509.load_pem_x509_certificate((pki / "plant-3" / "plant-3.pem").read_bytes())
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "plant/plant-3"
    router = x509.load_pem_x509_certificate((pki / "router" / "router.pem").read_bytes())
    sans = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(ip) for ip in sans.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    conf = zenoh.Config.from_file(str(pki / "router" / "zenoh.json5"))
    assert json.loads(conf.get_json("listen/endpoints")) == [f"tls/127.0.0.1:{port}"]
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    subject = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    rules = {r["id"]: r for r in acl["rules"]}

    def senders(key: str) -> set[str]:
        puts = [r for r in rules if rules[r]["flows"] == ["ingress"] and rules[r]["messages"] == ["put"]
                and key in rules[r]["key_exprs"]]
        return {cn for p in acl["policies"] for r in p["rules"] if r in puts for s in p["subjects"] for cn in subject[s]}
    assert senders("usv/s1/*/tau") == senders("usv/s1/*/block/tau") == {"controller/controller"}
    assert senders("usv/s1/*/block/state/plant-3") == {"plant/plant-3"}
    node = zenoh.Config.from_file(str(pki / "plant-3" / "zenoh.json5"))
    assert json.loads(node.get_json("mode")) == "client"
    assert json.loads(node.get_json("listen/endpoints")) == []
    assert json.loads(node.get_json("connect/endpoints")) == [f"tls/127.0.0.1:{port}"]
    again = _cli("certs", str(pki), "--swarm", "s1", "--router", "127.0.0.1")
    assert again.returncode == 2 and f"{pki}: not empty" in again.stderr
    bad = _cli("certs", str(tmp_path / "other"), "--swarm", "s1", "--router", "h", "--node", "admin/x")
    assert bad.returncode == 2 and "--node 'admin/x': expected ROLE/NAME with ROLE one of" in bad.stderr


@pytest.mark.slow
def test_router_refuses_a_plain_listener_with_the_secure_config(tmp_path):
    pki, _ = _make_pki(tmp_path / "pki", "s1")
    done = _cli("router", "--zenoh-config", str(pki / "router" / "zenoh.json5"), "--listen", "tcp/127.0.0.1:0")
    assert done.returncode == 2 and "Unsupported protocol: tcp" in done.stderr


@pytest.mark.slow
def test_secure_run_equals_inprocess_and_refuses_every_stranger(tmp_path):
    scenario = load_scenario(write_scenario(tmp_path, 10.0))
    swarm = scenario.run.swarm
    pki, port = _make_pki(tmp_path / "pki", swarm)
    out = tmp_path / "out"
    with Cluster(scenario.source, "lockstep", tmp_path / "router-logs", local=False) as routers, \
            Cluster(scenario.source, "lockstep", out / "logs", swarm=swarm, local=False) as cluster:
        router = routers.add_router("router", zenoh_config=pki / "router" / "zenoh.json5")
        assert wait_for(lambda: _router_up(port), 60), "the router did not listen"
        root = f"usv/{swarm}/{cluster.run_id}"
        no_cert, ca_only = {}, {"root_ca_certificate": str(pki / "ca.pem"), "enable_mtls": True}  # (a), (b)
        # Each kind of stranger twice: one only publishes, one only listens (its own puts would loop back).
        strangers = [_stranger(port, tls) for tls in (no_cert, ca_only)]
        listeners = [_stranger(port, tls) for tls in (no_cert, ca_only)]
        seen: list[str] = []
        for s in listeners:
            s.declare_subscriber(f"{root}/**", lambda sample: seen.append(str(sample.key_expr)))
        # (c) valid certificates of roles that may not send TAU, run control or plant-1's STATE.
        insiders = {name: zenoh.open(zenoh.Config.from_file(str(pki / name / "zenoh.json5")))
                    for name in ("recorder", "operator", "teleop", "plant-3")}
        events: list[dict] = []
        insiders["recorder"].declare_subscriber(f"{root}/event/**",
                                                lambda sample: events.append(json.loads(sample.payload.to_bytes())))

        def add(role, name, *args, stdout=subprocess.DEVNULL):
            return cluster.add(role, name, *args, stdout=stdout, zenoh_config=pki / name / "zenoh.json5")

        add("controller", "controller")
        add("operator", "operator")
        recorder = add("recorder", "recorder", "--out", str(out), "--progress", stdout=subprocess.PIPE)
        add("plant", "plant-1", "--usv", "1,2")
        add("plant", "plant-3", "--usv", "3,4")
        assert wait_for(lambda: any(e["event"] == "start" for e in events), 90), "the run did not start"
        epoch = next(e["epoch_ns"] for e in events if e["event"] == "start")
        listening = {kind: _sockets(kind) for kind in ("-ltn", "-lun", "-lxn")}
        established = _sockets("-tn")
        progress_at_attack: list[int] = []

        def attack():
            while any(n.proc.poll() is None for n in cluster.nodes):
                done = [e["step"] for e in events if e["event"] == "progress"]
                step = max(done, default=0)
                for name, session in insiders.items():
                    for key, payload in _forged(4, epoch, step).items():
                        session.put(f"{root}/{key}", payload)
                for s in strangers:
                    s.put(f"{root}/tau", _forged(4, epoch, step)["tau"])
                progress_at_attack.append(step)
                time.sleep(0.005)

        attacker = threading.Thread(target=attack)
        attacker.start()
        failed = supervise(cluster, recorder, scenario.run.n_steps, progress=False)
        attacker.join(30)
        links = [(list(s.info.routers_zid()), list(s.info.peers_zid())) for s in strangers + listeners]
        insider_links = {name: len(list(s.info.routers_zid())) for name, s in insiders.items()}
        for s in strangers + listeners + list(insiders.values()):
            s.close()
    assert links == [([], [])] * 4, "the router accepted a link without a valid client certificate"
    assert seen == []
    assert insider_links == dict.fromkeys(insiders, 1), "a certified attacker was not connected"
    assert failed == []
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] and metrics["dropped_messages"] == 0
    assert all(n["dropped"] == 0 for n in metrics["nodes"].values()), metrics["nodes"]
    run_inprocess(scenario, tmp_path / "inprocess", progress=False)
    assert_same_results(tmp_path / "inprocess", out)
    assert any(0 < step < scenario.run.n_steps for step in progress_at_attack), "no attack while the run stepped"
    # No node listens anywhere; the router only on its TLS port; each node's one link goes to the router.
    nodes = {n.proc.pid: n.name for n in cluster.nodes}
    for kind, table in listening.items():
        assert {nodes[p]: a for p, a in table.items() if p in nodes} == {}, f"a node listens ({kind})"
    assert listening["-ltn"].get(router.proc.pid) == [f"127.0.0.1:{port} 0.0.0.0:*"]
    assert not any(router.proc.pid in listening[k] for k in ("-lun", "-lxn"))
    for pid, name in nodes.items():
        peers = [a.split()[1] for a in established.get(pid, [])]
        assert peers == [f"127.0.0.1:{port}"], f"{name}'s TCP links: {peers}"


@pytest.mark.slow
def test_teleop_needs_the_teleop_certificate_and_nodes_check_the_routers_name(tmp_path):
    scenario = load_scenario(write_scenario(tmp_path, 1.0))
    swarm = scenario.run.swarm
    pki, port = _make_pki(tmp_path / "pki", swarm)
    with Cluster(scenario.source, "lockstep", tmp_path / "logs", swarm=swarm, local=False,
                 options=["--start-timeout", "60"]) as cluster:
        cluster.add_router("router", zenoh_config=pki / "router" / "zenoh.json5")
        assert wait_for(lambda: _router_up(port), 60), "the router did not listen"
        # The router's certificate names 127.0.0.1 only: a node dialling it as localhost refuses it.
        dial = ("import json, sys, zenoh\nzenoh.init_log_from_env_or('warn')\n"
                "conf = zenoh.Config.from_file(sys.argv[1])\n"
                "conf.insert_json5('connect/endpoints', json.dumps([sys.argv[2]]))\nzenoh.open(conf)\n")
        by_name = subprocess.run([sys.executable, "-c", dial, str(pki / "teleop" / "zenoh.json5"),
                                  f"tls/localhost:{port}"], capture_output=True, text=True, timeout=60,
                                 env={**ENV, "RUST_LOG": "warn"})
        assert by_name.returncode != 0 and 'certificate not valid for name "localhost"' in by_name.stdout + by_name.stderr
        cluster.add("operator", "operator", zenoh_config=pki / "operator" / "zenoh.json5")
        teleop = ["teleop", "--swarm", swarm, "--run-id", cluster.run_id, "--center", "90", "310", "--sigma", "60",
                  "--timeout", "20"]
        ok = _cli(*teleop, "--zenoh-config", str(pki / "teleop" / "zenoh.json5"))
        assert ok.returncode == 0, ok.stderr
        assert "operator 'operator' takes X_h = [90.0, 310.0, 60.0]" in ok.stdout
        # The recorder sees the operator's token, but the router never passes it a teleop query.
        denied = _cli(*teleop, "--timeout", "3", "--zenoh-config", str(pki / "recorder" / "zenoh.json5"))
        assert denied.returncode == 3 and "the operator did not answer" in denied.stderr
