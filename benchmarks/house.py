"""The house's facts from the package's own imports and definitions (issue 21): one line each.

    python benchmarks/house.py

Files and lines, the longest file and class (physical lines and lines of code without docstrings),
import cycles, imports from a lower floor to a higher one, private names imported across packages and
in-package imports inside functions, measured with the same parser as tests/test_architecture.py.
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("architecture", ROOT / "tests" / "test_architecture.py")
assert spec is not None and spec.loader is not None
arch = importlib.util.module_from_spec(spec)
spec.loader.exec_module(arch)


def main() -> None:
    files = {arch._rel(p): p.read_text() for p in arch.MODULES.values()}
    lines = {f: len(s.splitlines()) for f, s in files.items()}
    classes = {}
    for f, src in files.items():
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.ClassDef):
                classes[f"{f}::{node.name}"] = (node.end_lineno - node.lineno + 1, node)
    code = {k: n - arch._docstring_lines(node) for k, (n, node) in classes.items()}
    longest_file = max(lines, key=lines.get)
    longest_class = max(code, key=code.get)
    back = [
        f"{m} -> {t}"
        for m, imps in arch.IMPORTS.items()
        if arch._unit(m)
        for t, _, _, _ in imps
        if arch._unit(t) not in arch.FLOORS[arch._unit(m)]
    ]
    print(f"modules: {len(files)}, lines: {sum(lines.values())}, packages/units: {sorted(arch.FLOORS)}")
    print(f"longest file: {longest_file} ({lines[longest_file]} lines)")
    print(
        f"longest class: {longest_class} ({code[longest_class]} lines of code, "
        f"{classes[longest_class][0]} with docstrings); longest with docstrings: "
        f"{max(classes, key=lambda k: classes[k][0])} ({max(n for n, _ in classes.values())})"
    )
    print(f"import cycles: {len(arch._cycles(arch._graph()))}")
    print(f"imports from a lower floor to a higher one: {len(back)}")
    print(f"private names imported across packages: {len(arch._private_imports())}")
    fn = {e for e in map(arch._strip_line, arch._function_imports()) if e.split(" ")[0] not in arch.LAZY_ON_PURPOSE}
    print(f"in-package imports inside functions: {len(fn)} (lazy on purpose: {sorted(arch.LAZY_ON_PURPOSE)})")


if __name__ == "__main__":
    main()
