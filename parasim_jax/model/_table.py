"""Smooth 1-D lookup tables (cubic splines) that are safe for adaptive ODE stepping.

A step-size controller stalls on kinks, so tables are C2 cubic splines with zero end
slopes ("clamped") and are held constant outside their range, which keeps them C1 everywhere.
Optional mirror symmetry builds even (C_d vs alpha_T) or odd (C_m vs alpha) tables from
one-sided data, which also gives the even table a zero slope at the origin: this is what
keeps derivatives of the drag finite at alpha_T = 0.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._checks import check_increasing, is_concrete
from .._types import Array, ArrayLike, Float


def _clamped_spline_system(x, y, xp):
    """The tridiagonal system of a cubic spline with zero end slopes, in array module ``xp``."""
    n = x.shape[0]
    h = xp.diff(x)
    slope = xp.diff(y, axis=0) / h.reshape((-1,) + (1,) * (y.ndim - 1))
    i = np.arange(1, n - 1)
    A = xp.zeros((n, n), dtype=x.dtype)
    rhs = xp.concatenate([6 * slope[:1], 6 * (slope[1:] - slope[:-1]), -6 * slope[-1:]], axis=0)
    if xp is np:
        A[0, 0], A[0, 1] = 2 * h[0], h[0]
        A[n - 1, n - 2], A[n - 1, n - 1] = h[-1], 2 * h[-1]
        A[i, i - 1], A[i, i], A[i, i + 1] = h[:-1], 2 * (h[:-1] + h[1:]), h[1:]
    else:
        A = A.at[0, 0].set(2 * h[0]).at[0, 1].set(h[0])
        A = A.at[n - 1, n - 2].set(h[-1]).at[n - 1, n - 1].set(2 * h[-1])
        A = A.at[i, i - 1].set(h[:-1]).at[i, i].set(2 * (h[:-1] + h[1:])).at[i, i + 1].set(h[1:])
    return A, rhs


def _clamped_spline_second_derivatives(x, y) -> Array:
    """Second derivatives M of the cubic spline through (x, y) with zero end slopes.

    A dense solve (tables are small). Concrete tables are solved in NumPy (no JAX dispatch or
    compilation at construction); traced ones in JAX, so coefficients stay differentiable with
    respect to the table values inside a transformed function.
    """
    xp = np if is_concrete((x, y)) else jnp
    x, y = xp.asarray(x), xp.asarray(y)
    A, rhs = _clamped_spline_system(x, y, xp)
    flat = rhs.reshape(x.shape[0], -1)
    return xp.linalg.solve(A, flat).reshape(y.shape)


class Table1D(eqx.Module):
    """A C2 cubic-spline table ``y(x)`` with zero end slopes, constant outside its range.

    Attributes:
        x: strictly increasing breakpoints, shape ``(n,)``, n >= 2.
        y: values, shape ``(n,)`` or ``(n, k)`` for vector tables (e.g. 3 wind components).
        m: spline second derivatives at the breakpoints (computed at construction).
        inverse_spacing: ``1 / (x[1] - x[0])`` when :meth:`from_points` found the breakpoints
            equally spaced (to 1e-9 of the spacing), else ``None`` (static). It lets a lookup
            compute its interval instead of comparing the query with every breakpoint (a
            flight's wind table has one breakpoint per sample); the interval found is the same.

    Build with :meth:`from_points`, which also validates the breakpoints.
    """

    x: Float[Array, " n"]
    y: Float[Array, " n *k"]
    m: Float[Array, " n *k"]
    inverse_spacing: float | None = eqx.field(static=True, default=None)

    @classmethod
    def from_points(
        cls,
        x: ArrayLike,
        y: ArrayLike,
        symmetry: Literal["none", "even", "odd"] = "none",
        name: str = "table",
    ) -> "Table1D":
        """Build a table from breakpoints and values.

        Args:
            x: breakpoints, strictly increasing (no duplicates).
            y: values at the breakpoints, ``(n,)`` or ``(n, k)``.
            symmetry: ``"even"`` or ``"odd"`` mirrors one-sided data (``x[0]`` must be 0)
                about the origin, so ``y(-x) = y(x)`` or ``y(-x) = -y(x)``.
            name: used in error messages.

        Raises:
            ValueError: fewer than 2 points, unsorted or duplicate breakpoints, non-finite
                values, mismatched lengths, or symmetric data not starting at 0 (odd: y(0) != 0).
        """
        xp = np if is_concrete((x, y)) else jnp
        x = xp.asarray(x, dtype=float)
        y = xp.asarray(y, dtype=float)
        if x.ndim != 1 or x.shape[0] < 2:
            raise ValueError(f"{name}: breakpoints must be 1-D with at least 2 points, got shape {x.shape}")
        if y.shape[0] != x.shape[0] or y.ndim > 2:
            raise ValueError(f"{name}: values have shape {y.shape}, expected ({x.shape[0]},) or ({x.shape[0]}, k)")
        check_increasing(f"{name} breakpoints", x)
        if is_concrete(y) and not np.all(np.isfinite(np.asarray(y))):
            raise ValueError(f"{name}: values contain NaN or inf")
        if symmetry != "none":
            if is_concrete(x) and float(x[0]) != 0.0:
                raise ValueError(f"{name}: {symmetry} symmetry needs the first breakpoint at 0, got {float(x[0])}")
            if symmetry == "odd":
                if is_concrete(y) and np.any(np.asarray(y[0]) != 0.0):
                    raise ValueError(f"{name}: an odd table must be 0 at x = 0, got {np.asarray(y[0])}")
                y_m = -y[:0:-1]
            elif symmetry == "even":
                y_m = y[:0:-1]
            else:
                raise ValueError(f"{name}: symmetry must be 'none', 'even' or 'odd', got {symmetry!r}")
            x = xp.concatenate([-x[:0:-1], x])
            y = xp.concatenate([y_m, y])
        m = _clamped_spline_second_derivatives(x, y)
        inverse_spacing = None
        if is_concrete(x) and x.shape[0] > 3:
            h = np.diff(np.asarray(x))
            if np.all(np.abs(h - h[0]) <= 1e-9 * h[0]):
                inverse_spacing = float(1.0 / h[0])
        return cls(x=jnp.asarray(x), y=jnp.asarray(y), m=jnp.asarray(m), inverse_spacing=inverse_spacing)

    def _interval(self, xc: Array) -> Array:
        """Index ``i`` of the interval ``[x_i, x_{i+1}]`` of a clipped query: the number of
        interior breakpoints ``<= xc``."""
        x = self.x
        n = x.shape[0]
        if self.inverse_spacing is None:
            # counting the interior breakpoints passed: cheaper than searchsorted on CPU
            return jnp.sum(xc >= x[1:-1]).astype(jnp.int32)
        # equal spacing: the quotient is within one interval of the answer; one comparison
        # either side makes it exact (the same interval as counting)
        i = jnp.clip(jnp.floor((xc - x[0]) * self.inverse_spacing).astype(jnp.int32), 0, n - 2)
        i = jnp.where((i < n - 2) & (xc >= x[jnp.minimum(i + 1, n - 1)]), i + 1, i)
        return jnp.where((i > 0) & (xc < x[i]), i - 1, i)

    def __call__(self, xq: ArrayLike) -> Array:
        """Evaluate at a scalar ``xq`` (vmap for arrays). Returns ``()`` or ``(k,)``."""
        x, y, m = self.x, self.y, self.m
        xq = jnp.clip(xq, x[0], x[-1])
        i = self._interval(xq)
        x0, x1 = x[i], x[i + 1]
        h = x1 - x0
        t = (xq - x0) / h
        s = 1.0 - t
        return s * y[i] + t * y[i + 1] + (h * h / 6.0) * ((s**3 - s) * m[i] + (t**3 - t) * m[i + 1])

    def derivative(self, xq: ArrayLike) -> Array:
        """dy/dx at a scalar ``xq`` (zero outside the range)."""
        x, y, m = self.x, self.y, self.m
        inside = (xq >= x[0]) & (xq <= x[-1])
        xc = jnp.clip(xq, x[0], x[-1])
        i = self._interval(xc)
        h = x[i + 1] - x[i]
        t = (xc - x[i]) / h
        s = 1.0 - t
        d = (y[i + 1] - y[i]) / h + h / 6.0 * (-(3 * s**2 - 1) * m[i] + (3 * t**2 - 1) * m[i + 1])
        return jnp.where(inside, d, jnp.zeros_like(d))
