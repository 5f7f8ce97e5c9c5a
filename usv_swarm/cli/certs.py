"""``usv-swarm certs``: the CA, per-node certificates and Zenoh configs of a secure multi-host run.

The certificates and the access rules themselves are `runtime.security`'s (docs/security.md).
"""

from __future__ import annotations

import sys

from runtime.security import DEFAULT_DAYS, DEFAULT_NODES, DEFAULT_PORT, ROLES, CertsError, NodeId, make_pki
from usv_swarm.cli.exit_codes import EXIT_BAD_INPUT


def add_certs_command(subparsers):
    from usv_swarm.cli.help import command_text

    p = subparsers.add_parser("certs", help="make a CA, per-node certificates and the Zenoh configs "
                                            "of a secure multi-host run (docs/security.md)",
                              **command_text("certs"))
    p.add_argument("out", help="new folder for the CA, the router's and each node's files")
    p.add_argument("--swarm", required=True, help="swarm name: the access rules cover usv/<swarm>/<any run id>/**")
    p.add_argument("--router", action="append", required=True, metavar="HOST",
                   help="router address as the nodes reach it, IP or DNS name (repeatable: every one goes "
                        "into the router's certificate, the first is what the nodes connect to)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="router's TLS port")
    p.add_argument("--listen-host", default="0.0.0.0",
                   help="address the router listens on (default 0.0.0.0: every interface)")
    p.add_argument("--node", action="append", metavar="ROLE/NAME",
                   help=f"a node to certify, ROLE one of {', '.join(ROLES)} (repeatable; default: "
                        f"{' '.join(DEFAULT_NODES)}); a MAVLink bridge serving mavlink USVs is plant/<its name>")
    p.add_argument("--days", type=int, default=DEFAULT_DAYS, help="validity [days]")
    p.set_defaults(func=_cmd_certs)


def _cmd_certs(args) -> int:
    try:
        nodes = [NodeId.parse(t) for t in (args.node or DEFAULT_NODES)]
        out = make_pki(args.out, args.swarm, args.router, nodes, port=args.port, listen_host=args.listen_host,
                       days=args.days)
    except (CertsError, ValueError, OSError) as exc:
        print(f"usv-swarm certs: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"CA {out / 'ca.pem'} (keep {out / 'ca.key'} off the hosts)")
    print(f"router: usv-swarm router --zenoh-config {out / 'router' / 'zenoh.json5'}")
    for node in nodes:
        print(f"{node.role} {node.name}: --zenoh-config {out / node.name / 'zenoh.json5'}")
    return 0
