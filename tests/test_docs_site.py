"""The documentation site: its examples run, its tables match the data, it builds with --strict.

* Every ```python block of docs/**/*.md runs in a subprocess (fresh interpreter,
  this checkout first on the path), unless the line right before its fence is
  the marker ``<!-- docs-test: skip -->`` (CONTRIBUTING.md).
* docs/make_tables.py --check: the committed tables (docs/results/_tables/*.md
  and README.md's summary) equal what the script makes from docs/runs now.
* ``mkdocs build --strict`` into a temporary folder, when the ``docs`` extra is
  installed (skipped otherwise, with the pip command).
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SKIP_MARKER = "<!-- docs-test: skip -->"
FENCE = re.compile(r"^(?P<indent>[ \t]*)```python[ \t]*\n(?P<code>.*?)^(?P=indent)```[ \t]*$", re.S | re.M)


def python_blocks() -> list[tuple[str, int, str]]:
    """(page, line, code) of every python block of docs/**/*.md without the skip marker."""
    out = []
    for page in sorted(DOCS.rglob("*.md")):
        if "_tables" in page.parts or "runs" in page.relative_to(DOCS).parts:
            continue
        text = page.read_text()
        for m in FENCE.finditer(text):
            before = text[: m.start()].rstrip("\n").splitlines()
            if before and before[-1].strip() == SKIP_MARKER:
                continue
            line = text.count("\n", 0, m.start()) + 1
            indent = len(m.group("indent"))
            code = "\n".join(x[indent:] for x in m.group("code").splitlines())
            out.append((str(page.relative_to(ROOT)), line, code))
    return out


BLOCKS = python_blocks()


def test_the_docs_have_examples():
    assert len(BLOCKS) >= 5, BLOCKS


@pytest.mark.parametrize("page,line,code", BLOCKS, ids=[f"{p}:{n}" for p, n, _ in BLOCKS])
def test_docs_example_runs(page, line, code, tmp_path):
    script = tmp_path / "example.py"
    script.write_text(code + "\n")
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
        "MPLBACKEND": "Agg",
    }
    proc = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, f"{page}:{line} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"


def test_results_tables_match_the_data():
    proc = subprocess.run(
        [sys.executable, str(DOCS / "make_tables.py"), "--check"], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_readme_keeps_the_two_set_up_commands():
    text = (ROOT / "README.md").read_text()
    assert (
        "python3 -m venv .venv && . .venv/bin/activate && pip install torch==2.13.0 && pip install -e . "
        "&& python train.py --env cartpole --explore variance"
    ) in text
    assert (
        "python3 -m venv .venv && . .venv/bin/activate && pip install torch==2.13.0 && "
        'pip install -e ".[dev,ray,docs]" && python -m pytest -q -n 2 --dist loadfile\n'
    ) in text
    # .ci/run runs that test command (with its warning filter)
    assert "python -m pytest -q -n 2 --dist loadfile -W" in (ROOT / ".ci" / "run").read_text()
    assert len(text.splitlines()) <= 400


def test_snippet_includes_exist():
    """Every ``--8<--`` include of the docs names a file of the repository (mkdocs checks too, if installed)."""
    for page in DOCS.rglob("*.md"):
        for path in re.findall(r'^--8<-- "([^"]+)"', page.read_text(), re.M):
            assert (ROOT / path).is_file(), f"{page}: {path}"


def test_mkdocs_build_strict(tmp_path):
    missing = [
        m
        for m in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python", "pymdownx", "mathjax")
        if importlib.util.find_spec(m.split(".")[0]) is None or importlib.util.find_spec(m) is None
    ]
    if missing:
        pytest.skip(f"the docs extra is not installed ({', '.join(missing)}): pip install -e '.[docs]'")
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
        "NO_MKDOCS_2_WARNING": "1",
    }
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    site = tmp_path / "site"
    api = (site / "api" / "index.html").read_text()
    for name in (
        "torch_mpcrl.MPC",
        "torch_mpcrl.IDWVariance",
        "torch_mpcrl.train",
        "torch_mpcrl.Task",
        "torch_mpcrl.envs.make",
        "torch_mpcrl.envs.from_gymnasium",
        "torch_mpcrl.NativeQP",
    ):
        assert f'id="{name}"' in api, name
    assert (site / "assets" / "mathjax" / "tex-mml-chtml.js").is_file()
    concepts = (site / "concepts" / "index.html").read_text()
    assert 'class="arithmatex"' in concepts
    assert "cdn." not in concepts.lower()
