"""Standard errors of PEM estimates, also inflated for coloured residuals, and bound flags.

At an optimum ``theta`` of ``H = r . r`` (weighted residuals ``r = sqrt(P) e``, Jacobian
``J = dr/dtheta``) the Gauss-Newton covariance is ``s^2 (J^T J)^-1`` with ``s^2 = H / (n - p)``
the reduced chi-squared (``n`` present residuals, ``p`` parameters): exact for white noise
when the weights are ``1 / sigma^2``, and scaled up by ``s^2`` when the fit is worse than
the noise. Residuals of a real flight are rarely white (an unmodelled oscillation, the
correlated errors of differentiated velocities): the **inflated** covariance is the
Newey-West sandwich ``B M B`` with ``B = (J^T J)^-1`` and ``M = sum_c sum_{|l| <= L_c}
(1 - |l| / (L_c + 1)) sum_k g_k g_{k+l}^T`` over each channel's own sample sequence
(``g_k = J_k^T r_k``), with ``L_c`` the first lag at which the channel's residual
autocorrelation falls below ``2 / sqrt(n_c)`` (at most ``n_c / 3``). It reduces to ``B M0 B``
(the heteroscedasticity-robust form) for white residuals. Reports use the inflated SE.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .._types import ArrayLike

#: A normalised distance to a bound below which an estimate is "on its bound".
BOUND_TOLERANCE = 1e-3


def bartlett_meat(g: np.ndarray, lag: int) -> np.ndarray:
    """``sum_{|l| <= lag} (1 - |l| / (lag + 1)) sum_k g_k g_{k+l}^T``: the Newey-West (Bartlett
    kernel) estimate of the covariance of the sum of the scores ``g (m, p)`` (one row per
    sample, in time order); positive semi-definite for any lag."""
    S = g.T @ g
    for lg in range(1, int(lag) + 1):
        G = g[lg:].T @ g[:-lg]
        S = S + (1.0 - lg / (lag + 1.0)) * (G + G.T)
    return S


def _acf_lag(x: np.ndarray) -> int:
    n = x.shape[0]
    if n < 8:
        return 0
    x = x - x.mean()
    v = float(x @ x)
    if v <= 0:
        return 0
    f = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n] / v
    below = np.flatnonzero(np.abs(acf[1:]) < 2.0 / math.sqrt(n))
    lag = int(below[0]) if below.size else n
    return min(lag, n // 3)


@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """Standard errors of an estimate (physical units).

    Attributes:
        names, units: the parameters.
        theta: the estimate; lower, upper: the box.
        se: Gauss-Newton SE scaled by the reduced chi-squared (white residuals).
        se_inflated: Newey-West SE (coloured residuals); what reports show.
        correlation: ``(p, p)`` correlation matrix (from the inflated covariance).
        reduced_chi2: ``H / (n - p)``; n_residuals, n_params.
        lags: the Newey-West lag of each channel.
        at_bound: names of the estimates on a bound of their box (within 1e-3 of its span):
            their SE means little; widen the box or fix the parameter.
    """

    names: tuple
    units: tuple
    theta: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    se: np.ndarray
    se_inflated: np.ndarray
    correlation: np.ndarray
    reduced_chi2: float
    n_residuals: int
    n_params: int
    lags: dict
    at_bound: tuple

    def __getitem__(self, name: str) -> tuple[float, float]:
        """``(value, inflated SE)`` of one parameter."""
        i = self.names.index(name)
        return float(self.theta[i]), float(self.se_inflated[i])

    def to_dict(self) -> dict:
        return {
            "parameters": {n: {"value": float(v), "se": float(s), "se_white": float(w), "unit": u,
                               "lower": float(lo), "upper": float(hi), "at_bound": n in self.at_bound}
                           for n, u, v, s, w, lo, hi in zip(self.names, self.units, self.theta, self.se_inflated,
                                                            self.se, self.lower, self.upper)},
            "reduced_chi2": self.reduced_chi2, "n_residuals": self.n_residuals, "n_params": self.n_params,
            "newey_west_lags": self.lags,
            "se_rule": "Newey-West (Bartlett) sandwich per channel; se_white = sqrt(reduced chi2) x Gauss-Newton",
        }

    def table(self) -> str:
        rows = [f"{'parameter':<14} {'value':>12} {'SE':>10} {'SE (white)':>11}  note"]
        for n, u, v, s, w in zip(self.names, self.units, self.theta, self.se_inflated, self.se):
            note = "ON ITS BOUND" if n in self.at_bound else ""
            rows.append(f"{n:<14} {v:>12.5g} {s:>10.3g} {w:>11.3g}  {u} {note}".rstrip())
        rows.append(f"reduced chi-squared {self.reduced_chi2:.3g} over {self.n_residuals} residuals, {self.n_params} parameters")
        return "\n".join(rows)


def parameter_uncertainty(cost, theta) -> Uncertainty:
    """Standard errors of the estimate ``theta`` of a :class:`~parasim_jax.PEMCost`.

    Args:
        cost: the PEM cost (its weights should be ``1 / sigma^2``, e.g. ``weights="noise"``,
            for ``reduced_chi2`` to be the misfit in units of the noise).
        theta: the estimate (physical units), normally a fitted optimum.

    Raises:
        ValueError: the simulation fails at ``theta``, or fewer residuals than parameters.
    """
    theta = np.asarray(theta, dtype=float)
    r, J = cost.residual_jacobian(theta)
    r, J = np.asarray(r), np.asarray(J)
    if not np.all(np.isfinite(r)):
        raise ValueError("the simulation fails at theta: no standard errors")
    space = cost.space
    k = len(cost.channels)
    mask = np.asarray(cost.mask, dtype=float) if getattr(cost, "mask", None) is not None else np.ones((r.size // k, k))
    present = mask.ravel() > 0
    n, p = int(present.sum()), J.shape[1]
    if n <= p:
        raise ValueError(f"{n} residuals for {p} parameters: no standard errors")
    H = float(r[present] @ r[present])
    s2 = H / (n - p)
    JtJ = J[present].T @ J[present]
    B = np.linalg.pinv(JtJ, rcond=1e-12)
    se_white = np.sqrt(np.maximum(np.diag(B) * s2, 0.0))
    R = r.reshape(-1, k)
    JJ = J.reshape(R.shape[0], k, p)
    M = np.zeros((p, p))
    lags = {}
    for c, name in enumerate(cost.channels):
        rows = np.flatnonzero(mask[:, c] > 0)
        rc = R[rows, c]
        g = JJ[rows, c, :] * rc[:, None]
        L = _acf_lag(rc)
        lags[name] = L
        M += bartlett_meat(g, L)
    cov = B @ M @ B * (n / (n - p))
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    lo, hi = np.asarray(space.lower, dtype=float), np.asarray(space.upper, dtype=float)
    at_bound = tuple(nm for nm, a in zip(space.names, active_mask(theta, lo, hi)) if a != 0)
    return Uncertainty(names=tuple(space.names), units=tuple(space.units), theta=theta, lower=lo, upper=hi, se=se_white,
                       se_inflated=se, correlation=corr, reduced_chi2=s2, n_residuals=n, n_params=p, lags=lags,
                       at_bound=at_bound)


def _check_bound_tol(bound_tol) -> float:
    t = float(bound_tol)
    if not (math.isfinite(t) and 0 <= t < 0.5):
        raise ValueError(f"bound_tol must be a fraction of the box width in [0, 0.5), got {bound_tol!r}")
    return t


def active_mask(z: ArrayLike, lower: ArrayLike, upper: ArrayLike, bound_tol: float = BOUND_TOLERANCE) -> np.ndarray:
    """Which parameters lie on a bound, as scipy's ``least_squares(...).active_mask``.

    Args:
        z, lower, upper: points and their box (broadcast together) [normalised units].
        bound_tol: a parameter within ``bound_tol (upper - lower)`` of a bound is on it
            (default :data:`BOUND_TOLERANCE`, 1e-3 of the box). The one bound rule of the
            library: the fits' ``FitResult.active_mask``, the uncertainty report's
            ``at_bound`` and the diagnosis's bound list all use it.

    Returns:
        int array of ``z``'s shape: ``-1`` on the lower bound, ``+1`` on the upper, ``0``
        free; ``0`` for a frozen parameter (``lower == upper``).
    """
    z, lower, upper = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (z, lower, upper)))
    tol = _check_bound_tol(bound_tol) * (upper - lower)
    span = upper > lower
    return np.where(span & (z - lower <= tol), -1, np.where(span & (upper - z <= tol), 1, 0)).astype(np.int32)


def effective_cd(system, values: dict, covariance: dict | None = None) -> tuple[float, float | None]:
    """``C_d,eff = theta_1 + theta_2 C_d*(0)`` (Eqn 16 at zero angle of attack) and its SE.

    Args:
        system: the :class:`~parasim_jax.ParachuteSystem` (its ``C_d*(0)``).
        values: ``{"cd_offset": ..., "cd_scale": ...}`` (missing: 0 and 1, the unmodified model).
        covariance: optional ``{(a, b): cov}`` over those names (missing entries: 0).
    """
    cd0 = float(np.asarray(system.cd_table(0.0)))
    off, scale = float(values.get("cd_offset", 0.0)), float(values.get("cd_scale", 1.0))
    value = off + scale * cd0
    if covariance is None:
        return value, None
    grad = {"cd_offset": 1.0, "cd_scale": cd0}
    var = sum(grad[a] * grad[b] * covariance.get((a, b), 0.0) for a in grad for b in grad)
    return value, math.sqrt(max(var, 0.0))
