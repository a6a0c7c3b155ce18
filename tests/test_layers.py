"""Layering rules, checked on the source: the folders are the architecture. One adapter per outside library; each
package imports only the layers below it; the controller side never imports the simulator (only ``tvhil/lab`` and
the CLI's commands may, the commands lazily)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: outside library -> the modules allowed to import it
ADAPTERS = {
    "can": {"tvhil/can/transport.py"},
    "cantools": {"tvhil/can/codec.py"},
    "osqp": {"tvhil/control/solver.py"},
    "scipy": {"tvhil/control/solver.py"},  # OSQP's sparse matrices
    "rerun": {"tvhil/telemetry/blueprint.py", "tvhil/telemetry/logger_process.py", "tvhil/telemetry/recording.py"},
    "rerun_cli": {"tvhil/telemetry/viewer.py"},
}
#: outside libraries imported only inside functions: importing their adapter loads nothing (a node that logs
#: nothing never loads Rerun)
LAZY_LIBRARIES = {"rerun"}

#: the layers, bottom up: a package may import itself, the packages listed for it, and nothing else of the project
#: (``core``: tvhil's top-level modules: errors, signals, stats, strict_json, numba_cache)
CORE = {"core"}
MAY_IMPORT: dict[str, set[str]] = {
    "core": set(),
    "config": CORE | {"can"},  # bounds.py reads the DBC's ranges through the codec (lazily, below)
    "can": CORE | {"config"},
    "telemetry": CORE,
    "control": CORE | {"config"},
    "node": CORE | {"config", "can", "control", "telemetry"},
    "replay": CORE | {"config", "can", "control", "node", "telemetry"},
    "sim": CORE | {"config", "can", "control", "node", "telemetry"},
    "lab": CORE | {"config", "can", "control", "node", "telemetry", "replay", "sim"},
    "commands": CORE | {"config", "can", "control", "node", "telemetry", "replay", "sim", "lab", "dbc"},
    "cli": CORE | {"commands"},
}
#: imports across layers that must stay inside functions: (importer, imported)
LAZY_EDGES = {("config", "can"), ("commands", "sim"), ("commands", "lab"), ("cli", "commands")}
#: pure packages: no outside library but numpy and numba (testable without a bus, a codec or a viewer)
PURE = {"control", "config"}
PURE_OUTSIDE_OK = {"numpy", "numba", "osqp", "scipy"}  # osqp, scipy: only in tvhil/control/solver.py (ADAPTERS)

_STDLIB = frozenset(__import__("sys").stdlib_module_names)


def _layer(rel: Path) -> str:
    """The layer of a source file (``tvhil/node/carstate.py`` -> ``node``; ``sim/plant.py`` -> ``sim``)."""
    if rel.parts[0] == "sim":
        return "sim"
    if len(rel.parts) == 2:
        return "cli" if rel.stem == "cli" else "core"
    return rel.parts[1]


def _layer_of_import(module: str) -> str | None:
    """The project layer an imported module belongs to, or None for an outside one."""
    parts = module.split(".")
    if parts[0] == "sim":
        return "sim"
    if parts[0] != "tvhil":
        return None
    if len(parts) == 1:
        return "core"
    if parts[1] in MAY_IMPORT or parts[1] == "dbc":
        return parts[1]
    return "cli" if parts[1] == "cli" else "core"


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(imported module, imported at module level?) for every absolute import in ``path``."""
    tree = ast.parse(path.read_text())
    top_level = {id(n) for n in tree.body}
    for node in tree.body:  # `if TYPE_CHECKING:` blocks count as module level
        if isinstance(node, ast.If):
            top_level |= {id(n) for n in node.body}
    out: list[tuple[str, bool]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, id(node) in top_level) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.module, id(node) in top_level))
    return out


def _sources() -> list[Path]:
    return sorted(p.relative_to(REPO) for p in [*(REPO / "tvhil").rglob("*.py"), *(REPO / "sim").rglob("*.py")])


SOURCES = _sources()


def test_every_package_has_a_layer() -> None:
    layers = {_layer(p) for p in SOURCES}
    assert layers <= set(MAY_IMPORT), f"packages without a rule: {layers - set(MAY_IMPORT)}"


@pytest.mark.parametrize("rel", SOURCES, ids=str)
def test_outside_libraries_behind_their_adapter(rel: Path) -> None:
    for mod, at_top in _imports(REPO / rel):
        top = mod.split(".")[0]
        if top in ADAPTERS:
            assert rel.as_posix() in ADAPTERS[top], f"{rel} imports {mod}; only {sorted(ADAPTERS[top])} may"
            if top in LAZY_LIBRARIES:
                assert not at_top, f"{rel} imports {mod} at module level (must be inside a function)"


@pytest.mark.parametrize("rel", SOURCES, ids=str)
def test_imports_go_down_the_layers(rel: Path) -> None:
    layer = _layer(rel)
    for mod, at_top in _imports(REPO / rel):
        target = _layer_of_import(mod)
        if target is None or target == layer:
            continue
        assert target in MAY_IMPORT[layer], f"{rel} ({layer}) imports {mod} ({target}): not a layer below it"
        if (layer, target) in LAZY_EDGES:
            assert not at_top, f"{rel} imports {mod} at module level (must be inside a function)"


@pytest.mark.parametrize("rel", [p for p in SOURCES if _layer(p) in PURE], ids=str)
def test_control_and_config_are_pure(rel: Path) -> None:
    for mod, _ in _imports(REPO / rel):
        top = mod.split(".")[0]
        if top in {"tvhil", "sim"} or top in _STDLIB:
            continue
        assert top in PURE_OUTSIDE_OK, f"{rel} imports {mod}: control and config use numpy and numba only"


def test_the_controller_side_never_imports_the_simulator() -> None:
    importers = {p.as_posix() for p in SOURCES for mod, _ in _imports(REPO / p)
                 if mod.split(".")[0] == "sim" and p.parts[0] == "tvhil"}
    assert importers, "the rule checks nothing: no module of tvhil imports sim"
    for rel in importers:
        assert rel.startswith(("tvhil/lab/", "tvhil/commands/")), f"{rel} imports sim"


def test_the_rules_see_every_kind_of_violation(tmp_path: Path) -> None:
    """The checker itself: a module that breaks each rule is caught."""
    bad = tmp_path / "bad.py"
    bad.write_text("import can\nfrom sim.plant import Plant\n\ndef f():\n    import rerun\n")
    found = _imports(bad)
    assert ("can", True) in found and ("sim.plant", True) in found and ("rerun", False) in found
    assert _layer_of_import("sim.plant") not in MAY_IMPORT["node"]
    assert _layer_of_import("tvhil.lab.kpi") not in MAY_IMPORT["sim"]
    assert _layer_of_import("tvhil.replay.mapped") not in MAY_IMPORT["sim"]
    assert _layer_of_import("tvhil.commands.common") not in MAY_IMPORT["lab"]
    assert _layer_of_import("tvhil.can.codec") not in MAY_IMPORT["control"]
