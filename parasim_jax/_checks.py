"""Helpers for the three error tiers (see DESIGN.md, "Style").

* structural mistakes -> ``ValueError`` at trace time;
* values that are concrete (known outside ``jit``) -> ``ValueError`` at once, naming the value;
* values that are traced -> ``eqx.error_if`` inside the compiled program.

``eqx.error_if`` raises through a host callback, and JAX's persistent compilation cache
(:mod:`parasim_jax._cache`) never stores a program holding one. So parasim_jax's own compiled
programs carry none: :func:`parasim_jax.simulate` checks concrete inputs in Python before its
jitted solve (and adds ``error_if`` only where its caller passes traced inputs, i.e. inside
the caller's own ``jit``/``vmap``); a :class:`~parasim_jax.PEMCost` checks its fixed inputs
once when it is built and reports a bad traced input through the trajectory status (cost
``+inf``); :func:`library_checks_as_nan` keeps diffrax's own runtime checks, which repeat
ours, from adding callbacks; :func:`all_positive` is the callback-free form of
:func:`check_positive` used for those statuses.
"""

from __future__ import annotations

import contextlib
import threading

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(x) -> bool:
    """True when ``x`` holds known values (not a JAX tracer)."""
    leaves = jax.tree_util.tree_leaves(x)
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)


def check_positive(name: str, value, where: str = ""):
    """Raise ``ValueError`` (concrete) or add an ``error_if`` (traced) unless ``value > 0``.

    Returns the value (possibly wrapped by ``eqx.error_if``) so traced checks stay in the graph.
    """
    label = f"{where}.{name}" if where else name
    if is_concrete(value):
        arr = np.asarray(value)
        if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            raise ValueError(f"{label} must be finite and > 0, got {arr.tolist()}")
        return value
    value = jnp.asarray(value)
    return eqx.error_if(value, ~(jnp.isfinite(value) & (value > 0)), f"{label} must be finite and > 0")


def check_increasing(name: str, x, strict: bool = True):
    """Check a 1-D array is (strictly) increasing; concrete -> ValueError naming the first bad index."""
    if is_concrete(x):
        arr = np.asarray(x)
        if arr.ndim != 1:
            raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            bad = int(np.flatnonzero(~np.isfinite(arr))[0])
            raise ValueError(f"{name} contains a non-finite value at index {bad}: {float(arr[bad])}")
        d = np.diff(arr)
        bad = np.flatnonzero(d <= 0) if strict else np.flatnonzero(d < 0)
        if bad.size:
            i = int(bad[0])
            kind = "strictly increasing" if strict else "non-decreasing"
            what = "duplicate" if d[i] == 0 else "decreasing"
            raise ValueError(
                f"{name} must be {kind}: {what} values {float(arr[i])} -> {float(arr[i + 1])} at indices {i}, {i + 1}"
            )
        return x
    x = jnp.asarray(x)
    d = jnp.diff(x)
    bad = jnp.any(d <= 0) if strict else jnp.any(d < 0)
    return eqx.error_if(x, bad | ~jnp.all(jnp.isfinite(x)), f"{name} must be strictly increasing and finite")


def all_positive(*values):
    """A traced boolean: every value is finite and > 0 (no callback; for status codes)."""
    ok = jnp.asarray(True)
    for v in values:
        v = jnp.asarray(v)
        ok = ok & jnp.all(jnp.isfinite(v) & (v > 0))
    return ok


_EQX_LOCK = threading.RLock()


@contextlib.contextmanager
def library_checks_as_nan():
    """While tracing inside this block, equinox's ``error_if`` writes NaN instead of raising.

    For the runtime checks that diffrax adds to every ``diffeqsolve`` (``SaveAt.ts``
    increasing and inside ``[t0, t1]``, the sign of ``dt0``): :func:`parasim_jax.simulate`
    makes the same checks itself before (concrete: ``ValueError``; traced: ``error_if`` in the
    caller's program), but diffrax's copies are host callbacks, which keep a program out of
    the persistent compilation cache. With NaN instead, a violated check (one diffrax added
    that ours do not repeat) makes the solution NaN and the trajectory's status non-zero:
    never a silent wrong answer. Only the mode equinox reads when a check is traced
    (``equinox._errors.EQX_ON_ERROR``, a private global) is changed, only while tracing, under a
    lock, and only from the default ``"raise"``: a user's ``EQX_ON_ERROR=nan/off/breakpoint``
    is left alone. (A check traced by another thread at the same moment would also get NaN.)
    """
    try:
        from equinox import _errors
    except ImportError:  # pragma: no cover - another equinox: its checks stay callbacks
        yield
        return
    with _EQX_LOCK:
        before = getattr(_errors, "EQX_ON_ERROR", None)
        if before != "raise":
            yield
            return
        _errors.EQX_ON_ERROR = "nan"
        try:
            yield
        finally:
            _errors.EQX_ON_ERROR = before
