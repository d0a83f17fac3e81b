"""Sub-commands of the ``thickgen`` CLI (one module each)."""
