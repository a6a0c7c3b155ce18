"""What the test scripts read from a node's streamed output while it runs."""

from __future__ import annotations

from pathlib import Path


def whole_rows(csv: Path) -> int:
    """Whole rows in a CSV that a node streams as it runs (its header not counted); -1: no file yet."""
    return csv.read_bytes().count(b"\n") - 1 if csv.exists() else -1
