"""``python -m usv_swarm.nodes node|teleop|router ...``: the node commands without the rest of the CLI.

`usv_swarm.distributed` starts nodes this way, so a launch does not depend on what else
the main `usv-swarm` parser imports.
"""

import argparse
import sys

from usv_swarm.nodes import register_commands

parser = argparse.ArgumentParser(prog="python -m usv_swarm.nodes")
register_commands(parser.add_subparsers(dest="command", required=True))
args = parser.parse_args()
sys.exit(args.func(args))
