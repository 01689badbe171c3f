"""The docs site builds cleanly, and the README stays a short landing page.

``mkdocs build --strict`` fails on any warning: a broken link or anchor (mkdocs.yml's
``validation`` turns those into warnings), an API page whose ``::: parasim_jax.<object>``
no longer resolves, a nav entry without its page. The build takes a few seconds.
"""

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SETUP_COMMANDS = ("make run", "make test")


def test_docs_build_strict(tmp_path):
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=180,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    for page in ("index.html", "api/simulate/index.html", "api/diagnose/index.html", "benchmarks/index.html",
                 "changelog/index.html", "howto/diagnose-a-flight/index.html"):
        assert (site / page).is_file(), page
    # the API pages are rendered from the docstrings, not left as '::: ...' text
    api = (site / "api" / "effects" / "index.html").read_text(encoding="utf-8")
    assert 'id="parasim_jax.UpdraftLayer"' in api and 'id="parasim_jax.Coning"' in api
    assert ":::" not in api
    # every results file is on the benchmarks page, and the notebooks are served
    bench = (site / "benchmarks" / "index.html").read_text(encoding="utf-8")
    for md in sorted((ROOT / "benchmarks" / "results").glob("*.md")):
        assert f"benchmarks/results/{md.name}" in bench, md.name
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        assert (site / "notebooks" / nb.name).is_file(), nb.name


def test_readme_is_a_landing_page_with_the_two_setup_commands():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    lines = text.splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines (at most 150)"
    blocks = re.findall(r"```bash\n(.*?)```", text, flags=re.S)
    commands = [ln.split("#")[0].strip() for b in blocks for ln in b.splitlines()]
    for cmd in SETUP_COMMANDS:
        assert cmd in commands, f"README.md lacks the set-up command {cmd!r} in a bash block"
    makefile = (ROOT / "Makefile").read_text(encoding="utf-8")
    for cmd in SETUP_COMMANDS:
        assert re.search(rf"^{cmd.split()[1]}:", makefile, flags=re.M), f"Makefile has no target for {cmd!r}"
