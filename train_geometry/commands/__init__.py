"""Sub-commands of the ``train-geometry`` CLI (one module each)."""
