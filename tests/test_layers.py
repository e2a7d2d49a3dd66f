"""The import graph of kalmanbc against its declared layers: no cycles, no import pointing up.

The graph is built from the source (``ast``), counting EVERY import, also those inside functions,
so a lazy import cannot hide a cycle or an upward dependency. README.md's Design section lists
the same layers.
"""

from __future__ import annotations

import ast
from pathlib import Path

import kalmanbc

ROOT = Path(kalmanbc.__file__).resolve().parent

#: Bottom first. A module may import modules of its own package and of any LOWER rank; packages
#: that share a rank (siblings) may not import each other.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("kalmanbc", "kalmanbc._io"),  # the version and atomic file writes
    ("kalmanbc.core",),  # checks, window rule, rollout loop, policy names
    ("kalmanbc.calibration",),  # metrics, calibrators, selection, selective prediction
    ("kalmanbc.filters",),
    ("kalmanbc.dynamics",),
    ("kalmanbc.policies", "kalmanbc.data"),
    ("kalmanbc.training",),
    ("kalmanbc.evaluation",),
    ("kalmanbc.cli",),
    ("kalmanbc.__main__",),  # python -m kalmanbc
    ("kalmanbc.files",),  # _io's public names, for scripts and tests; nothing inside imports it
)


def _modules() -> dict[str, Path]:
    out = {}
    for path in ROOT.rglob("*.py"):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def import_graph() -> dict[str, set[str]]:
    """``{module: {kalmanbc modules it imports}}`` over every import statement in the source."""
    modules = _modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        package = name if _is_package(path) else name.rpartition(".")[0]
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: resolve against this module's package
                    anchor = package.split(".")
                    anchor = anchor[: len(anchor) - (node.level - 1)]
                    base = ".".join([*anchor, base] if base else anchor)
                for alias in node.names:
                    # `from pkg import submodule` imports the submodule; `from pkg import name`
                    # imports pkg
                    sub = f"{base}.{alias.name}"
                    targets.add(sub if sub in modules else base)
        graph[name] = {t for t in targets if t in modules and t != name}
    return graph


def layer_of(module: str) -> tuple[int, str]:
    """(rank, package) of a module: the longest declared package that contains it."""
    best: tuple[int, str] | None = None
    for rank, packages in enumerate(LAYERS):
        for pkg in packages:
            if (module == pkg or module.startswith(pkg + ".")) and (
                best is None or len(pkg) > len(best[1])
            ):
                best = (rank, pkg)
    assert best is not None, f"{module} is in no declared layer"
    return best


def test_every_module_is_in_a_layer() -> None:
    for module in _modules():
        layer_of(module)


def test_no_import_points_up_or_sideways() -> None:
    bad = []
    for module, targets in import_graph().items():
        rank, pkg = layer_of(module)
        for t in sorted(targets):
            t_rank, t_pkg = layer_of(t)
            if t_pkg != pkg and t_rank >= rank and not (pkg == "kalmanbc" and t_rank == 0):
                bad.append(f"{module} ({pkg}) imports {t} ({t_pkg})")
    assert not bad, "imports against the layer order:\n" + "\n".join(bad)


def test_no_import_cycles() -> None:
    graph = import_graph()
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    cycles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append([*path[path.index(nxt) :], nxt])
            elif nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = 2

    for start in sorted(graph):
        if start not in state:
            visit(start, [start])
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_the_graph_sees_lazy_and_relative_imports(tmp_path: Path) -> None:
    # The checks above would pass vacuously on an empty graph: make sure it holds known edges.
    graph = import_graph()
    assert "kalmanbc.core.windows" in graph["kalmanbc.policies.deployment"]
    assert "kalmanbc.core.windows" in graph["kalmanbc.data.windows"]
    assert "kalmanbc.calibration.metrics" in graph["kalmanbc.training.fit"]
    assert "kalmanbc.core.checks" in graph["kalmanbc.calibration.metrics"]
    # the CLI imports its handlers' layers inside functions
    assert "kalmanbc.data.collect" in graph["kalmanbc.cli.data"]
    assert layer_of("kalmanbc.core.checks") == (1, "kalmanbc.core")
    assert layer_of("kalmanbc.calibration.metrics") == (2, "kalmanbc.calibration")
