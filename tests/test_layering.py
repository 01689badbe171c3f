"""The package's layers: which folder may import which (docs/architecture.md, "Layers").

Every module under ``parasim_jax/`` is parsed with :mod:`ast`, imports inside functions
included (a lazy import is still a dependency), and mapped to its node: its folder (``model``,
``data``, ...) or, for a top-level module, its own name (``_io``, ``_simulate``, ...);
``__init__`` is the package's public API (``parasim_jax/__init__.py``). An import of a name
from the package (``from parasim_jax import __version__``) counts as an import of the module
that ``__init__`` re-exports it from. Then:

(a) the graph of the nodes has no cycle;
(b) only ``cli/`` and the entry shims import ``cli``, and a shim imports nothing but ``cli``;
(c) every import goes to the node's own layer or an earlier one of :data:`LAYERS`.
"""

from __future__ import annotations

import ast
import collections
from pathlib import Path

import pytest

#: The layers, lowest first: a node may import its own layer and the ones before it, never a
#: later one. Nodes of one layer are peers (``logs`` and ``estimate`` do not import each other).
LAYERS: list[tuple[str, ...]] = [
    # top-level utilities: numpy, the standard library and each other only
    ("_version", "_types", "_checks", "_cache", "_blas", "_interrupt", "_signal", "_csv", "_io", "_parallel", "datasets"),
    ("model",),  # the equations, the system, the atmosphere, the wind, the effects
    ("_simulate",),  # simulate() -> Trajectory
    ("data",),  # FlightData and its files, synthetic flight tests
    ("logs", "estimate"),  # real logs -> FlightData; parameters, costs, optimisers, the study
    ("diagnose",),  # residuals, identifiability, the effect search
    ("report",),  # figures and run-folder writers
    ("__init__",),  # the public API (import parasim_jax as ps)
    ("cli",),  # the command-line tools
    ("<entry shim>",),  # python -m parasim_jax.<name> and the old import paths of the CLIs
]

#: The modules that only hand over to a CLI: ``python -m parasim_jax.<name>`` and old import paths.
ENTRY_SHIMS = {"parasim_jax.run", "parasim_jax.compare", "parasim_jax.simulate_cli", "parasim_jax.descent",
               "parasim_jax.ingest", "parasim_jax.campaign", "parasim_jax.diagnose.__main__"}

#: The documented exceptions: (importing module, imported module) -> why. Each is a lazy import
#: inside a function, so importing the lower layer never imports the upper one.
EXCEPTIONS = {
    ("parasim_jax.estimate._descent", "parasim_jax.report._descent_report"):
        "DescentFit.figure(), the public convenience method of a descent fit (the notebooks' fit.figure()); "
        "it draws with report.descent_figure(fit), which the CLI's run-folder writer calls directly",
}

PACKAGE = Path(__file__).resolve().parents[1] / "parasim_jax"
NAME = PACKAGE.name


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_module(name: str) -> bool:
    p = PACKAGE.parent.joinpath(*name.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def _reexports() -> dict[str, str]:
    """``name -> module`` of what ``parasim_jax/__init__.py`` imports from its modules."""
    out = {}
    for n in ast.parse((PACKAGE / "__init__.py").read_text()).body:
        if isinstance(n, ast.ImportFrom) and n.level == 1:
            for a in n.names:
                sub = f"{NAME}.{n.module}.{a.name}" if n.module else f"{NAME}.{a.name}"
                out[a.asname or a.name] = sub if _is_module(sub) else f"{NAME}.{n.module}"
    return out


def _imports(path: Path):
    """``(line, imported module)`` of every import of the package in ``path``."""
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    reexports = _reexports()
    for n in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(n, ast.Import):
            for a in n.names:
                if a.name.split(".")[0] == NAME:
                    yield n.lineno, a.name
        elif isinstance(n, ast.ImportFrom):
            if n.level:
                base = package.split(".")[: len(package.split(".")) - (n.level - 1)]
                target = ".".join(base + ([n.module] if n.module else []))
            else:
                target = n.module or ""
            if target.split(".")[0] != NAME:
                continue
            for a in n.names:
                sub = f"{target}.{a.name}"
                if _is_module(sub):
                    yield n.lineno, sub
                elif target == NAME and a.name in reexports:  # through the public API to its source
                    yield n.lineno, reexports[a.name]
                else:
                    yield n.lineno, target


def _node(module: str) -> str:
    if module in ENTRY_SHIMS:
        return "<entry shim>"
    parts = module.split(".")
    return "__init__" if len(parts) == 1 else parts[1]


def _edges():
    """``{(node, node): [where, ...]}`` of the imports between different nodes (exceptions left out)."""
    edges = collections.defaultdict(list)
    for path in sorted(PACKAGE.rglob("*.py")):
        module = _module_name(path)
        for line, target in _imports(path):
            if (module, target) in EXCEPTIONS:
                continue
            a, b = _node(module), _node(target)
            if a != b:
                edges[a, b].append(f"{path.relative_to(PACKAGE.parent)}:{line} imports {target}")
    return dict(edges)


def _layer(node: str) -> int:
    for i, layer in enumerate(LAYERS):
        if node in layer:
            return i
    raise AssertionError(f"{node!r} is in no layer: add it to LAYERS in tests/test_layering.py "
                         "(and to docs/architecture.md)")


def test_every_node_has_a_layer():
    nodes = {_node(_module_name(p)) for p in PACKAGE.rglob("*.py")}
    for node in sorted(nodes):
        _layer(node)
    listed = {n for layer in LAYERS for n in layer}
    assert not listed - nodes, f"LAYERS names nodes that do not exist: {sorted(listed - nodes)}"
    assert len(listed) == sum(map(len, LAYERS)), "a node is listed twice"


def test_no_import_cycle_between_folders():
    graph = collections.defaultdict(set)
    edges = _edges()
    for a, b in edges:
        graph[a].add(b)
    cycles = []
    state: dict[str, int] = {}  # 1: on the stack, 2: done

    def visit(node, stack):
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cyc = stack[stack.index(nxt):] + [nxt]
                cycles.append(" -> ".join(cyc) + "\n    " + "\n    ".join(
                    edges[cyc[i], cyc[i + 1]][0] for i in range(len(cyc) - 1)))
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not cycles, "import cycles between folders:\n" + "\n".join(cycles)


def test_only_the_clis_and_their_shims_import_cli():
    bad = [w for (a, b), where in _edges().items() if b == "cli" and a not in ("cli", "<entry shim>") for w in where]
    assert not bad, "a library module imports a CLI:\n" + "\n".join(bad)
    for shim in sorted(ENTRY_SHIMS):
        path = PACKAGE.parent.joinpath(*shim.split(".")).with_suffix(".py")
        targets = {t for _, t in _imports(path)}
        assert targets and all(t.startswith(f"{NAME}.cli.") for t in targets), (shim, targets)


def test_imports_follow_the_layer_order():
    bad = [w for (a, b), where in _edges().items() if _layer(b) > _layer(a)
           for w in [f"{a} (layer {_layer(a)}) -> {b} (layer {_layer(b)}): " + "; ".join(where)]]
    assert not bad, "imports against the layer order:\n" + "\n".join(sorted(bad))


@pytest.mark.parametrize("importer, imported", sorted(EXCEPTIONS))
def test_the_exceptions_are_still_lazy(importer, imported):
    """A documented exception is an import inside a function (never at module level), and still there."""
    path = PACKAGE.parent.joinpath(*importer.split(".")).with_suffix(".py")
    tree = ast.parse(path.read_text())
    top = {id(n) for n in tree.body}
    found = [(line, t) for line, t in _imports(path) if t == imported]
    assert found, f"{importer} no longer imports {imported}: remove the exception"
    for n in ast.walk(tree):
        if isinstance(n, (ast.Import, ast.ImportFrom)) and id(n) in top:
            assert imported not in {t for line, t in _imports(path) if line == n.lineno}, (importer, imported)
