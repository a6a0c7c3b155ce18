"""Layering rules, checked on the source: the folders are the architecture. One adapter per outside library; each
package imports only the layers below it; the controller side never imports the simulator (only ``tvhil/lab`` and
the CLI's commands may, the commands inside their functions). Each rule is a function returning its violations, so
the checker itself is tested on a module that breaks every rule."""

from __future__ import annotations

import ast
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: outside library -> the modules allowed to import it (the libraries the controller's design rests on)
ADAPTERS = {
    "can": {"tvhil/can/transport.py"},
    "cantools": {"tvhil/can/codec.py"},
    "osqp": {"tvhil/control/solver.py"},
    "scipy": {"tvhil/control/solver.py"},  # OSQP's sparse matrices
    "rerun": {"tvhil/telemetry/blueprint.py", "tvhil/telemetry/logger_process.py", "tvhil/telemetry/recording.py"},
    "rerun_cli": {"tvhil/telemetry/viewer.py"},
}
#: outside libraries imported only inside functions: importing their adapter loads nothing (a node that logs nothing
#: never loads Rerun), and the optional extras (plots, Parquet, Ray) are needed only by what uses them
LAZY_LIBRARIES = {"rerun", "rerun_cli", "matplotlib", "pyarrow", "ray"}

#: the layers, bottom up: a package may import itself, the packages listed for it, and nothing else of the project
#: (``core``: tvhil's top-level modules: errors, signals, stats, strict_json, numba_cache, tomlconf)
CORE = {"core"}
MAY_IMPORT: dict[str, set[str]] = {
    "core": set(),
    "can": CORE,
    "telemetry": CORE,
    "config": CORE | {"can"},  # bounds.py reads the DBC's ranges through the codec (inside a function: LAZY_EDGES)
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
#: pure packages: no outside library but numpy and numba (and osqp/scipy in the solver adapter, ADAPTERS)
PURE = {"control", "config"}
PURE_OUTSIDE_OK = {"numpy", "numba", "osqp", "scipy"}

_STDLIB = frozenset(sys.stdlib_module_names)
_FUNCTIONS = (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)


@dataclass(frozen=True)
class Import:
    """One import statement's module, and whether it runs only when a function is called."""

    module: str
    in_function: bool
    relative: bool = False


def imports_of(source: str) -> list[Import]:
    """Every import in ``source``; ``in_function`` only when a function encloses it (an import under a module-level
    ``if``, ``try``, ``with`` or class body runs at import time)."""
    out: list[Import] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, _FUNCTIONS)
            if isinstance(child, ast.Import):
                out.extend(Import(a.name, in_function) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                out.append(Import(child.module or "", in_function, relative=child.level > 0))
            visit(child, inner)

    visit(ast.parse(source), False)
    return out


def layer_of_file(rel: Path) -> str:
    """The layer of a source file (``tvhil/node/carstate.py`` -> ``node``; ``sim/plant.py`` -> ``sim``)."""
    if rel.parts[0] == "sim":
        return "sim"
    if len(rel.parts) == 2:
        return "cli" if rel.stem == "cli" else "core"
    return rel.parts[1]


def layer_of_module(module: str) -> str | None:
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


# --- the rules: each returns what breaks it ---------------------------------------------------------------------


def adapter_violations(rel: str, imps: list[Import]) -> list[str]:
    out = []
    for imp in imps:
        top = imp.module.split(".")[0]
        if top in ADAPTERS and rel not in ADAPTERS[top]:
            out.append(f"{rel} imports {imp.module}; only {sorted(ADAPTERS[top])} may")
        if top in LAZY_LIBRARIES and not imp.in_function:
            out.append(f"{rel} imports {imp.module} at import time (must be inside a function)")
    return out


def layer_violations(rel: str, layer: str, imps: list[Import]) -> list[str]:
    out = []
    for imp in imps:
        if imp.relative:
            out.append(f"{rel}: relative import of {imp.module or 'its package'}: use the absolute name")
            continue
        target = layer_of_module(imp.module)
        if target is None or target == layer:
            continue
        if target not in MAY_IMPORT[layer]:
            out.append(f"{rel} ({layer}) imports {imp.module} ({target}): not a layer below it")
        elif (layer, target) in LAZY_EDGES and not imp.in_function:
            out.append(f"{rel} imports {imp.module} at import time (must be inside a function)")
    return out


def purity_violations(rel: str, layer: str, imps: list[Import]) -> list[str]:
    if layer not in PURE:
        return []
    return [f"{rel} imports {imp.module}: control and config use numpy and numba only"
            for imp in imps if imp.module.split(".")[0] not in {"tvhil", "sim", *_STDLIB, *PURE_OUTSIDE_OK}]


def violations(rel: str, source: str) -> list[str]:
    layer = layer_of_file(Path(rel))
    imps = imports_of(source)
    return adapter_violations(rel, imps) + layer_violations(rel, layer, imps) + purity_violations(rel, layer, imps)


# --- the tests --------------------------------------------------------------------------------------------------

SOURCES = sorted(p.relative_to(REPO) for p in [*(REPO / "tvhil").rglob("*.py"), *(REPO / "sim").rglob("*.py")])


def test_every_package_has_a_layer() -> None:
    layers = {layer_of_file(p) for p in SOURCES}
    assert layers <= set(MAY_IMPORT), f"packages without a rule: {layers - set(MAY_IMPORT)}"


def test_every_module_keeps_the_rules() -> None:
    found = [v for p in SOURCES for v in violations(p.as_posix(), (REPO / p).read_text())]
    assert not found, "\n".join(found)


def test_the_controller_side_never_imports_the_simulator() -> None:
    importers = {p.as_posix() for p in SOURCES if p.parts[0] == "tvhil"
                 for imp in imports_of((REPO / p).read_text()) if layer_of_module(imp.module) == "sim"}
    assert importers, "the rule checks nothing: no module of tvhil imports sim"
    assert all(rel.startswith(("tvhil/lab/", "tvhil/commands/")) for rel in importers), sorted(importers)


def test_importing_the_controller_side_loads_no_simulator_lab_or_rerun() -> None:
    """What the AST cannot see (an ``importlib`` string, a re-export): every module of tvhil outside ``lab`` and
    ``commands`` imported in a fresh interpreter loads no ``sim``, no ``tvhil.lab`` and no Rerun."""
    names = [".".join(p.with_suffix("").parts).removesuffix(".__init__") for p in SOURCES
             if p.parts[0] == "tvhil" and layer_of_file(p) not in {"lab", "commands", "cli"}]
    code = ("import importlib, sys\n"
            f"for n in {names!r}:\n    importlib.import_module(n)\n"
            "bad = sorted(m for m in sys.modules if m == 'sim' or m.startswith(('sim.', 'tvhil.lab', 'rerun')))\n"
            "print(len(sys.modules), bad)\nsys.exit(1 if bad else 0)\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.parametrize(("rel", "source", "expected"), [
    ("tvhil/node/x.py", "import can\n", "only ['tvhil/can/transport.py'] may"),
    ("tvhil/telemetry/blueprint.py", "import rerun\n", "at import time"),
    ("tvhil/telemetry/blueprint.py", "try:\n    import rerun\nexcept ImportError:\n    pass\n", "at import time"),
    ("tvhil/lab/x.py", "if True:\n    import matplotlib\n", "at import time"),
    ("tvhil/node/x.py", "from sim.plant import Plant\n", "not a layer below it"),
    ("sim/x.py", "from tvhil.lab.kpi import kpis\n", "not a layer below it"),
    ("sim/x.py", "from tvhil.replay import mapped\n", "not a layer below it"),
    ("tvhil/lab/x.py", "from tvhil.commands.common import write_json\n", "not a layer below it"),
    ("tvhil/control/x.py", "from tvhil.can.codec import Codec\n", "not a layer below it"),
    ("tvhil/can/x.py", "from tvhil.config.vehicle import load_vehicle\n", "not a layer below it"),
    ("tvhil/commands/x.py", "import sim.plant\n", "at import time"),
    ("tvhil/commands/x.py", "class C:\n    from tvhil.lab import kpi\n", "at import time"),
    ("tvhil/node/x.py", "from ..control import lqr\n", "relative import"),
    ("tvhil/control/x.py", "import pandas\n", "numpy and numba only"),
])
def test_the_checker_catches_each_kind_of_violation(rel: str, source: str, expected: str) -> None:
    found = violations(rel, source)
    assert any(expected in v for v in found), found


def test_the_checker_accepts_what_the_rules_allow() -> None:
    assert violations("tvhil/commands/x.py", "def f():\n    import sim.plant\n    from tvhil.lab import kpi\n") == []
    assert violations("tvhil/telemetry/blueprint.py", "def f():\n    import rerun.blueprint\n") == []
    assert violations("tvhil/config/bounds.py", "def f():\n    from tvhil.can.codec import Codec\n") == []
    assert violations("tvhil/control/x.py", "import math\nimport numpy as np\nfrom tvhil.config import vehicle\n") == []
