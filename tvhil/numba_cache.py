"""Where numba keeps the compiled kernels: a cache folder per fingerprint of all the kernels' sources, so an edit
of a called file compiles afresh. Design notes: docs/design/core.md."""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent
#: the files whose compiled functions may call each other (every module with numba kernels lives here)
_SOURCES = (_PACKAGE / "control", _PACKAGE.parent / "sim")
#: cache folders kept besides the current one
_KEEP = 3


def source_fingerprint() -> str:
    """16 hex digits naming the current state of every source file of the compiled kernels."""
    h = hashlib.sha256()
    files: list[Path] = []
    for src in _SOURCES:
        files.extend(sorted(src.glob("*.py")) if src.is_dir() else [src] if src.exists() else [])
    for path in files:
        st = path.stat()
        h.update(f"{path.name}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


def _writable_base() -> Path:
    """``tvhil/__pycache__/numba`` beside the source (as numba's own default), or a per-user temporary folder when
    the installation is read-only."""
    base = _PACKAGE / "__pycache__" / "numba"
    try:
        base.mkdir(parents=True, exist_ok=True)
        if os.access(base, os.W_OK):
            return base
    except OSError:
        pass
    return Path(tempfile.gettempdir()) / f"tvhil-numba-{os.getuid() if hasattr(os, 'getuid') else 'user'}"


def configure_numba_cache() -> None:
    """Point ``NUMBA_CACHE_DIR`` at the current source's folder; must run before numba is imported (tvhil's and
    sim's package ``__init__`` call it). A no-op when the variable is already set."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    base = _writable_base()
    folder = base / source_fingerprint()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        old = sorted((p for p in base.iterdir() if p.is_dir() and p != folder), key=lambda p: p.stat().st_mtime)
        for stale in old[:-_KEEP] if len(old) > _KEEP else []:
            shutil.rmtree(stale, ignore_errors=True)
    except OSError:
        return  # numba's own default then (and its own fallbacks)
    os.environ["NUMBA_CACHE_DIR"] = str(folder)
