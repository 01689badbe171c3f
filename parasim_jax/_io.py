"""Safe file writing for run folders: atomic replacement and no mixing of two runs."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path`` and rename it over ``path``: a
    reader (or a crash) never sees a half-written file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


def check_output_dir(path: Path) -> Path:
    """Check that ``path`` can be a run folder before any long work: it is a folder or can be
    created, and it is writable. Returns the path; raises ``ValueError`` with plain words."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{path} exists and is not a folder")
    parent = path
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{path}: {parent} is a file, so the folder cannot be created")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{path}: {parent} is not writable")
    return path


def clear_run_folder(path: Path, names: Iterable[str]) -> None:
    """Remove the files a run writes (``names``, relative to ``path``) left by an earlier run."""
    for n in names:
        p = Path(path) / n
        if p.is_file():
            p.unlink()
