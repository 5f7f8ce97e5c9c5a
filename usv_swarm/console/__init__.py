"""The operator's web page (`usv-swarm console`, started by `usv_swarm.cli.console`).

`usv_swarm.console.live` joins a running swarm as `usv-swarm teleop` does, watches what the
recorder watches and steers through the operator's ``teleop`` and ``stop`` queryables;
`usv_swarm.console.replay` plays a finished results folder; `usv_swarm.console.server` serves
the page (static/). docs/console.md describes it.
"""
