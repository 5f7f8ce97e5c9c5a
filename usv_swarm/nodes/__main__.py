"""``python -m usv_swarm.nodes node|teleop|router ...``: the node commands without the rest of the CLI.

`usv_swarm.distributed` starts nodes this way, so a launch does not depend on what else
the main `usv-swarm` parser imports.
"""

import sys

from usv_swarm.cli_help import HelpfulParser
from usv_swarm.nodes import register_commands

# The same help as `usv-swarm node ...`: the subcommands' parsers take this class.
parser = HelpfulParser(prog="python -m usv_swarm.nodes")
register_commands(parser.add_subparsers(dest="command", required=True))
args = parser.parse_args()
sys.exit(args.func(args))
