"""`usv-swarm certs`: a CA, one certificate per node and the Zenoh configs of the secure multi-host set-up.

Every node is a Zenoh *client* of one router and links to it only over mutual TLS:
the router accepts a link only from a certificate its CA signed, and each node
accepts the router only if its certificate (signed by the same CA) names the
address the node dialled. The certificate's Common Name is the node's identity,
``<role>/<name>``; the router's access control (default deny) matches it
(`cert_common_names`) and lets each node send and receive only what its role
needs on the keys of `runtime.wire.Keys`: only the controller publishes TAU (and its
blocks) and run control, only plant nodes publish STATE, and only on their own
``state/<name>`` (and ``block/state/<name>``), only the operator publishes COMMAND and
OBSTACLES (and their blocks), and every node publishes events and its liveliness token
only under its own role and name.
Clients open no listener, so every message passes the router and its rules.
docs/security.md has the threat model, the recipe and how to check it.

The output folder::

    ca.pem, ca.key          the CA (keep ca.key off the hosts: it mints identities)
    router/                 router.pem, router.key, ca.pem, zenoh.json5
    <node name>/            <name>.pem, <name>.key, ca.pem, zenoh.json5 (one per node)

The configs name their files by absolute path: copy each folder to the same path on
its host (or make the folder there, e.g. ``/etc/usv-swarm/pki``).
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from runtime.wire import check_key_chunk

#: The port `usv-swarm router` listens on unless told otherwise (Zenoh's usual one).
DEFAULT_PORT = 7447
#: Validity of the CA and of every certificate [days].
DEFAULT_DAYS = 365
#: The nodes a run needs besides its plant nodes, and teleop (a person steering the run).
DEFAULT_NODES = ("controller/controller", "operator/operator", "recorder/recorder", "teleop/teleop",
                 "plant/plant-1")
#: Roles a certificate can carry. A MAVLink bridge serving `plant = "mavlink"` USVs is a plant node.
ROLES = ("controller", "plant", "operator", "recorder", "bridge", "teleop", "console")


class CertsError(ValueError):
    """An argument of `usv-swarm certs` is unusable; the message names it and its value."""


def _node_rules(role: str, name: str, root: str) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    """(ingress, egress) of one node: message kind -> key expressions, as the router sees its link.

    Ingress is what the node may send (publish, declare, query, reply), egress what the
    router may hand it. Keys that name a sender carry this node's own role and name,
    so no node can speak for another. Every node learns the run's subscribers and
    queryables (egress declarations): a client publisher sends only where it knows of
    a matching subscriber, and they tell nothing beyond which keys of the run are in use.
    """
    alive_all, events_all = f"{root}/alive/**", f"{root}/event/**"
    own = {"put": [f"{root}/event/{role}/{name}"], "liveliness_token": [f"{root}/alive/{role}/{name}"]}
    watch = {"declare_liveliness_subscriber": [alive_all], "liveliness_query": [alive_all]}
    tokens = {"liveliness_token": [alive_all]}  # what `watch` is answered with
    inputs: list[str]
    if role == "controller":
        inputs = [f"{root}/state/*", f"{root}/command", f"{root}/obstacles", events_all]
        ingress = {**own, **watch, "query": [f"{root}/hull/*"]}
        ingress["put"] = ingress["put"] + [f"{root}/tau", f"{root}/block/tau"]
        egress = {**tokens, "reply": [f"{root}/hull/*"]}
    elif role == "plant":
        inputs = [f"{root}/tau", events_all]
        ingress = {**own, **watch, "declare_queryable": [f"{root}/hull/{name}"], "reply": [f"{root}/hull/{name}"]}
        ingress["put"] = ingress["put"] + [f"{root}/state/{name}", f"{root}/block/state/{name}"]
        egress = {**tokens, "query": [f"{root}/hull/{name}"]}
    elif role == "operator":
        inputs = [events_all]
        asks = [f"{root}/teleop", f"{root}/stop"]
        ingress = {**own, **watch, "declare_queryable": asks, "reply": asks}
        ingress["put"] = ingress["put"] + [f"{root}/command", f"{root}/obstacles", f"{root}/block/command",
                                           f"{root}/block/obstacles"]
        egress = {**tokens, "query": asks}
    elif role == "recorder":  # lockstep: its data in blocks; realtime: one message per step
        data = [f"{root}/state/*", f"{root}/tau", f"{root}/command", f"{root}/obstacles"]
        inputs = [*data, *(f"{root}/block/{key[len(root) + 1:]}" for key in data), events_all]
        ingress = {**own, **watch}
        egress = dict(tokens)
    elif role == "bridge":  # the MAVLink bridge beside a run: it only follows TAU and STATE
        inputs = [f"{root}/tau", f"{root}/state/*"]
        ingress = dict(own)
        egress = {}
    elif role == "teleop":  # `usv-swarm teleop`: finds the operator's token, asks its queryable
        inputs = []
        operators = [f"{root}/alive/operator/*"]
        ingress = {"query": [f"{root}/teleop"], "declare_liveliness_subscriber": operators,
                   "liveliness_query": operators}
        egress = {"reply": [f"{root}/teleop"], "liveliness_token": operators}
    elif role == "console":  # `usv-swarm console`: watches what the recorder does, steers and stops as teleop
        inputs = [f"{root}/state/*", f"{root}/tau", f"{root}/command", f"{root}/obstacles", events_all]
        asks = [f"{root}/teleop", f"{root}/stop"]
        ingress = {**watch, "query": asks}
        egress = {**tokens, "reply": asks}
    else:
        raise CertsError(f"--node {role}/{name}: role {role!r} is not one of {', '.join(ROLES)}")
    if inputs:
        ingress["declare_subscriber"] = inputs
        egress["put"] = inputs
    egress["declare_subscriber"] = egress["declare_queryable"] = [f"{root}/**"]
    return ingress, egress


@dataclass(frozen=True)
class NodeId:
    role: str
    name: str

    @property
    def common_name(self) -> str:
        return f"{self.role}/{self.name}"

    @classmethod
    def parse(cls, text: str) -> "NodeId":
        role, sep, name = text.partition("/")
        if not sep or role not in ROLES:
            raise CertsError(f"--node {text!r}: expected ROLE/NAME with ROLE one of {', '.join(ROLES)}")
        try:
            check_key_chunk("node name", name)
        except ValueError as exc:
            raise CertsError(f"--node {text!r}: {exc}") from None
        if name == "router":
            raise CertsError(f"--node {text!r}: the name 'router' is the router's folder")
        return cls(role, name)


def access_control(swarm: str, nodes: Sequence[NodeId]) -> dict:
    """The router's `access_control` section: default deny, one subject and policy per node."""
    root = f"usv/{swarm}/*"  # any run id: one set of certificates serves every run of the swarm
    rules, subjects, policies = [], [], []
    for i, node in enumerate(nodes):
        ingress, egress = _node_rules(node.role, node.name, root)
        ids = []
        for flow, table in (("ingress", ingress), ("egress", egress)):
            for message, keys in table.items():
                ids.append(f"n{i}-{flow}-{message}")
                rules.append({"id": ids[-1], "messages": [message], "flows": [flow], "permission": "allow",
                              "key_exprs": sorted(set(keys))})
        subjects.append({"id": f"n{i}", "cert_common_names": [node.common_name]})
        policies.append({"id": f"p{i}", "rules": ids, "subjects": [f"n{i}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey):
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                  serialization.NoEncryption()))


def _write_cert(path: Path, cert: x509.Certificate):
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _issue(ca_key, ca_cert, common_name: str, usage, sans: list, days: int):
    key = _new_key()
    now = datetime.datetime.now(datetime.timezone.utc)
    builder = (x509.CertificateBuilder()
               .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
               .issuer_name(ca_cert.subject)
               .public_key(key.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=5))  # tolerate small clock offsets
               .not_valid_after(now + datetime.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                            key_encipherment=False, data_encipherment=False, key_agreement=False,
                                            key_cert_sign=False, crl_sign=False, encipher_only=False,
                                            decipher_only=False), critical=True)
               .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                              critical=False))
    if sans:
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return key, builder.sign(ca_key, hashes.SHA256())


def _make_ca(swarm: str, days: int):
    key = _new_key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"usv-swarm CA ({swarm})")])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _endpoint(host: str, port: int) -> str:
    return f"tls/[{host}]:{port}" if ":" in host else f"tls/{host}:{port}"


def _write_config(path: Path, doc: dict, what: str):
    path.write_text(f"// {what}; made by `usv-swarm certs` (docs/security.md)\n"
                    + json.dumps(doc, indent=2) + "\n", encoding="utf-8")


def make_pki(out_dir: str | Path, swarm: str, router_hosts: Sequence[str], nodes: Sequence[NodeId], *,
             port: int = DEFAULT_PORT, listen_host: str = "0.0.0.0", days: int = DEFAULT_DAYS) -> Path:
    """Write the CA, the router's and every node's certificate and Zenoh config into `out_dir`; return it.

    Nodes connect to ``tls/<router_hosts[0]>:<port>``; every host in `router_hosts` is a
    subject alternative name of the router's certificate, which is what a node checks
    (``verify_name_on_connect``). Refuses a folder that already has files, so a CA is
    never overwritten by accident.
    """
    out = Path(out_dir).resolve()
    check_key_chunk("swarm name", swarm)
    if not router_hosts:
        raise CertsError("--router: give the router's address as the nodes reach it (IP or DNS name)")
    if not 0 < port < 65536:
        raise CertsError(f"--port {port}: not a TCP port")
    if days < 1:
        raise CertsError(f"--days {days}: must be at least 1")
    names = [n.name for n in nodes]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise CertsError(f"--node: names must be unique in the swarm, {', '.join(twice)} given twice")
    if out.exists() and any(out.iterdir()):
        raise CertsError(f"{out}: not empty; certs are made into a new folder (an existing CA stays untouched)")
    out.mkdir(mode=0o700, parents=True, exist_ok=True)
    ca_key, ca_cert = _make_ca(swarm, days)
    _write_key(out / "ca.key", ca_key)
    _write_cert(out / "ca.pem", ca_cert)
    link = {"protocols": ["tls"]}  # a tcp/udp/unixsock endpoint, given by mistake, fails to open
    scouting = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}

    folder = out / "router"
    folder.mkdir(mode=0o700)
    key, cert = _issue(ca_key, ca_cert, "router", ExtendedKeyUsageOID.SERVER_AUTH,
                       [_san(h) for h in router_hosts], days)
    _write_key(folder / "router.key", key)
    _write_cert(folder / "router.pem", cert)
    _write_cert(folder / "ca.pem", ca_cert)
    tls = {"root_ca_certificate": str(folder / "ca.pem"), "listen_private_key": str(folder / "router.key"),
           "listen_certificate": str(folder / "router.pem"), "enable_mtls": True,
           "close_link_on_expiration": True}
    _write_config(folder / "zenoh.json5", {
        "mode": "router", "listen": {"endpoints": [_endpoint(listen_host, port)]}, "connect": {"endpoints": []},
        "scouting": scouting, "transport": {"link": {**link, "tls": tls}},
        "access_control": access_control(swarm, nodes)}, f"router of swarm {swarm!r}")

    for node in nodes:
        folder = out / node.name
        folder.mkdir(mode=0o700)
        key, cert = _issue(ca_key, ca_cert, node.common_name, ExtendedKeyUsageOID.CLIENT_AUTH, [], days)
        _write_key(folder / f"{node.name}.key", key)
        _write_cert(folder / f"{node.name}.pem", cert)
        _write_cert(folder / "ca.pem", ca_cert)
        tls = {"root_ca_certificate": str(folder / "ca.pem"), "connect_private_key": str(folder / f"{node.name}.key"),
               "connect_certificate": str(folder / f"{node.name}.pem"), "verify_name_on_connect": True,
               "enable_mtls": True}  # on the connecting side too: without it Zenoh sends no certificate
        _write_config(folder / "zenoh.json5", {
            "mode": "client", "connect": {"endpoints": [_endpoint(router_hosts[0], port)]},
            "listen": {"endpoints": []}, "scouting": scouting, "transport": {"link": {**link, "tls": tls}}},
            f"{node.role} node {node.name!r} of swarm {swarm!r}")
    return out
