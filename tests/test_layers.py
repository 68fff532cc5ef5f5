"""The layers run one way, as the folders show them: ``messages`` (the wire format), then
``nodes/runtime/`` (the framework, which knows no application), then ``nodes/lib/`` (the
libraries the nodes and the simulation share), then the processing nodes (``nodes/<node>/``)
and, beside them, ``sim/`` (the hardware's stand-in); ``nodes/cli.py`` (the ``regolab``
command) on top. An import that runs the other way fails here, naming the file and the line.
The imports are read from the source (``ast``: every ``import``, also inside functions, and
every ``importlib.import_module("...")`` of a constant name)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# what each layer may import, besides itself (the standard library and third parties: always)
MAY_IMPORT = {
    "messages": set(),
    "runtime": {"messages"},
    "lib": {"messages", "runtime"},
    "node": {"messages", "runtime", "lib"},  # a processing node may use another one's modules
    "sim": {"messages", "runtime", "lib"},
    "application": {"messages", "runtime", "lib", "node"},
}
SHARED_FOLDERS = {"runtime", "lib"}


def layer_of(module: str, root: Path) -> str | None:
    """The layer of a dotted module name of this tree, None for any other module."""
    parts = module.split(".")
    if parts[0] in ("messages", "sim"):
        return parts[0]
    if parts[0] != "nodes":
        return None
    if len(parts) == 1:
        return "application"
    if parts[1] in SHARED_FOLDERS:
        return parts[1]
    if (root / "nodes" / parts[1]).is_dir():
        return "node"
    return "application"  # a module directly in nodes/ (cli.py)


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, root: Path) -> list[tuple[int, str]]:
    """(line, dotted module) of every import in ``path``, relative ones made absolute."""
    tree = ast.parse(path.read_text(), str(path))
    package = module_name(path, root)
    if path.name != "__init__.py":
        package = package.rpartition(".")[0]
    found: list[tuple[int, str]] = []
    for n in ast.walk(tree):
        if isinstance(n, ast.Import):
            found += [(n.lineno, a.name) for a in n.names]
        elif isinstance(n, ast.ImportFrom):
            if n.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - n.level + 1])
                mod = f"{base}.{n.module}" if n.module else base
            else:
                mod = n.module or ""
            # `from nodes import lib`: the names may be modules of a package
            found += [(n.lineno, f"{mod}.{a.name}") for a in n.names if a.name != "*"]
        elif (
            isinstance(n, ast.Call)
            and isinstance(n.func, ast.Attribute | ast.Name)
            and getattr(n.func, "attr", getattr(n.func, "id", "")) == "import_module"
            and n.args
            and isinstance(n.args[0], ast.Constant)
            and isinstance(n.args[0].value, str)
        ):
            found.append((n.lineno, n.args[0].value))
    return found


def upward_imports(root: Path) -> list[str]:
    """``file:line: layer imports module (layer)`` for every import against the layers."""
    bad = []
    for top in ("messages", "nodes", "sim"):
        for path in sorted((root / top).rglob("*.py")):
            here = layer_of(module_name(path, root), root)
            assert here is not None, path
            for line, mod in imported_modules(path, root):
                there = layer_of(mod, root)
                if there is None or there == here or there in MAY_IMPORT[here]:
                    continue
                rel = path.relative_to(root)
                bad.append(f"{rel}:{line}: {here} imports {mod} ({there})")
    return bad


def test_no_layer_imports_upward():
    assert upward_imports(ROOT) == []


def test_an_upward_import_is_found(tmp_path):
    """The check itself: a framework module that imports a node, a node that imports the
    simulation and a library that imports the simulation through importlib are found."""
    files = {
        "nodes/runtime/bad.py": "def f():\n    from nodes.stereo import sgm\n",
        "nodes/stereo/sgm.py": "from sim.scenario import Scenario\n",
        "nodes/lib/bad.py": "import importlib\nimportlib.import_module('sim.camera')\n",
        "nodes/runtime/good.py": "from . import registry\nimport messages\n",
        "sim/scenario.py": "from nodes.lib import calibration\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    (tmp_path / "messages").mkdir()
    bad = upward_imports(tmp_path)
    assert bad == [
        "nodes/lib/bad.py:2: lib imports sim.camera (sim)",
        "nodes/runtime/bad.py:2: runtime imports nodes.stereo.sgm (node)",
        "nodes/stereo/sgm.py:1: node imports sim.scenario.Scenario (sim)",
    ]
