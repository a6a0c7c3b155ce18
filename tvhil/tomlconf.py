"""Reading TOML configuration with errors that name the file and the bad key. Design notes: docs/design/config.md."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Mapping

from tvhil.errors import ConfigError


def load_toml(path: Path) -> dict[str, Any]:
    """Parse ``path`` as TOML; a missing, unreadable, non-UTF-8 or malformed file raises :class:`ConfigError`
    naming it."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


class Section:
    """A view of one TOML table that checks every key it hands out and rejects unknown ones.

    ``where`` is the file (and table) used in error messages, e.g. ``vehicle.toml [tyre]``.
    """

    def __init__(self, data: Mapping[str, Any], where: str, prefix: str = "") -> None:
        self._data = data
        self._where = where
        self._prefix = prefix
        self._used: set[str] = set()

    def _name(self, key: str) -> str:
        return f"{self._prefix}{key}"

    def _raw(self, key: str, required: bool) -> Any:
        self._used.add(key)
        if key not in self._data:
            if required:
                raise ConfigError(f"{self._where}: missing key '{self._name(key)}'")
            return None
        return self._data[key]

    def table(self, key: str, required: bool = True) -> "Section":
        """The sub-table ``key`` as a :class:`Section` (an empty one when optional and absent)."""
        raw = self._raw(key, required)
        if raw is None:
            raw = {}
        if not isinstance(raw, dict):
            raise ConfigError(f"{self._where}: key '{self._name(key)}' must be a table, got {type(raw).__name__}")
        return Section(raw, self._where, prefix=f"{self._name(key)}.")

    def number(
        self,
        key: str,
        *,
        default: float | None = None,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
    ) -> float:
        """A finite real number, optionally bounded; ``default`` makes the key optional."""
        raw = self._raw(key, required=default is None)
        if raw is None:
            assert default is not None
            return float(default)
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise ConfigError(f"{self._where}: key '{self._name(key)}' must be a number, got {type(raw).__name__} {raw!r}")
        value = float(raw)
        bad = (
            not math.isfinite(value)
            or (gt is not None and not value > gt)
            or (ge is not None and not value >= ge)
            or (lt is not None and not value < lt)
            or (le is not None and not value <= le)
        )
        if bad:
            parts = []
            if gt is not None:
                parts.append(f"> {gt:g}")
            if ge is not None:
                parts.append(f">= {ge:g}")
            if lt is not None:
                parts.append(f"< {lt:g}")
            if le is not None:
                parts.append(f"<= {le:g}")
            rng = " and ".join(parts) if parts else "finite"
            raise ConfigError(f"{self._where}: key '{self._name(key)}' = {raw!r} is not physical (must be {rng})")
        return value

    def integer(self, key: str, *, default: int | None = None, ge: int | None = None, le: int | None = None) -> int:
        """An integer, optionally bounded; ``default`` makes the key optional."""
        raw = self._raw(key, required=default is None)
        if raw is None:
            assert default is not None
            return default
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise ConfigError(f"{self._where}: key '{self._name(key)}' must be an integer, got {type(raw).__name__} {raw!r}")
        if (ge is not None and raw < ge) or (le is not None and raw > le):
            raise ConfigError(f"{self._where}: key '{self._name(key)}' = {raw} is out of range [{ge}, {le}]")
        return raw

    def string(self, key: str, *, default: str | None = None, choices: tuple[str, ...] | None = None) -> str:
        """A string, optionally one of ``choices``."""
        raw = self._raw(key, required=default is None)
        if raw is None:
            assert default is not None
            return default
        if not isinstance(raw, str):
            raise ConfigError(f"{self._where}: key '{self._name(key)}' must be a string, got {type(raw).__name__}")
        if choices is not None and raw not in choices:
            raise ConfigError(f"{self._where}: key '{self._name(key)}' = {raw!r} is not one of {', '.join(choices)}")
        return raw

    def boolean(self, key: str, *, default: bool | None = None) -> bool:
        """A boolean."""
        raw = self._raw(key, required=default is None)
        if raw is None:
            assert default is not None
            return default
        if not isinstance(raw, bool):
            raise ConfigError(f"{self._where}: key '{self._name(key)}' must be true or false, got {raw!r}")
        return raw

    def raw(self, key: str) -> Any:
        """The unchecked value of an optional key (``None`` when absent), marked as known."""
        return self._raw(key, required=False)

    def raw_all(self) -> dict[str, Any]:
        """Every key of the table, unchecked and marked as known (for a table whose keys another reader checks)."""
        self._used.update(self._data)
        return dict(self._data)

    def keys(self) -> list[str]:
        """Keys present in the table."""
        return list(self._data)

    def finish(self) -> None:
        """Reject keys nobody asked for (typos), naming the first one."""
        unknown = [k for k in self._data if k not in self._used]
        if unknown:
            known = ", ".join(sorted(self._used))
            raise ConfigError(f"{self._where}: unknown key '{self._name(unknown[0])}' (known: {known})")
