"""Central finite differences for the derivative tests."""

import jax.numpy as jnp
import numpy as np


def central_fd(f, x, rel: float = 1e-5) -> np.ndarray:
    """``d f / d x`` by central differences, step ``rel * max(1, |x_i|)``; columns are the
    components of ``x`` (last axis)."""
    cols = []
    for i in range(x.size):
        h = rel * max(1.0, abs(float(x[i])))
        e = np.zeros_like(x)
        e[i] = h
        cols.append((np.asarray(f(jnp.asarray(x + e))) - np.asarray(f(jnp.asarray(x - e)))) / (2 * h))
    return np.stack(cols, axis=-1)
