"""The CAN database of tvhil (``tvhil.dbc`` is the single source of truth for frames and signals)."""
from importlib.resources import files
from pathlib import Path


def dbc_path() -> Path:
    """Path of the shipped ``tvhil.dbc``."""
    return Path(str(files(__name__) / "tvhil.dbc"))
