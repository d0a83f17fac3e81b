"""thickgen: per-pixel thickness + RGB views of 3D meshes, written as webdataset shards.

The ``thickgen`` command line: a table of sub-command modules dispatched by
:func:`shards.cli.main` (the same plumbing as ``train-geometry``; see :mod:`shards.cli` for
what a command module provides).
"""

from __future__ import annotations

import sys

from shards.cli import main as _main

# command name -> module implementing it (HELP, EXAMPLES, add_arguments(parser), run(args))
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


def main(argv=None) -> int:
    return _main(argv, commands=COMMANDS, prog="thickgen", description=__doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
