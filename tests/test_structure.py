"""The package's shape, read from its source: layers that import only downward, no cycles, no lego
import hidden inside a function, and modules, functions and configs of a size one can hold in mind.

The layers (docs/ARCHITECTURE.md draws them), bottom to top. A module may import its own layer
and the layers below it, never one above.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "lego"

LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("core", ("lego", "lego.utils", "lego.mesh", "lego.remesh", "lego.sampling", "lego.nets", "lego.checkpoints",
              "lego.flame_layout", "lego.exercises",
              "lego.flame_pickle", "lego.morphable", "lego.render", "lego.viz")),
    ("models", ("lego.heads", "lego.styles", "lego.style_zoo", "lego.exemplar", "lego.arkit")),
    ("methods", ("lego.losses", "lego.pretrain", "lego.transfers", "lego.finetune", "lego.distill",
                 "lego.recipes", "lego.encoders", "lego.mage", "lego.photo")),
    ("evaluation", ("lego.metrics", "lego.scores", "lego.protocol")),
    ("registry", ("lego.assets",)),
    ("applications", ("lego.stylize", "lego.animate", "lego.export", "lego.demo", "lego.widgets", "lego.avatar")),
    ("commands", ("lego.cli", "lego.commands")),
)
#: Imports of lego kept inside a function on purpose: (module, imported module), each with its reason
#: in a comment at the import.
LAZY = {
    ("lego.render.shade", "lego.mesh"),  # trimesh, on the first render rather than on `import lego.render`
    ("lego.viz.geometry", "lego.mesh"),  # the same
}
MAX_MODULE_LINES, MAX_FUNCTION_LINES, MAX_CONFIG_FIELDS = 600, 80, 14


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _layer(module: str) -> int:
    best = None
    for rank, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if module == prefix or module.startswith(prefix + ".") and prefix != "lego":
                if best is None or len(prefix) > best[1]:
                    best = (rank, len(prefix))
    if best is None:
        raise AssertionError(f"{module} is in no layer of tests/test_structure.py: place it")
    return best[0]


def _imports(module: str) -> list[tuple[str, int, bool]]:
    """``(imported lego module, line, at the top level)`` for every import of lego in ``module``."""
    path = MODULES[module]
    tree = ast.parse(path.read_text())
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    top = {id(node) for node in tree.body}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([node.module] if node.module else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        elif isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            continue
        for target in targets:
            if target == "lego" or target.startswith("lego."):
                while target not in MODULES:
                    target = target.rsplit(".", 1)[0]
                if target != module:
                    out.append((target, node.lineno, id(node) in top))
    return out


GRAPH = {m: _imports(m) for m in MODULES}


def test_every_module_has_a_layer():
    for module in MODULES:
        _layer(module)


def test_imports_only_go_down_the_layers():
    upward = [f"{m}:{line} imports {t} ({LAYERS[_layer(t)][0]} above {LAYERS[_layer(m)][0]})"
              for m, edges in GRAPH.items() for t, line, _ in edges if _layer(t) > _layer(m)]
    assert not upward, "\n".join(upward)


def test_no_import_cycles():
    edges = {m: {t for t, _, _ in e} for m, e in GRAPH.items()}
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(edges[node]):
            if state.get(nxt) == 1:
                raise AssertionError("import cycle: " + " -> ".join(path[path.index(nxt):] + [node, nxt])
                                     if nxt in path else f"import cycle through {node} -> {nxt}")
            if nxt not in state:
                visit(nxt, path + [node])
        state[node] = 2

    for module in sorted(edges):
        if module not in state:
            visit(module, [])


def test_lego_imports_sit_at_the_top_of_each_module():
    hidden = [f"{m}:{line} imports {t} inside a function" for m, e in GRAPH.items() for t, line, at_top in e
              if not at_top and (m, t) not in LAZY]
    assert not hidden, "\n".join(hidden)
    for module, target in LAZY:  # each kept one says why
        lines = MODULES[module].read_text().splitlines()
        at = [i for m, e in [(module, GRAPH[module])] for t, i, top in e if t == target and not top]
        assert at, f"{module} no longer imports {target} lazily: drop it from LAZY"
        window = "\n".join(lines[max(0, at[0] - 4):at[0]])
        assert "#" in window, f"{module}:{at[0]}: say in a comment why {target} is imported lazily"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_modules_functions_and_configs_stay_small(module):
    source = MODULES[module].read_text()
    assert source.count("\n") <= MAX_MODULE_LINES, f"{module}: {source.count(chr(10))} lines"
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            length = node.end_lineno - node.lineno + 1
            assert length <= MAX_FUNCTION_LINES, f"{module}.{node.name}: {length} lines"
        if isinstance(node, ast.ClassDef) and any(
                "dataclass" in ast.unparse(d) for d in node.decorator_list) and node.name.endswith("Config"):
            n = sum(isinstance(b, ast.AnnAssign) for b in node.body)
            assert n <= MAX_CONFIG_FIELDS, f"{module}.{node.name}: {n} fields"


@pytest.mark.parametrize("module", sorted(m for m in MODULES if not m.startswith("lego.commands")))
def test_public_modules_say_what_they_export(module):
    tree = ast.parse(MODULES[module].read_text())
    names = [t.id for node in tree.body if isinstance(node, ast.Assign) for t in node.targets
             if isinstance(t, ast.Name)]
    defines = any(isinstance(n, (ast.FunctionDef, ast.ClassDef)) and not n.name.startswith("_") for n in tree.body)
    if defines or MODULES[module].name == "__init__.py":
        assert "__all__" in names, f"{module} has no __all__"
