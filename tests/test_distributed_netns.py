"""Nodes on two "hosts": network namespaces joined by a veth pair with TEST-NET-1 addresses (RFC 5737).

Host A (192.0.2.1) runs a Zenoh router, the controller, the operator and the recorder;
host B (192.0.2.2) runs two plant nodes, which reach A only through the veth link,
as in docs/deployment.md. Needs root (CAP_NET_ADMIN); skipped with the reason otherwise.
Only traffic between the two namespaces created here.
"""

import os
import subprocess

import pytest

from test_distributed_lockstep import assert_same_results, write_scenario
from usv_swarm.distributed import Cluster
from usv_swarm.inprocess import run_inprocess
from usv_swarm.scenario import load_scenario

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]

HOST_A, HOST_B = "192.0.2.1", "192.0.2.2"


def _ip(*args: str):
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


@pytest.fixture
def two_hosts():
    tag = f"{os.getpid() % 100000}"
    ns_a, ns_b = f"usv{tag}a", f"usv{tag}b"
    try:
        _ip("netns", "add", ns_a)
    except (OSError, subprocess.CalledProcessError) as exc:
        reason = getattr(exc, "stderr", "") or str(exc)
        pytest.skip(f"cannot create network namespaces here (needs root / CAP_NET_ADMIN): {reason.strip()}")
    try:
        _ip("netns", "add", ns_b)
        _ip("link", "add", f"ve{tag}a", "type", "veth", "peer", "name", f"ve{tag}b")
        for ns, dev, addr in ((ns_a, f"ve{tag}a", HOST_A), (ns_b, f"ve{tag}b", HOST_B)):
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield ["ip", "netns", "exec", ns_a], ["ip", "netns", "exec", ns_b]
    finally:
        for ns in (ns_a, ns_b):  # deleting a namespace also deletes its end of the veth pair
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


def test_nodes_on_two_hosts_through_a_router_equal_inprocess(tmp_path, two_hosts):
    on_a, on_b = two_hosts
    scenario = load_scenario(write_scenario(tmp_path, 2.0))
    out = tmp_path / "out"
    router = [f"tcp/{HOST_A}:7447"]
    # Clients of the router, as in the secure recipe (docs/security.md): every message goes
    # through it. Peers that also listen and link to each other by gossip failed to find a data
    # path in about one start in two here.
    client = tmp_path / "client.json5"
    client.write_text('{ mode: "client", scouting: { multicast: { enabled: false } } }')
    with Cluster(scenario.source, "lockstep", out / "logs", local=False) as cluster:
        cluster.add_router("router", router[0], prefix=on_a)
        for role, extra in (("controller", ()), ("operator", ()), ("recorder", ("--out", str(out)))):
            cluster.add(role, role, *extra, connect=router, prefix=on_a, zenoh_config=client)
        for name, usvs in (("plant-1", "1,2"), ("plant-3", "3,4")):
            cluster.add("plant", name, "--usv", usvs, connect=router, prefix=on_b, zenoh_config=client)
        nodes = [n for n in cluster.nodes if n.role != "router"]
        for n in nodes:
            n.proc.wait(60)
    failed = {n.name: n.last_error() for n in nodes if n.proc.returncode != 0}
    assert failed == {}
    run_inprocess(scenario, tmp_path / "inprocess", progress=False)
    assert_same_results(tmp_path / "inprocess", out)
