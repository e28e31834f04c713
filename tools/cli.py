"""The `tiltquad` console script: one subcommand per module in tools/.

Each subcommand module defines `HELP` (one line), `add_arguments(parser)` and
`run(args) -> int`; it is imported only when its subcommand runs, so that a quick
command does not pay for the heavy imports of another.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

SUBCOMMANDS: dict[str, str] = {
    "paper": "tools.paper",
    "sim": "tools.sim",
    "record": "tools.record",
    "plot": "tools.plot",
    "monitor": "tools.monitor",
    "router": "tools.router",
    "bench": "tools.bench",
    "compile": "tools.compile",
    "campaign": "tools.campaign",
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="tiltquad", description="MAVLink flight-stack emulator for the "
                                     "quadrotor with tilting propellers (Ryll et al., ICRA 2012)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    wanted = argv[0] if argv and argv[0] in SUBCOMMANDS else None
    for name, module_name in SUBCOMMANDS.items():
        if name == wanted:
            module = importlib.import_module(module_name)
            module.add_arguments(sub.add_parser(name, help=module.HELP, description=module.HELP))
        elif wanted is None:
            # Listing the commands (--help, or a wrong one): say what each does.
            sub.add_parser(name, help=importlib.import_module(module_name).HELP)
        else:
            sub.add_parser(name, add_help=False)
    args = parser.parse_args(argv)
    module = importlib.import_module(SUBCOMMANDS[args.command])
    try:
        return int(module.run(args) or 0)
    except BrokenPipeError:         # `tiltquad ... | head`: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
