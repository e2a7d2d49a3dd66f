"""No private name of a kalmanbc module is used outside the package that owns it.

The rule (docs/testing.md, "Private names"): a name whose last dotted part starts with one
underscore (``_gain``, ``_io``, ``_dispatch``; dunders and the namedtuple methods ``_asdict``,
``_replace``, ``_fields``, ``_make`` aside) belongs to the package that holds it: a private name of
module ``kalmanbc/a/b.py`` (or a private module ``kalmanbc/a/_b.py``) to package ``kalmanbc/a/``,
and a private name of a package's ``__init__.py`` to that package. It may be used by the modules of
that package and of the packages inside it, and by the one test file named for it: the test file
``tests/.../test_<name>.py`` stands in the place of the module or package ``kalmanbc.<dotted>``
whose dotted path below ``kalmanbc``, with its leading underscores dropped and its dots written as
``_``, is ``<name>`` (``test_io.py`` for ``kalmanbc._io``, ``test_data_envs.py`` for
``kalmanbc.data.envs``, ``test_filters.py`` for ``kalmanbc.filters``), and may use what a module
of that place may. Everything else (other tests, benchmarks, validation, tools, examples) goes
through public names.

Uses are found with ``ast``: every ``import`` and ``from ... import`` (also inside functions), every
attribute chain on a name bound to a kalmanbc module (``torchkf._linalg._sym``), and every string
constant passed to a call that is a dotted kalmanbc path (``monkeypatch.setattr("kalmanbc.x._y",
...)``). An object's private attribute (``policy._gain_grid(T)``) cannot be resolved to its class
statically: in kalmanbc and the scripts it counts as a use outside its package when only classes
of other packages define that name (methods, class attributes, ``self._name = ...``); tests are
not checked for it.
"""

from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

import kalmanbc

PACKAGE = Path(kalmanbc.__file__).resolve().parent
REPO = PACKAGE.parent
#: The trees whose Python files are checked (kalmanbc/ itself included).
TREES = ("kalmanbc", "tests", "benchmarks", "validation", "tools", "examples")
#: The trees whose use of kalmanbc objects' private attributes is checked: the tests are not
#: (a test may reach into the objects of the module it is named for, which ``ast`` cannot tell).
OBJECT_TREES = ("kalmanbc", "benchmarks", "validation", "tools", "examples")
#: Public methods of namedtuples, underscored so as not to clash with field names.
NAMEDTUPLE_API = frozenset({"_asdict", "_replace", "_fields", "_make", "_field_defaults"})
_DOTTED = re.compile(r"kalmanbc(\.[A-Za-z_][A-Za-z0-9_]*)+")


@functools.cache
def _nodes(path: Path) -> tuple[ast.AST, ...]:
    """Every node of a file's syntax tree (parsed and walked once per run)."""
    return tuple(ast.walk(ast.parse(path.read_text(), str(path))))


def _is_private(part: str) -> bool:
    return part.startswith("_") and not part.endswith("__") and part not in NAMEDTUPLE_API


def _modules(root: Path) -> tuple[set[str], set[str]]:
    """(modules, packages) of the kalmanbc tree under ``root``, as dotted names."""
    modules, packages = set(), set()
    for path in (root / "kalmanbc").rglob("*.py"):
        parts = path.relative_to(root).with_suffix("").parts
        if parts[-1] == "__init__":
            packages.add(".".join(parts[:-1]))
        else:
            modules.add(".".join(parts))
    return modules, packages


def _owner(prefix: tuple[str, ...], modules: set[str], packages: set[str]) -> str:
    """The package that owns a private name defined at dotted ``prefix`` (a package, a module,
    or a class or function inside one): the longest prefix that is a package or a module, and
    for a module, its package."""
    for n in range(len(prefix), 0, -1):
        name = ".".join(prefix[:n])
        if name in packages:
            return name
        if name in modules:
            return name.rpartition(".")[0]
    return ".".join(prefix)


def _places(
    path: Path, root: Path, modules: set[str], packages: set[str]
) -> list[tuple[str, bool]]:
    """(place, with the packages inside it) of a file: its own package for a file of kalmanbc;
    for a test file, the package of the module it is named for, or the package it is named for
    together with the packages inside it; none for other files."""
    rel = path.relative_to(root)
    if rel.parts[0] == "kalmanbc":
        parts = rel.with_suffix("").parts
        return [(".".join(parts[:-1]), False)]
    if rel.parts[0] == "tests" and rel.name.startswith("test_"):
        name = rel.stem[len("test_") :]
        named = [
            dotted
            for dotted in modules | packages
            if any(
                _written(dotted.split(".")[-k:]) == name for k in range(1, dotted.count(".") + 1)
            )
        ]
        if named:
            dotted = min(named, key=lambda d: (d.count("."), d))
            return [(dotted, True) if dotted in packages else (dotted.rpartition(".")[0], False)]
    return []


def _written(parts: list[str]) -> str:
    return "_".join(p.lstrip("_") for p in parts)


def _uses(nodes: tuple[ast.AST, ...]) -> list[tuple[int, str]]:
    """(line, dotted kalmanbc path) of every use in a parsed file (its nodes)."""
    bound: dict[str, str] = {}  # local name -> the kalmanbc path it stands for
    out: list[tuple[int, str]] = []
    for node in nodes:
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "kalmanbc":
                    out.append((node.lineno, a.name))
                    if a.asname:
                        bound[a.asname] = a.name
                    else:
                        bound["kalmanbc"] = "kalmanbc"
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "kalmanbc":
            for a in node.names:
                out.append((node.lineno, f"{node.module}.{a.name}"))
                bound[a.asname or a.name] = f"{node.module}.{a.name}"
        elif isinstance(node, ast.Call):  # monkeypatch.setattr("kalmanbc.x._y", ...)
            for arg in node.args:
                value = arg.value if isinstance(arg, ast.Constant) else None
                if isinstance(value, str) and _DOTTED.fullmatch(value):
                    out.append((arg.lineno, value))
    inner = {id(n.value) for n in nodes if isinstance(n, ast.Attribute)}
    for node in nodes:
        # the outermost attribute chains on a bound name: a.b._c -> path of a + .b._c
        if isinstance(node, ast.Attribute) and id(node) not in inner:
            attrs, base = [], node
            while isinstance(base, ast.Attribute):
                attrs.append(base.attr)
                base = base.value
            if isinstance(base, ast.Name) and base.id in bound:
                out.append((node.lineno, ".".join([bound[base.id], *reversed(attrs)])))
    return out


def _within(inner: str, outer: str) -> bool:
    return inner == outer or inner.startswith(outer + ".")


def violations(root: Path = REPO, trees: tuple[str, ...] = TREES) -> list[str]:
    """Every use of a private name outside the places allowed to use it, as ``file:line: path``."""
    modules, packages = _modules(root)
    bad = set()
    for tree_name in trees:
        for path in sorted((root / tree_name).rglob("*.py")):
            if any(p.startswith(".") or p in {"__pycache__", "mutants"} for p in path.parts):
                continue
            places = _places(path, root, modules, packages)
            for line, dotted in _uses(_nodes(path)):
                parts = tuple(dotted.split("."))
                for i, part in enumerate(parts):
                    if not _is_private(part):
                        continue
                    owner = _owner(parts[:i], modules, packages)
                    if not any(
                        _within(p, owner) or (inside and _within(owner, p)) for p, inside in places
                    ):
                        bad.add(f"{path.relative_to(root)}:{line}: {dotted}")
                        break
    return sorted(bad)


def _members(root: Path) -> dict[str, set[str]]:
    """The private names kalmanbc defines on its objects (methods and class attributes of its
    classes, attributes it assigns on ``self``), each with the packages that define it."""
    out: dict[str, set[str]] = {}
    for path in (root / "kalmanbc").rglob("*.py"):
        package = ".".join(path.relative_to(root).parts[:-1])
        names = set()
        for node in _nodes(path):
            if isinstance(node, ast.ClassDef):
                for item in node.body:
                    if isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef)):
                        names.add(item.name)
                    elif isinstance(item, (ast.Assign, ast.AnnAssign)):
                        targets = item.targets if isinstance(item, ast.Assign) else [item.target]
                        names.update(t.id for t in targets if isinstance(t, ast.Name))
            elif (
                isinstance(node, ast.Attribute)
                and isinstance(node.ctx, ast.Store)
                and isinstance(node.value, ast.Name)
                and node.value.id == "self"
            ):
                names.add(node.attr)
        for name in names:
            if _is_private(name):
                out.setdefault(name, set()).add(package)
    return out


def member_violations(root: Path = REPO, trees: tuple[str, ...] = OBJECT_TREES) -> list[str]:
    """Every use of a private attribute of a kalmanbc object outside the packages that define
    it: ``x._name`` (x not ``self`` or ``cls``), or ``getattr(x, "_name")`` and its kin, where
    only classes of other packages define ``_name`` (:func:`_members`); a file outside kalmanbc
    may use none."""
    members = _members(root)
    bad = set()
    for tree_name in trees:
        for path in sorted((root / tree_name).rglob("*.py")):
            if any(p.startswith(".") or p == "__pycache__" for p in path.parts):
                continue
            rel = path.relative_to(root)
            place = ".".join(rel.parts[:-1]) if rel.parts[0] == "kalmanbc" else None
            for node in _nodes(path):
                name = None
                if isinstance(node, ast.Attribute) and node.attr in members:
                    base = node.value
                    if not (isinstance(base, ast.Name) and base.id in ("self", "cls")):
                        name = node.attr
                elif isinstance(node, ast.Call) and len(node.args) >= 2:
                    fn, arg = node.func, node.args[1]
                    called = fn.id if isinstance(fn, ast.Name) else getattr(fn, "attr", "")
                    if called in ("getattr", "setattr", "delattr", "hasattr") and (
                        isinstance(arg, ast.Constant) and arg.value in members
                    ):
                        name = arg.value
                owners = members.get(name, set()) if name is not None else set()
                if name is not None and not (
                    place is not None and any(_within(place, o) for o in owners)
                ):
                    bad.add(f"{rel}:{node.lineno}: .{name}")
    return sorted(bad)


def test_no_private_name_is_used_outside_its_package() -> None:
    bad = violations()
    assert not bad, "private names used outside their package:\n" + "\n".join(bad)
    bad = member_violations()
    assert not bad, "private attributes of objects used outside their package:\n" + "\n".join(bad)


def _plant(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)


def test_the_scans_find_a_planted_violation(tmp_path: Path) -> None:
    # A scan that finds nothing would pass vacuously: plant each kind of use in a small tree.
    _plant(
        tmp_path,
        {
            "kalmanbc/__init__.py": "",
            "kalmanbc/_io.py": "def _x(): ...\n",
            "kalmanbc/filters/__init__.py": "",
            "kalmanbc/filters/_step.py": "def _gain(): ...\n",
            "kalmanbc/filters/torchkf/__init__.py": "",
            "kalmanbc/filters/torchkf/ok.py": "from kalmanbc.filters._step import _gain\n",
            "kalmanbc/filters/torchkf/_lin.py": "def _sym(): ...\n",
            "kalmanbc/training/__init__.py": "",
            "kalmanbc/policies/__init__.py": "",
            "kalmanbc/policies/base.py": (
                "class P:\n"
                "    _kind = 1\n"
                "    def _grid(self): ...\n"
                "    def __init__(self):\n"
                "        self._cache = None\n"
            ),
            "kalmanbc/training/loop.py": (
                "def f(policy):\n    return policy._grid()\n"  # 2: policies' object, in training
            ),
            "kalmanbc/policies/more.py": "def g(p):\n    return p._grid()\n",  # allowed
            "benchmarks/timing.py": (
                "def f(policy, runner):\n"
                "    policy._grid()\n"  # 2
                "    runner._state\n"  # not kalmanbc's: another library's object
                "    getattr(policy, '_cache', None)\n"  # 4
                "    return policy._kind, policy.__dict__, (1, 2)._asdict\n"  # 5
            ),
            "kalmanbc/training/fit.py": (
                "from kalmanbc.filters._step import _gain\n"  # 1: another package's
                "from kalmanbc import _io\n"  # allowed: kalmanbc's private module, inside kalmanbc
                "from kalmanbc.filters import torchkf\n"
                "def f():\n"
                "    return torchkf._lin._sym()\n"  # 5: an attribute chain
                "r = ()._asdict\n"
            ),
            "tests/test_io.py": "from kalmanbc._io import _x\n",  # allowed: named for _io
            "tests/test_filters.py": "import kalmanbc.filters._step as s\n",  # allowed
            "tests/test_other.py": (
                "from kalmanbc._io import _x\n"  # 1: not named for _io
                "import kalmanbc\n"
                "kalmanbc.filters._step._gain\n"  # 3: a chain on kalmanbc itself
                "patch('kalmanbc.filters.torchkf._lin._sym', 1)\n"  # 4: a string path
                "LAYERS = ('kalmanbc._io',)\n"  # a name, not a use
            ),
            "tests/test_filters_torchkf_ok.py": (
                "from kalmanbc.filters.torchkf._lin import _sym\n"  # allowed: torchkf's place
                "from kalmanbc.training.fit import _y\n"  # 2: not its module
            ),
            "tests/test_filters_step.py": (
                "from kalmanbc.filters._step import _gain\n"  # allowed: its module
                "from kalmanbc.filters.torchkf._lin import _sym\n"  # 2: not torchkf's test
            ),
            "benchmarks/speed.py": "from kalmanbc.filters.torchkf import _lin\n",  # 1
        },
    )
    assert violations(tmp_path) == [
        "benchmarks/speed.py:1: kalmanbc.filters.torchkf._lin",
        "kalmanbc/training/fit.py:1: kalmanbc.filters._step._gain",
        "kalmanbc/training/fit.py:5: kalmanbc.filters.torchkf._lin._sym",
        "tests/test_filters_step.py:2: kalmanbc.filters.torchkf._lin._sym",
        "tests/test_filters_torchkf_ok.py:2: kalmanbc.training.fit._y",
        "tests/test_other.py:1: kalmanbc._io._x",
        "tests/test_other.py:3: kalmanbc.filters._step._gain",
        "tests/test_other.py:4: kalmanbc.filters.torchkf._lin._sym",
    ]
    assert member_violations(tmp_path) == [
        "benchmarks/timing.py:2: ._grid",
        "benchmarks/timing.py:4: ._cache",
        "benchmarks/timing.py:5: ._kind",
        "kalmanbc/training/loop.py:2: ._grid",
    ]
