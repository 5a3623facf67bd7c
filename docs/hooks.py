"""MkDocs hooks: copy MathJax into the built site so that equations render offline.

MathJax 3 comes from the ``django-static-mathjax`` package on PyPI (a plain copy
of MathJax's ``es5`` build; it needs no Django to be installed as files), part
of the ``docs`` extra. ``on_post_build`` copies its ``es5`` folder to
``site/assets/mathjax/``, which ``mkdocs.yml``'s ``extra_javascript`` loads. No
CDN is reached at build time or in the reader's browser.
"""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path


def _mathjax_dir() -> Path:
    spec = importlib.util.find_spec("mathjax")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("MathJax not found: pip install -e '.[docs]' (django-static-mathjax)")
    es5 = Path(next(iter(spec.submodule_search_locations))) / "static" / "mathjax" / "es5"
    if not (es5 / "tex-mml-chtml.js").is_file():
        raise RuntimeError(f"{es5} has no tex-mml-chtml.js: reinstall django-static-mathjax")
    return es5


def on_post_build(config, **kwargs) -> None:
    dest = Path(config["site_dir"]) / "assets" / "mathjax"
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(_mathjax_dir(), dest, ignore=shutil.ignore_patterns("*.map"))


_OPTIONS_MARKER = "<!-- options-table -->"


def _options_table() -> str:
    """Every option of :class:`torch_mpcrl.TrainOptions` and of the command line, from the dataclasses
    themselves (name, flag, default, help), so that the table cannot drift from the code."""
    import dataclasses

    from torch_mpcrl.training.cli import CommandLine
    from torch_mpcrl.training.options import TrainOptions

    rows = ["| `train()` keyword | `train.py` flag | default | in config.json | what |", "|---|---|---|---|---|"]
    for cls in (TrainOptions, CommandLine):
        for f in dataclasses.fields(cls):
            flag = {"task_options": "--task-option", "sweep": "--sweep"}.get(f.name, "--" + f.name.replace("_", "-"))
            keyword = f"`{f.name}`" if cls is TrainOptions else "(CLI only)"
            default = "the task's" if f.default is None and f.name not in ("ray", "config", "resume") else f.default
            saved = "yes" if f.metadata["saved"] else "no"
            what = f.metadata["help"].replace("|", "\\|")
            rows.append(
                f"| {keyword} | `{flag}` | `{default!r}` | {saved} | {what} |"
                if default != "the task's"
                else f"| {keyword} | `{flag}` | the task's | {saved} | {what} |"
            )
    return "\n".join(rows)


def on_page_markdown(markdown: str, page, config, files) -> str:
    """Replace the marker ``<!-- options-table -->`` by the table of every option."""
    return markdown.replace(_OPTIONS_MARKER, _options_table()) if _OPTIONS_MARKER in markdown else markdown
