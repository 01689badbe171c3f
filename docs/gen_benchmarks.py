"""mkdocs hook: put benchmarks/results/*.md into docs/benchmarks.md, serve the notebooks.

``docs/benchmarks.md`` holds the line ``<!-- benchmark results -->``; each results file
(sorted by name) replaces it as a section, its headings one level down, with links to
its images pointing at copies served from ``benchmarks/results/``. The notebooks in
``notebooks/*.ipynb`` are served as ``notebooks/NAME.ipynb`` so that pages can link them.
The docstrings use Sphinx roles (``:func:`simulate```), which mkdocstrings' Google-style
parser leaves as text: the rendered ``:func:<code>x</code>`` becomes ``<code>x</code>``
(``~a.b.c`` shown as ``c``, as Sphinx does).
Files that are missing at build time are simply not there: nothing here fails on them.
"""

import re
from pathlib import Path

from mkdocs.structure.files import File

MARKER = "<!-- benchmark results -->"
ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
NOTEBOOKS = ROOT / "notebooks"
_ROLE = re.compile(r":(?:func|class|meth|attr|data|mod|exc|obj|const):<code>(~?)([^<]*)</code>")
_LINK = re.compile(r"(!?\[[^\]]*\]\()([^)\s:#]+)(\))")


def _served(pattern_dir: Path, pattern: str):
    return sorted(pattern_dir.glob(pattern)) if pattern_dir.is_dir() else []


def on_files(files, config):
    for path in _served(RESULTS, "*.png") + _served(RESULTS, "*.svg"):
        files.append(File.generated(config, f"benchmarks/results/{path.name}", abs_src_path=str(path)))
    for path in _served(NOTEBOOKS, "*.ipynb"):
        files.append(File.generated(config, f"notebooks/{path.name}", abs_src_path=str(path)))
    return files


def results_markdown() -> str:
    """The results files as one block of markdown (a pure function of the files)."""
    parts, seen = [], set()
    for path in _served(RESULTS, "*.md"):
        text = path.read_text(encoding="utf-8")
        lines = []
        fence = False
        for line in text.splitlines():
            if line.lstrip().startswith("```"):
                fence = not fence
            if not fence and line.startswith("#"):
                line = "#" + line  # one level down: the page's own title is the only h1
            lines.append(_LINK.sub(lambda m: f"{m[1]}benchmarks/results/{m[2]}{m[3]}", line))
        source = f"*From `benchmarks/results/{path.name}`.*"
        head, _, rest = "\n".join(lines).partition("\n")
        if head.startswith("## ") and head in seen:  # two files with one title: tell them apart
            head = f"{head} ({path.stem})"
        seen.add(head)
        parts.append(f"{head}\n\n{source}\n{rest}")
    return "\n\n".join(parts) if parts else "*No results files found in `benchmarks/results/`.*"


def on_page_markdown(markdown, page, config, files):
    if page.file.src_uri == "benchmarks.md" and MARKER in markdown:
        return markdown.replace(MARKER, results_markdown())
    return markdown


def on_page_content(html, page, config, files):
    return _ROLE.sub(lambda m: f"<code>{m[2].rsplit('.', 1)[-1] if m[1] else m[2]}</code>", html)
