"""The Zenoh runtime every node of a run shares: the swarm's nodes and the MAVLink bridge's alike.

`wire` (the binary messages and their keys), `zenoh_config` (a session's config), `localrun` (a
local run's private folder, sockets and secret), `security` (certificates and access rules across
hosts), `geo` (the NED tangent plane of a `[geo]` origin), and a node's machinery: `node` (its
identity, liveliness view, events and the run's plan), `inbox` (how its main thread waits),
`handshake` (the start), `clocks`, `errors` (why a run ends), `checks` (plausibility of data) and
`feed` (the recorder's block frames). It imports only `controller`, `plants` and `fmu_build`
(docs/architecture.md).
"""
