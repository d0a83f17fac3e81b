"""thickgen: per-pixel thickness + RGB views of 3D meshes, written as webdataset shards.

The ``thickgen`` command line.

Each sub-command lives in its own module, which provides::

    HELP: str                      # one line for the command list
    EXAMPLES: str                  # shown at the end of ``--help``
    def add_arguments(parser): ... # argparse arguments
    def run(args) -> int: ...      # exit status
"""

from __future__ import annotations

import argparse
import logging
import sys
from importlib import import_module

# command name -> module implementing it (see module docstring)
COMMANDS = {
    "generate": "thickgen.commands.generate",
    "verify": "thickgen.commands.verify",
    "stats": "thickgen.commands.stats",
    "preview": "thickgen.commands.preview",
    "sources": "thickgen.commands.sources",
    "inspect": "thickgen.commands.inspect",
    "validate": "thickgen.commands.validate",
    "demo": "thickgen.commands.demo",
}


def build_parser(commands=COMMANDS, prog="thickgen", description=None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description=description or __doc__.splitlines()[0],
        epilog=("run 'COMMAND --help' for a command's options and examples; "
                "the README and docs/ describe the pipeline"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, modname in commands.items():
        try:
            mod = import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name != modname:
                raise
            continue  # command not available in this build
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP,
                           epilog="examples:\n" + mod.EXAMPLES.rstrip(),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv=None, commands=COMMANDS, prog="thickgen", description=None) -> int:
    parser = build_parser(commands, prog=prog, description=description)
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
