"""A persistent compilation cache, switched on when parasim_jax is imported.

JAX compiles each program (a jitted function for one set of shapes and static settings)
with XLA, and forgets it when the process ends. The paper's SPSA study spends seconds of
every run compiling the same few programs again. JAX's *persistent* compilation cache writes
each compiled program to a folder and loads it in later processes; parasim_jax turns it on by
default, at ``import parasim_jax`` (an import-time side effect, like the x64 and XLA flag
settings of :mod:`parasim_jax`), so that every CLI (``python -m parasim_jax.run``, ``.diagnose``,
``.compare`` ...), notebook and script gets it without doing anything. It is done at import
rather than in each CLI because notebooks and scripts have no CLI entry point, and JAX reads
the setting when it first compiles, which must come after it is set.

Where (:func:`cache_dir_from_env`):

* ``PARASIM_JAX_CACHE`` unset (or ``1``, ``on``): ``$XDG_CACHE_HOME/parasim_jax/jax/<machine>``,
  or ``~/.cache/parasim_jax/jax/<machine>`` when ``XDG_CACHE_HOME`` is unset. ``<machine>``
  names the CPU (architecture and a hash of its feature flags): XLA's CPU programs are built
  for the CPU they were compiled on, and JAX's cache key does not include its features, so a
  home folder shared between machines keeps one cache per kind of machine.
* ``PARASIM_JAX_CACHE=/some/folder``: that folder, as given.
* ``PARASIM_JAX_CACHE=0`` (or ``off``, ``false``, ``no``, ``none``, empty): no cache is set
  up by parasim_jax.

A cache the user set up for JAX (``JAX_COMPILATION_CACHE_DIR``, or
``jax.config.update("jax_compilation_cache_dir", ...)`` before importing parasim_jax) is left as
it is, unless ``PARASIM_JAX_CACHE`` names a folder. Settings (each only where the user has not
set it through JAX's environment variable):

* ``jax_persistent_cache_min_compile_time_secs = 0``: every program is written. JAX's default
  (1 s) keeps only the largest: in the study, 85 of 88 programs compile in under 1 s and add
  up to about 4.5 s on this project's 2-core machine, while loading a small one back takes
  about 10 ms. The entries are small (about 1 MB for the whole study).
* ``jax_persistent_cache_min_entry_size_bytes = -1``: no size floor (JAX's 0 lets it pick one
  for the file system).
* The folder is kept under ``PARASIM_JAX_CACHE_MAX_MB`` (default 1024): at import, if it holds
  more, the oldest entries are deleted until it holds half. (JAX's own eviction needs the
  optional ``filelock`` package.)

A program holding a host callback (``jax.debug.print``, ``eqx.error_if``'s raising mode) is
never written by JAX; parasim_jax's own programs hold none (see :mod:`parasim_jax._checks`).
The cache is trusted code: do not point it at a folder others can write to. Deleting the
folder is always safe; it is filled again on the next runs.
"""

from __future__ import annotations

import hashlib
import os
import platform
from pathlib import Path

#: values of ``PARASIM_JAX_CACHE`` that switch the cache off
OFF = ("0", "off", "false", "no", "none", "")
#: values that mean the default folder
ON = ("1", "on", "true", "yes")
DEFAULT_MAX_MB = 1024

_state = {"dir": None, "why": "not configured yet"}


def machine_tag() -> str:
    """``<arch>-<8 hex>``: the CPU architecture and a hash of its feature flags (Linux:
    ``/proc/cpuinfo``; elsewhere ``platform.processor()``)."""
    flags = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    flags = line.split(":", 1)[-1].strip()
                    break
    except OSError:
        pass
    flags = flags or platform.processor() or ""
    return f"{platform.machine() or 'unknown'}-{hashlib.sha256(flags.encode()).hexdigest()[:8]}"


def default_cache_dir(environ=os.environ) -> Path:
    """``$XDG_CACHE_HOME/parasim_jax/jax/<machine>`` (``~/.cache`` when unset or relative)."""
    base = environ.get("XDG_CACHE_HOME", "")
    root = Path(base) if base and os.path.isabs(base) else Path.home() / ".cache"
    return root / "parasim_jax" / "jax" / machine_tag()


def cache_dir_from_env(environ=os.environ) -> Path | None:
    """The folder ``PARASIM_JAX_CACHE`` asks for (see the module docstring), or ``None`` for off."""
    value = environ.get("PARASIM_JAX_CACHE")
    if value is None or value.strip().lower() in ON:
        return default_cache_dir(environ)
    if value.strip().lower() in OFF:
        return None
    return Path(value).expanduser()


def _prune(folder: Path, max_bytes: int) -> int:
    """Delete the oldest files of ``folder`` (by modification time) until it holds at most
    half of ``max_bytes``, if it holds more than ``max_bytes``. Returns the files deleted."""
    try:
        entries = [(e.stat().st_mtime, e.stat().st_size, e.path) for e in os.scandir(folder) if e.is_file()]
    except OSError:
        return 0
    total = sum(size for _, size, _ in entries)
    if total <= max_bytes:
        return 0
    deleted = 0
    for _, size, path in sorted(entries):
        if total <= max_bytes // 2:
            break
        try:
            os.remove(path)
        except OSError:
            continue
        total -= size
        deleted += 1
    return deleted


def configure(environ=os.environ) -> Path | None:
    """Set JAX's persistent compilation cache as the module docstring says (called at import).

    Returns the folder in use, or ``None`` when parasim_jax set none (off, or the user's own
    JAX cache is left in place: :func:`cache_dir` then names it).
    """
    import jax

    wanted = cache_dir_from_env(environ)
    explicit = environ.get("PARASIM_JAX_CACHE", "").strip().lower() not in ON + OFF
    if wanted is None:
        _state.update(dir=None, why="PARASIM_JAX_CACHE switched it off")
        return None
    if jax.config.jax_compilation_cache_dir is not None and not explicit:
        _state.update(dir=None, why=f"left to the JAX cache set by the user at {jax.config.jax_compilation_cache_dir}")
        return None
    try:
        wanted.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # a read-only home: run without a cache rather than fail
        _state.update(dir=None, why=f"could not create {wanted}: {e}")
        return None
    try:
        max_mb = float(environ.get("PARASIM_JAX_CACHE_MAX_MB", DEFAULT_MAX_MB))
    except ValueError:
        max_mb = DEFAULT_MAX_MB
    if max_mb > 0:
        _prune(wanted, int(max_mb * 2**20))
    jax.config.update("jax_compilation_cache_dir", str(wanted))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES" not in environ:
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    _state.update(dir=wanted, why="set by parasim_jax")
    return wanted


def cache_dir() -> Path | None:
    """The persistent compilation cache folder JAX uses now (``None``: no cache)."""
    import jax

    d = jax.config.jax_compilation_cache_dir
    return Path(d) if d else None


def cache_status() -> str:
    """One line: which folder, and who set it (for logs and reports)."""
    d = cache_dir()
    return f"{d} ({_state['why']})" if d else f"off ({_state['why']})"
