"""The exit codes every command and node shares (README, "Exit codes").

- EXIT_BAD_INPUT: bad input or set-up (scenario, arguments, results folder, a run refused
  before it starts); nothing ran.
- EXIT_RUN_FAILED: a failure while running (a plant, a node, writing the results), or a run
  cut short.
- EXIT_DEGRADED: a realtime run that went to its end but not cleanly (skipped, zero-thrust or
  held-TAU steps: metrics.json "degraded").
"""

EXIT_BAD_INPUT = 2
EXIT_RUN_FAILED = 3
EXIT_DEGRADED = 4
