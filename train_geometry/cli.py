"""train-geometry: fit, evaluate and use the image2mass geometry module (RGB -> thickness grid)."""

from __future__ import annotations

import sys

from shards.cli import main as _main

COMMANDS = {
    "fit": "train_geometry.commands.fit",
    "eval": "train_geometry.commands.eval",
    "predict": "train_geometry.commands.predict",
}


def main(argv=None) -> int:
    return _main(argv, commands=COMMANDS, prog="train-geometry",
                 description=__doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
