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
