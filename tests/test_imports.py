"""The package imports without cycles, function-level imports counted: the import graph read with `ast`."""

from __future__ import annotations

import ast
from pathlib import Path

import lerobot_tfd

PACKAGE_DIR = Path(lerobot_tfd.__file__).resolve().parent
ENCODERS = "lerobot_tfd.encoders"


def module_files(root: Path, package: str) -> dict[str, Path]:
    """Dotted module name -> file, for every module of the package at `root` (`__init__.py`: the package)."""
    modules = {}
    for path in sorted(root.rglob("*.py")):
        parts = [package, *path.relative_to(root).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts.pop()
        modules[".".join(parts)] = path
    return modules


def _runtime_imports(tree: ast.Module) -> list[tuple[ast.Import | ast.ImportFrom, bool]]:
    """Every import statement that can run, and whether it sits inside a function (a deferred import).

    Imports under `if TYPE_CHECKING:` never run and are left out; everything else counts, wherever it is.
    """
    found: list[tuple[ast.Import | ast.ImportFrom, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.orelse:
                visit(child, in_function)
            return
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.append((node, in_function))
        inner = in_function or isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
        for child in ast.iter_child_nodes(node):
            visit(child, inner)

    visit(tree, False)
    return found


def _targets(node: ast.Import | ast.ImportFrom, module: str, is_package: bool, known: set[str]) -> set[str]:
    """The modules of `known` that an import statement in `module` loads by name."""
    if isinstance(node, ast.Import):
        names = [alias.name for alias in node.names]
    else:
        base = node.module or ""
        if node.level:  # relative: from the module's package, one level up per extra dot
            anchor = module.split(".") if is_package else module.split(".")[:-1]
            anchor = anchor[: len(anchor) - (node.level - 1)]
            base = ".".join(anchor + ([base] if base else []))
        names = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in node.names]
    targets = set()
    for name in names:
        while name and name not in known:  # `import a.b.c.Class`-like names: the longest module prefix
            name = name.rpartition(".")[0]
        if name:
            targets.add(name)
    return targets


def import_graph(root: Path, package: str) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """(all edges, the edges of imports made inside functions) between the modules of the package."""
    files = module_files(root, package)
    known = set(files)
    graph: dict[str, set[str]] = {m: set() for m in files}
    deferred: dict[str, set[str]] = {m: set() for m in files}
    for module, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        for node, in_function in _runtime_imports(tree):
            targets = _targets(node, module, path.name == "__init__.py", known)
            graph[module] |= targets
            if in_function:
                deferred[module] |= targets
    return graph, deferred


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module, or of one importing itself (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def connect(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for succ in sorted(graph[node]):
            if succ not in index:
                connect(succ)
                low[node] = min(low[node], low[succ])
            elif succ in on_stack:
                low[node] = min(low[node], index[succ])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1 or node in graph[node]:
                cycles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            connect(node)
    return cycles


def test_the_package_has_no_import_cycle():
    """Every module of `lerobot_tfd`, each edge an import that can run (at the top or inside a function)."""
    graph, _ = import_graph(PACKAGE_DIR, "lerobot_tfd")
    assert len(graph) == len(list(PACKAGE_DIR.rglob("*.py"))) > 60
    assert graph[f"{ENCODERS}.registry"] >= {f"{ENCODERS}.efficientnet"}
    assert import_cycles(graph) == []


def test_no_encoder_module_defers_an_import_of_the_package():
    """A function-level import of a `lerobot_tfd` module is how a cycle hides; the encoders need none."""
    _, deferred = import_graph(PACKAGE_DIR, "lerobot_tfd")
    assert {m: sorted(t) for m, t in deferred.items() if m.startswith(ENCODERS) and t} == {}


def _write(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    return root


def test_a_cycle_hidden_in_a_function_is_found(tmp_path):
    root = _write(
        tmp_path / "pkg",
        {
            "__init__.py": "from pkg.registry import FAMILIES\n",
            "registry.py": "from pkg.family import Family\nFAMILIES = (Family,)\n",
            "family.py": "def load():\n    from pkg.checkpoints import Error\n\nclass Family:\n    pass\n",
            "checkpoints.py": "from .registry import FAMILIES\n\nclass Error(ValueError):\n    pass\n",
            "typing_only.py": (
                "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from pkg import registry\n"
            ),
            "sub/__init__.py": "from .. import family\nfrom . import leaf\n",
            "sub/leaf.py": "import pkg.sub\n",
        },
    )
    graph, deferred = import_graph(root, "pkg")
    assert graph["pkg.checkpoints"] == {"pkg.registry"}  # a relative import
    assert graph["pkg.typing_only"] == set()  # `if TYPE_CHECKING:` never runs
    assert deferred == {m: ({"pkg.checkpoints"} if m == "pkg.family" else set()) for m in graph}
    assert sorted(import_cycles(graph)) == [
        ["pkg.checkpoints", "pkg.family", "pkg.registry"],
        ["pkg.sub", "pkg.sub.leaf"],
    ]
