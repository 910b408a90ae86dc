"""The package's layout: dependencies point one way (no import cycle, function-level imports
included), and only the command line imports jaxverify modules lazily (to keep ``--help``
fast); cvxpy and matplotlib may be imported lazily anywhere."""

import ast
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "jaxverify"
LAZY_ALLOWED = "jaxverify.cli"


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _targets(module: str, node, modules: dict[str, Path]) -> set[str]:
    """The jaxverify modules an import statement names: ``from p import m`` counts as importing
    the package ``p`` and ``p.m`` (as the team's import-graph hook counts it)."""
    if isinstance(node, ast.Import):
        names = [alias.name for alias in node.names]
    else:
        base = node.module or ""
        if node.level:
            here = module.split(".")
            if modules[module].name != "__init__.py":
                here = here[:-1]
            here = here[: len(here) - (node.level - 1)]
            base = ".".join(here + ([base] if base else []))
        names = [base] + [f"{base}.{alias.name}" for alias in node.names]
    out = set()
    for name in names:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        if name and name != module:
            out.add(name)
    return out


def import_graph() -> tuple[dict[str, set[str]], list[str]]:
    """``module -> imported modules`` (every import, at any depth), and the function-level
    imports of jaxverify modules as ``"module:line -> target"``."""
    modules = _modules()
    edges, lazy = {m: set() for m in modules}, []
    for module, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                edges[module] |= _targets(module, node, modules)
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for node in ast.walk(fn):
                    if isinstance(node, (ast.Import, ast.ImportFrom)):
                        lazy += [f"{module}:{node.lineno} -> {t}"
                                 for t in sorted(_targets(module, node, modules))]
    return edges, lazy


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_has_no_cycle():
    edges, _ = import_graph()
    assert len(edges) > 30  # the walk found the package
    assert cycles(edges) == []


def test_only_the_cli_imports_jaxverify_lazily():
    _, lazy = import_graph()
    outside = [entry for entry in lazy if not entry.startswith(LAZY_ALLOWED)]
    assert outside == []


def test_the_checks_catch_a_cycle_and_a_lazy_import(tmp_path, monkeypatch):
    """The two checks above on a package made to fail them."""
    pkg = tmp_path / "jaxverify"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from jaxverify.sub import b\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "b.py").write_text("def f():\n    from jaxverify import a\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", pkg)
    edges, lazy = import_graph()
    assert cycles(edges) == [["jaxverify.a", "jaxverify.sub.b"]]
    assert lazy == ["jaxverify.sub.b:2 -> jaxverify", "jaxverify.sub.b:2 -> jaxverify.a"]


def test_the_layers_import_downwards_only():
    """core -> sdp -> certificates -> validation -> training -> cli: no module imports a later
    layer."""
    order = ["jaxverify.sdp", "jaxverify.certificates", "jaxverify.validation",
             "jaxverify.training", "jaxverify.cli"]

    def layer(module):
        return next((i + 1 for i, p in enumerate(order)
                     if module == p or module.startswith(p + ".")), 0)

    edges, _ = import_graph()
    upward = [(m, t) for m, ts in edges.items() for t in ts
              if m != "jaxverify" and layer(t) > layer(m) and layer(m) > 0]
    assert upward == []
    core = [(m, t) for m, ts in edges.items() for t in ts
            if layer(m) == 0 and m not in ("jaxverify", "jaxverify.plots", "jaxverify.__main__")
            and layer(t) > 0]  # __main__: `python -m jaxverify`, the command itself
    assert core == []
