"""Render the built docs site in headless Chromium and check what a reader sees.

    python docs/check_site.py                        # mkdocs build --strict into a temp dir, then check
    python docs/check_site.py --site site --shots /tmp/site-shots

For each checked page (the API reference, a tutorial, the concepts page, a
results page) it loads the page from disk in ``chromium --headless`` (Debian's
``chromium`` package: ``apt-get install -y chromium``), waits for MathJax, and
reads back, through a small script injected into a copy of the page:

* code blocks shown (``div.highlight pre`` with text in them),
* equations rendered (MathJax ``mjx-container`` elements) and none left raw
  (no ``\\[``, ``\\(`` or ``$$`` in the text of an ``.arithmatex`` element that
  MathJax did not replace),
* figures loaded (every ``img`` with ``naturalWidth > 0``),

then takes a screenshot of the page into ``--shots``. Exits 1 if a check fails.
Nothing is fetched from the network: the site's MathJax is its own copy.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# page -> what it must show: (min code blocks, min equations, min figures)
PAGES = {
    "api/index.html": (1, 0, 0),
    "how-to/gymnasium-env/index.html": (2, 0, 0),
    "how-to/theta-in-model/index.html": (1, 1, 0),
    "concepts/index.html": (0, 10, 0),
    "results/lqr/index.html": (0, 0, 2),
}

PROBE = r"""
<script>
window.addEventListener("load", function () {
  function report() {
    var arith = Array.from(document.querySelectorAll(".arithmatex"));
    var raw = arith.filter(function (e) {
      return !e.querySelector("mjx-container") && /\\\[|\\\(|\$\$/.test(e.textContent);
    }).length;
    var article = document.querySelector("article").cloneNode(true);
    article.querySelectorAll("mjx-container, pre, code, script").forEach(function (e) { e.remove(); });
    var leftover = article.textContent.match(/\\[a-zA-Z]{2,}|\$\$/g) || [];
    raw += leftover.length;
    var imgs = Array.from(document.querySelectorAll("article img"));
    var out = {
      code_blocks: Array.from(document.querySelectorAll("div.highlight pre"))
        .filter(function (e) { return e.textContent.trim().length > 0; }).length,
      equations: document.querySelectorAll("mjx-container").length,
      raw_math: raw,
      images: imgs.length,
      images_loaded: imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length,
      mathjax: typeof window.MathJax === "object" && !!window.MathJax.version,
      title: document.title
    };
    var pre = document.createElement("pre");
    pre.id = "site-check";
    pre.textContent = JSON.stringify(out);
    document.body.appendChild(pre);
  }
  if (window.MathJax && MathJax.startup && MathJax.startup.promise) {
    MathJax.startup.promise.then(function () { return MathJax.typesetPromise(); }).then(report, report);
  } else {
    setTimeout(report, 2000);
  }
});
</script>
"""


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    sys.exit("check_site.py: no chromium found: apt-get update && apt-get install -y chromium")


def run_chromium(exe: str, *args: str) -> subprocess.CompletedProcess:
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--hide-scrollbars",
        "--allow-file-access-from-files",
        "--virtual-time-budget=20000",
        "--run-all-compositor-stages-before-draw",
    ]
    return subprocess.run([exe, *flags, *args], capture_output=True, text=True, timeout=120)


def build(site: Path) -> None:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
        "NO_MKDOCS_2_WARNING": "1",
    }
    subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(site)], cwd=ROOT, env=env, check=True
    )


def check_page(exe: str, site: Path, page: str, want: tuple[int, int, int], shots: Path) -> tuple[bool, dict]:
    src = site / page
    probe = src.with_name("_check_" + src.name)
    probe.write_text(src.read_text().replace("</body>", PROBE + "</body>", 1))
    try:
        dom = run_chromium(exe, "--dump-dom", probe.as_uri()).stdout
    finally:
        probe.unlink()
    m = re.search(r'<pre id="site-check">(.*?)</pre>', dom, re.S)
    if not m:
        return False, {"error": "the probe did not report (page did not load or MathJax hung)"}
    got = json.loads(m.group(1).replace("&quot;", '"').replace("&amp;", "&"))
    name = page.replace("/index.html", "").replace("/", "_") or "home"
    shot = shots / f"{name}.png"
    run_chromium(exe, f"--screenshot={shot}", "--window-size=1280,3600", src.as_uri())
    got["screenshot"] = str(shot) if shot.is_file() else None
    min_code, min_eq, min_img = want
    ok = (
        got["code_blocks"] >= min_code
        and got["equations"] >= min_eq
        and got["raw_math"] == 0
        and got["images_loaded"] == got["images"]
        and got["images"] >= min_img
        and got["screenshot"] is not None
        and (min_eq == 0 or got["mathjax"])
    )
    return ok, got


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--site", type=Path, help="a built site (default: build one into a temp dir)")
    ap.add_argument(
        "--shots",
        type=Path,
        default=Path(tempfile.gettempdir()) / "torch_mpcrl-site-shots",
        help="folder for the screenshots",
    )
    args = ap.parse_args(argv)
    exe = chromium()
    args.shots.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        site = args.site or Path(tmp) / "site"
        if args.site is None:
            build(site)
        failed = 0
        for page, want in PAGES.items():
            ok, got = check_page(exe, site.resolve(), page, want, args.shots)
            failed += not ok
            print(f"{'ok  ' if ok else 'FAIL'} {page}: {json.dumps(got)}")
    print(f"screenshots in {args.shots}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
