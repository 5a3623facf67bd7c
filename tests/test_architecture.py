"""The house rules of issue 21, measured over every module of torch_mpcrl (ast, no imports run).

* no import cycle between modules;
* floors (``FLOORS``): qp < mpc < task < envs < training, and idw < explore < training; a lower
  floor never imports a higher one (every unit of the package has its floor);
* no private name (leading underscore, not a dunder; a private module counts too) imported
  from another subpackage or top-level module (within one package it is fine);
* files of at most 600 lines, classes of at most 300 lines of code (docstrings not counted);
* in-package imports at module level, not hidden inside functions.

Known offenders would be
listed in the ``KNOWN_*`` sets below, to be emptied there. A set may only shrink: an entry that
no longer offends fails the test too, so that the list stays true. Solver files are never in a
list. Imports under ``if TYPE_CHECKING:`` are annotations only and do not count.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "torch_mpcrl"
MAX_FILE_LINES = 600
MAX_CLASS_LINES = 300
SOLVER = ("torch_mpcrl/qp/", "torch_mpcrl/mpc/")
# the floors, lowest first: unit -> the units it may import (a lower floor never imports a higher one)
FLOORS = {
    "qp": {"qp"},
    "mpc": {"mpc", "qp"},
    "idw": {"idw"},
    "explore": {"explore", "idw"},
    "task": {"task", "mpc", "qp"},
    "envs": {"envs", "task", "mpc", "qp"},
    "training": {"training", "envs", "task", "explore", "idw", "mpc", "qp"},
}

# known offenders (an allow-list may only shrink; the restructuring of issue 21 emptied them)
KNOWN_LONG_FILES: set[str] = set()
KNOWN_LONG_CLASSES: set[str] = set()
KNOWN_PRIVATE_IMPORTS: set[str] = set()
KNOWN_CYCLES: set[frozenset[str]] = set()
KNOWN_FUNCTION_IMPORTS: set[str] = set()
# files whose in-function in-package imports are lazy on purpose, with the reason
LAZY_ON_PURPOSE: dict[str, str] = {
    "torch_mpcrl/training/cli.py": "train.py parses and checks its flags before torch, cvxpy and numba are imported "
    "(--help and a wrong flag answer in a fraction of a second)"
}


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def _unit(module: str) -> str:
    """The subpackage or top-level module a module belongs to ('' for torch_mpcrl itself)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip |= {id(n) for child in node.body for n in ast.walk(child)}
    return skip


def _imports(module: str, path: Path):
    """(target module, imported name or None, line, inside a function) for each in-package import."""
    return _imports_of_source(module, path, path.read_text())


def _imports_of_source(module: str, path: Path, source: str):
    tree = ast.parse(source, filename=str(path))
    skip = _type_checking_nodes(tree)
    in_function = {
        id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef)) for n in ast.walk(f)
    }
    is_package = path.name == "__init__.py"
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        nested = id(node) in in_function
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "torch_mpcrl":
                    yield alias.name, None, node.lineno, nested
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            if source.split(".")[0] != "torch_mpcrl":
                continue
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                if sub in MODULES:
                    yield sub, None, node.lineno, nested
                else:
                    yield source, alias.name, node.lineno, nested


IMPORTS = {m: list(_imports(m, p)) for m, p in MODULES.items()}


def _graph() -> dict[str, set[str]]:
    return {m: {t for t, _, _, _ in imps if t in MODULES and t != m} for m, imps in IMPORTS.items()}


def _cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _private_imports() -> set[str]:
    found = set()
    for module, imps in IMPORTS.items():
        for target, name, line, _ in imps:
            if _unit(target) == _unit(module) and _unit(module):
                continue
            private_path = any(_is_private(p) for p in target.split(".")[1:])
            if private_path or (name is not None and _is_private(name)):
                found.add(f"{_rel(MODULES[module])}:{line} {target}{'' if name is None else '.' + name}")
    return found


def _long_files() -> dict[str, int]:
    lengths = {_rel(p): len(p.read_text().splitlines()) for p in MODULES.values()}
    return {f: n for f, n in lengths.items() if n > MAX_FILE_LINES}


def _docstring_lines(node: ast.AST) -> int:
    """Lines of the docstrings of a class and of its methods (the class's documentation)."""
    total = 0
    for n in ast.walk(node):
        body = getattr(n, "body", None)
        if isinstance(n, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body:
            first = body[0]
            if (
                isinstance(first, ast.Expr)
                and isinstance(first.value, ast.Constant)
                and isinstance(first.value.value, str)
            ):
                total += first.end_lineno - first.lineno + 1
    return total


def _class_lengths(source: str) -> dict[str, int]:
    """Lines of code of every class (``class`` line to its last line, nested classes too), its docstrings
    and its methods' docstrings not counted: the rule is about how much code a reader holds at once, and
    ruff format writes a long signature one parameter a line."""
    return {
        node.name: node.end_lineno - node.lineno + 1 - _docstring_lines(node)
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.ClassDef)
    }


def _long_classes() -> dict[str, int]:
    return {
        f"{_rel(path)}::{name}": n
        for path in MODULES.values()
        for name, n in _class_lengths(path.read_text()).items()
        if n > MAX_CLASS_LINES
    }


def _function_imports() -> set[str]:
    return {
        f"{_rel(MODULES[m])}:{line} {t}{'' if n is None else '.' + n}"
        for m, imps in IMPORTS.items()
        for t, n, line, nested in imps
        if nested
    }


def _strip_line(entry: str) -> str:
    """'file:line rest' -> 'file rest' (allow-lists name no line numbers, which move)."""
    head, _, rest = entry.partition(" ")
    return f"{head.rsplit(':', 1)[0]} {rest}"


def _check(found, known, what):
    solver = sorted(f for f in found if f.startswith(SOLVER))
    assert not solver, f"{what} in the solver packages: {solver}"
    assert not [k for k in known if k.startswith(SOLVER)], "solver files may not be in an allow-list"
    new = sorted(set(found) - known)
    assert not new, f"{what} (not in the allow-list): {new}"
    fixed = sorted(known - set(found))
    assert not fixed, f"allow-listed {what} that no longer offend, remove them from the list: {fixed}"


def test_the_checker_sees_the_whole_package():
    assert {
        "torch_mpcrl",
        "torch_mpcrl.mpc",
        "torch_mpcrl.qp",
        "torch_mpcrl.mpc.module",
        "torch_mpcrl.qp.native",
        "torch_mpcrl.training",
        "torch_mpcrl.envs.cartpole",
    } <= set(MODULES)
    assert "torch_mpcrl.qp.native" in _graph()["torch_mpcrl.qp"]  # from-imports of submodules resolve
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [frozenset("abc")]
    assert _is_private("_x") and not _is_private("__all__") and not _is_private("x")
    body = "\n".join(
        ["class A:", '    """Doc', '    string."""', "    x = 1"] + ["    y = 2"] * 300 + ["class B:", "    pass"]
    )
    assert _class_lengths(body) == {"A": 302, "B": 2}
    src = "from torch_mpcrl.mpc import MPC\n\ndef f():\n    from torch_mpcrl.qp._cvxpylayers import SUPPORTED\n"
    probe = PACKAGE / "envs" / "lqr.py"  # any in-package path: the parse only needs the module name
    tree_imports = list(_imports_of_source("torch_mpcrl.envs.lqr", probe, src))
    assert ("torch_mpcrl.mpc", "MPC", 1, False) in tree_imports
    assert ("torch_mpcrl.qp._cvxpylayers", "SUPPORTED", 4, True) in tree_imports


def test_no_import_cycles():
    cycles = _cycles(_graph())
    _check({" ".join(sorted(c)) for c in cycles}, {" ".join(sorted(c)) for c in KNOWN_CYCLES}, "import cycles")


def test_floors_no_import_from_a_lower_floor_to_a_higher_one():
    for module, imps in IMPORTS.items():
        if not _unit(module):  # torch_mpcrl/__init__.py: the lazy front door over every floor
            continue
        allowed = FLOORS[_unit(module)]
        wrong = sorted({t for t, _, _, _ in imps if _unit(t) not in allowed})
        assert not wrong, f"{module} (floor {_unit(module)!r}) imports {wrong}"


def test_no_private_names_across_packages():
    _check({_strip_line(e) for e in _private_imports()}, KNOWN_PRIVATE_IMPORTS, "private imports across packages")


def test_no_file_over_600_lines():
    _check(set(_long_files()), KNOWN_LONG_FILES, f"files over {MAX_FILE_LINES} lines")


def test_no_class_over_300_lines():
    _check(set(_long_classes()), KNOWN_LONG_CLASSES, f"classes over {MAX_CLASS_LINES} lines")


def test_in_package_imports_are_at_module_level():
    found = {e for e in map(_strip_line, _function_imports()) if e.split(" ")[0] not in LAZY_ON_PURPOSE}
    _check(found, KNOWN_FUNCTION_IMPORTS, "in-package imports inside functions")


def test_the_lazy_namespaces_list_what_they_load():
    import torch_mpcrl
    import torch_mpcrl.training

    assert set(torch_mpcrl.__all__) == set(torch_mpcrl._EXPORTS) | {"envs"}
    assert set(torch_mpcrl.training.__all__) == set(torch_mpcrl.training._EXPORTS)
    for name in torch_mpcrl.__all__:
        assert getattr(torch_mpcrl, name) is not None
