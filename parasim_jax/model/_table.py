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
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import check_increasing, is_concrete
from .._types import Array, ArrayLike, Float


def _clamped_spline_system(x, y, xp):
    """The tridiagonal system of a cubic spline with zero end slopes, in array module ``xp``.

    Returns ``(lower, diag, upper, rhs)``: the sub-, main and super-diagonals, each of length
    ``n`` (``lower[0] = upper[-1] = 0``), and the right-hand side ``(n,)`` or ``(n, k)``. Row
    ``i`` reads ``lower[i] M[i-1] + diag[i] M[i] + upper[i] M[i+1] = rhs[i]``.
    """
    h = xp.diff(x)
    slope = xp.diff(y, axis=0) / h.reshape((-1,) + (1,) * (y.ndim - 1))
    zero = xp.zeros((1,), dtype=h.dtype)
    lower = xp.concatenate([zero, h])
    upper = xp.concatenate([h, zero])
    diag = 2 * xp.concatenate([h[:1], h[:-1] + h[1:], h[-1:]])
    rhs = xp.concatenate([6 * slope[:1], 6 * (slope[1:] - slope[:-1]), -6 * slope[-1:]], axis=0)
    return lower, diag, upper, rhs


def _clamped_spline_second_derivatives(x, y) -> Array:
    """Second derivatives M of the cubic spline through (x, y) with zero end slopes.

    The system is tridiagonal and strictly diagonally dominant (``|diag_i| = 2 (h_{i-1} + h_i)``
    against off-diagonals summing to ``h_{i-1} + h_i``), so it is solved in O(n) without
    pivoting. Concrete tables are solved in NumPy/SciPy (``scipy.linalg.solve_banded``: no
    JAX dispatch or compilation at construction); traced ones with
    ``jax.lax.linalg.tridiagonal_solve``, which JAX differentiates (forward and reverse mode,
    checked in jax 0.10.2 by ``tests/test_table_banded.py``), so coefficients stay
    differentiable with respect to the table values inside a transformed function.
    """
    concrete = is_concrete((x, y))
    xp = np if concrete else jnp
    x, y = xp.asarray(x), xp.asarray(y)
    lower, diag, upper, rhs = _clamped_spline_system(x, y, xp)
    flat = rhs.reshape(x.shape[0], -1)
    if concrete:
        from scipy.linalg import solve_banded

        bands = np.stack([np.roll(upper, 1), diag, np.roll(lower, -1)])  # LAPACK band storage
        return solve_banded((1, 1), bands, flat, check_finite=False).reshape(y.shape)
    return jax.lax.linalg.tridiagonal_solve(lower, diag, upper, flat).reshape(y.shape)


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
