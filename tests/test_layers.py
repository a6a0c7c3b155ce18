"""Layering rules, checked on the source: one adapter per outside library; control code is pure; the
controller side never imports the simulator (only CLI entry points that start the simulated car may, lazily)."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: outside library -> the one module allowed to import it
ADAPTERS = {
    "can": "tvhil/can/transport.py",
    "cantools": "tvhil/can/codec.py",
    "osqp": "tvhil/control/solver.py",
    "rerun": "tvhil/telemetry/rerun_sink.py",
}
#: command modules that start the simulated car (or, ``model``, evaluate its tyre) and so may import ``sim`` (inside
#: functions only)
SIM_STARTERS = {"simulate", "sim", "demo", "bench", "eval", "sweep", "model"}


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(top-level module, imported at module level?) for every import in ``path``."""
    tree = ast.parse(path.read_text())
    out: list[tuple[str, bool]] = []
    top_level = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        for n in names:
            out.append((n.split(".")[0], id(node) in top_level))
    return out


def _sources(package: str) -> list[Path]:
    return sorted((REPO / package).rglob("*.py"))


def test_each_outside_library_behind_one_adapter() -> None:
    for path in _sources("tvhil") + _sources("sim"):
        rel = path.relative_to(REPO).as_posix()
        for mod, _ in _imports(path):
            if mod in ADAPTERS:
                assert rel == ADAPTERS[mod], f"{rel} imports {mod}; only {ADAPTERS[mod]} may"


def test_control_code_is_pure() -> None:
    for path in _sources("tvhil/control") + [REPO / "tvhil/control/linear.py", REPO / "tvhil/config/vehicle.py"]:
        for mod, _ in _imports(path):
            assert mod not in {"can", "cantools", "rerun", "sim"}, f"{path.name} imports {mod}"


def test_controller_side_never_imports_sim() -> None:
    for path in _sources("tvhil"):
        rel = path.relative_to(REPO)
        for mod, at_top in _imports(path):
            if mod != "sim":
                continue
            assert rel.parts[1] == "commands" and rel.stem in SIM_STARTERS, f"{rel} imports sim"
            assert not at_top, f"{rel} imports sim at module level (must be lazy)"
