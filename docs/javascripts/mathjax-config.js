// MathJax 3 configuration for pymdownx.arithmatex (generic mode), as mkdocs-material documents it.
// MathJax itself is copied from the django-static-mathjax package into site/assets/mathjax/ at build
// time by docs/hooks.py: nothing is loaded from a CDN, so the site works offline.
window.MathJax = {
  tex: {
    inlineMath: [["\\(", "\\)"]],
    displayMath: [["\\[", "\\]"]],
    processEscapes: true,
    processEnvironments: true
  },
  options: {
    ignoreHtmlClass: ".*|",
    processHtmlClass: "arithmatex"
  }
};

document$.subscribe(() => {
  MathJax.startup.output.clearCache()
  MathJax.typesetClear()
  MathJax.texReset()
  MathJax.typesetPromise()
})
