"""Reading Magic Formula 5.2 tyre property files (.tir, TNO MF-Tyre / Adams PAC2002 format). Pure Python.
Design notes: docs/design/config.md."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from tvhil.errors import ConfigError

#: The coefficients tvhil uses, in the fixed order of :func:`sim.tyre.coefficient_array`. Units: FNOMIN N,
#: UNLOADED_RADIUS m, the rest dimensionless (slip ratio and slip angle in rad, as in the file).
MF52_KEYS: tuple[str, ...] = (
    "FNOMIN", "UNLOADED_RADIUS",
    # pure longitudinal slip
    "PCX1", "PDX1", "PDX2", "PEX1", "PEX2", "PEX3", "PEX4", "PKX1", "PKX2", "PKX3", "PHX1", "PHX2", "PVX1", "PVX2",
    # combined slip, longitudinal
    "RBX1", "RBX2", "RCX1", "REX1", "REX2", "RHX1",
    # pure lateral slip
    "PCY1", "PDY1", "PDY2", "PEY1", "PEY2", "PEY3", "PKY1", "PKY2", "PHY1", "PHY2", "PVY1", "PVY2",
    # combined slip, lateral
    "RBY1", "RBY2", "RBY3", "RCY1", "REY1", "REY2", "RHY1", "RHY2", "RVY1", "RVY2", "RVY4", "RVY5", "RVY6",
)

#: (lower (excluded), upper, unit) of the coefficients with a physical meaning of their own: UNLOADED_RADIUS is read
#: but not used by the model (it rolls on the vehicle file's rolling_radius_m), bounded as that radius is (FNOMIN:
#: see :data:`DRIVABLE`)
TIR_BOUNDS: dict[str, tuple[float, float, str]] = {
    "UNLOADED_RADIUS": (0.05, 2.0, "m"),
}
#: The sections tvhil reads, each with the coefficients it takes from it.
USED_SECTIONS: dict[str, frozenset[str]] = {
    "VERTICAL": frozenset({"FNOMIN"}),
    "DIMENSION": frozenset({"UNLOADED_RADIUS"}),
    "LONGITUDINAL_COEFFICIENTS": frozenset(k for k in MF52_KEYS if len(k) == 4 and k[2] == "X"),  # PCX1 ... RHX1
    "LATERAL_COEFFICIENTS": frozenset(k for k in MF52_KEYS if len(k) == 4 and k[2] == "Y"),  # PCY1 ... RVY6
}

#: What a tyre must have to carry a car (``--tyre``, a vehicle file's ``[tyre]``): each coefficient, what it is,
#: and whether it must be > 0 (True) or only non-zero (False: its sign is the file's convention, PKY1 < 0 in TNO's
#: files). A coefficient missing from a file is 0 (MF-Tyre's convention); each of these at 0 leaves the tyre
#: without a force in one direction or divides by zero (the simulated car's state turns NaN).
DRIVABLE: tuple[tuple[str, str, bool], ...] = (
    ("FNOMIN", "the nominal load, N", True),
    ("PCX1", "the longitudinal shape factor", True),
    ("PDX1", "the longitudinal friction", True),
    ("PKX1", "the longitudinal slip stiffness", False),
    ("PCY1", "the lateral shape factor", True),
    ("PDY1", "the lateral friction", False),
    ("PKY1", "the cornering stiffness", False),
    ("PKY2", "the load of the cornering stiffness's peak, in FNOMIN", True),
)

_KEY_VALUE = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\s*=\s*(\S.*)$")
_SECTION = re.compile(r"^\[\s*([A-Za-z0-9_ ]+?)\s*\]$")
_NUMBER = re.compile(r"^[+-]?(?:\d+\.?\d*|\.\d+)(?:[eEdD][+-]?\d+)?$")


@dataclass(frozen=True)
class TirData:
    """The coefficients of one ``.tir`` file that tvhil uses.

    ``coefficients``: the :data:`MF52_KEYS` found in the file (a missing one evaluates as 0);
    ``ignored``: each section tvhil does not use (``[MODEL]``) and each unused coefficient of a used section
    (``[LATERAL_COEFFICIENTS] PDY3``), once each, in file order; ``path``: the file read.
    """

    coefficients: dict[str, float]
    ignored: tuple[str, ...]
    path: Path


def default_tir_path() -> Path:
    """The shipped coefficient set ``tvhil/data/tyre_mf52.tir``."""
    return Path(__file__).resolve().parents[1] / "data" / "tyre_mf52.tir"


def _strip_comment(line: str) -> str:
    """``line`` without a ``$`` or ``!`` comment that starts outside single or double quotes."""
    quote = ""
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
        elif ch in "$!":
            return line[:i]
    return line


def parse_number(text: str) -> float | None:
    """``text`` as a finite float (``1.5``, ``-1.2E-01``, ``1.0D-3``), or None if it is not a plain number."""
    text = text.strip()
    if not _NUMBER.match(text):
        return None
    value = float(text.replace("d", "e").replace("D", "e"))
    return value if math.isfinite(value) else None


def _read_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a .tir file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    if b"\x00" in raw:
        raise ConfigError(f"{path}: not a text file (contains NUL bytes)")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("latin-1")  # older supplier files; every byte decodes


def read_tir(path: Path | str) -> TirData:
    """Read the MF 5.2 coefficients tvhil uses from the ``.tir`` file ``path``.

    Raises :class:`~tvhil.errors.ConfigError` with one line ``FILE:LINE: what`` for a line that is not
    ``KEY = value`` (outside comments and outside the free-form tables of ignored sections), a ``KEY = value``
    before any section, a used coefficient whose value is not a finite number or that is given twice; and
    ``FILE: what`` for a file that is missing or unreadable.
    """
    path = Path(path)
    text = _read_text(path)
    coefficients: dict[str, float] = {}
    ignored: dict[str, None] = {}  # insertion-ordered set
    section: str | None = None
    for number, raw_line in enumerate(text.splitlines(), start=1):
        line = _strip_comment(raw_line).strip()
        if not line:
            continue
        where = f"{path}:{number}"
        m = _SECTION.match(line)
        if m:
            section = m.group(1).strip().upper().replace(" ", "_")
            if section not in USED_SECTIONS:
                ignored[f"[{section}]"] = None
            continue
        kv = _KEY_VALUE.match(line)
        if section is None:
            what = f"'{kv.group(1)}' before any [SECTION]" if kv else f"expected [SECTION] or KEY = value, got {line!r}"
            raise ConfigError(f"{where}: {what}")
        used = USED_SECTIONS.get(section)
        if used is None:
            continue  # an ignored section: KEY = value lines and table rows alike
        if kv is None:
            raise ConfigError(f"{where}: {section}: expected KEY = value, got {line!r}")
        key, value_text = kv.group(1).upper(), kv.group(2).strip()
        if key not in used:
            ignored[f"[{section}] {key}"] = None
            continue
        value = parse_number(value_text)
        if value is None:
            what = "not a finite number" if _NUMBER.match(value_text) else "not a number"
            raise ConfigError(f"{where}: {section} {key} = {value_text} is {what}")
        bound = TIR_BOUNDS.get(key)
        if bound is not None and not bound[0] < value <= bound[1]:
            raise ConfigError(f"{where}: {section} {key} = {value_text} is not physical (must be in "
                              f"({bound[0]:g}, {bound[1]:g}] {bound[2]})")
        if key in coefficients:
            raise ConfigError(f"{where}: {section} {key} is given twice")
        coefficients[key] = value
    return TirData(coefficients=coefficients, ignored=tuple(ignored), path=path)


def coefficients_from_table(mapping: Mapping[str, Any], where: str) -> dict[str, float]:
    """Validate a TOML table of TNO coefficient names (e.g. ``[tyre.rear]``: ``PKY1 = -25.2``).

    Names are case-insensitive and returned upper-case; an unknown name or a value that is not a finite number
    raises :class:`~tvhil.errors.ConfigError` naming ``where`` (the file and table) and the key.
    """
    out: dict[str, float] = {}
    known = set(MF52_KEYS)
    for key, raw in mapping.items():
        name = str(key).upper()
        if name not in known:
            raise ConfigError(
                f"{where}: unknown tyre coefficient '{key}' (known: the MF 5.2 names {', '.join(MF52_KEYS)})"
            )
        if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(float(raw)):
            raise ConfigError(f"{where}: key '{key}' must be a finite number, got {type(raw).__name__} {raw!r}")
        out[name] = float(raw)
    return out


def check_drivable(coefficients: Mapping[str, float], where: str) -> None:
    """Raise :class:`~tvhil.errors.ConfigError` (one line naming ``where`` and the coefficient) unless the set has
    every coefficient of :data:`DRIVABLE` with a usable value: a tyre that can carry a car in both directions.
    (``tvhil model tyre`` evaluates partial sets too: a lateral-only file has no longitudinal force.)"""
    for key, what, positive in DRIVABLE:
        value = coefficients.get(key)
        if value is None:
            raise ConfigError(f"{where}: {key} ({what}) is missing: a tyre without it carries no car")
        if (value <= 0.0) if positive else (value == 0.0):
            raise ConfigError(f"{where}: {key} ({what}) must be {'> 0' if positive else 'non-zero'}, got {value:g}")
