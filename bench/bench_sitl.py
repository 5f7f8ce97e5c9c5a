"""The figures of docs/hil.md, measured on ArduPilot SITL boats by tests/test_sitl.py.

    USV_SWARM_ARDUROVER=~/.cache/usv-swarm/sitl/bin/ardurover python3 bench/bench_sitl.py

Runs the SITL tests (about 7 minutes; they need root for the network namespace) and prints
what they measured on the vehicles' own telemetry, as a Markdown table.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    with tempfile.TemporaryDirectory() as scratch:
        figures_path = Path(scratch) / "figures.json"
        proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                               str(ROOT / "tests" / "test_sitl.py")], cwd=ROOT,
                              env={**os.environ, "USV_SWARM_SITL_FIGURES": str(figures_path)})
        if not figures_path.exists():
            print("no figures: the SITL tests were skipped or failed before measuring", file=sys.stderr)
            return 1
        figures = json.loads(figures_path.read_text())
    print("| measured on the vehicle | value |\n|---|---|")
    for name, value in figures.items():
        shown = ", ".join(f"{v:.3f}" for v in value) if isinstance(value, list) else f"{value:.3f}"
        print(f"| {name} | {shown} |")
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
