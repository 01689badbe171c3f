"""Helpers for the three error tiers (see DESIGN.md, "Style").

* structural mistakes -> ``ValueError`` at trace time;
* values that are concrete (known outside ``jit``) -> ``ValueError`` at once, naming the value;
* values that are traced -> ``eqx.error_if`` inside the compiled program.
"""

from __future__ import annotations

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
