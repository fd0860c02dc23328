"""Where the tests find the repository (they sit at different depths under ``tests/``)."""

from pathlib import Path

#: the repository's root folder
ROOT = Path(__file__).resolve().parent.parent
