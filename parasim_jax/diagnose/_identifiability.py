"""Identifiability from the autodiff residual Jacobian: Fisher information, Cramer-Rao and
coloured-residual (HAC) standard errors, correlations, and the directions the data cannot see.

With whitened residuals ``rho = e / sigma`` (per channel noise sigma) and their Jacobian
``J = d rho / d theta`` (physical units), the Fisher information of Gaussian output-error
noise is ``F = J^T J`` and the Cramer-Rao covariance ``F^{-1}``. Output-error residuals are
rarely white, so the HAC ("sandwich") covariance ``F^{-1} S F^{-1}`` is also given, with
``S`` the Newey-West estimate of the score covariance (Bartlett weights over ``lags``
samples of the per-sample scores ``s_t = J_t^T rho_t``); it reduces to the Cramer-Rao
covariance for white residuals.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from ..estimate._uncertainty import bartlett_meat


@dataclasses.dataclass
class Identifiability:
    """Local identifiability of the parameters at one point.

    Attributes:
        names, units: the parameters (free ones only).
        theta: the point [physical units].
        span: each parameter's bound range (used to scale the eigen-analysis).
        fim: Fisher information ``(p, p)`` [physical units].
        se_crlb: Cramer-Rao standard errors (``inf`` where the information is singular).
        se_hac: coloured-residual (Newey-West) standard errors.
        corr: parameter correlation matrix (from the Cramer-Rao covariance, pseudo-inverse).
        eigenvalues, eigenvectors: of the span-scaled information ``D F D`` (``D`` =
            diag(span)), ascending; the first columns are the combinations the data see
            least (in units of the bound ranges).
        hac_lags: the Newey-West truncation lag [samples].
        cov_hac: the coloured-residual (Newey-West sandwich) covariance ``(p, p)``.
    """

    names: tuple[str, ...]
    units: tuple[str, ...]
    theta: np.ndarray
    span: np.ndarray
    fim: np.ndarray
    se_crlb: np.ndarray
    se_hac: np.ndarray
    corr: np.ndarray
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    hac_lags: int
    cov_hac: np.ndarray | None = None

    def relative_se(self, which: str = "hac") -> np.ndarray:
        """Standard error as a fraction of the bound range (1 = the data say nothing)."""
        return (self.se_hac if which == "hac" else self.se_crlb) / self.span

    def identifiable(self, threshold: float = 0.1) -> np.ndarray:
        """Parameters whose coloured-residual SE is below ``threshold`` of their bound range."""
        return self.relative_se("hac") < threshold

    def unidentifiable_directions(self, n: int = 3, top: int = 3) -> list[dict]:
        """The ``n`` least-informed combinations: eigenvalue, the SE along the direction
        (fraction of the ranges) and its ``top`` largest components."""
        out = []
        for i in range(min(n, len(self.eigenvalues))):
            v = self.eigenvectors[:, i]
            order = np.argsort(-np.abs(v))[:top]
            lam = float(self.eigenvalues[i])
            out.append({
                "eigenvalue": lam,
                "se_fraction_of_range": float(1.0 / math.sqrt(lam)) if lam > 0 else float("inf"),
                "components": {self.names[j]: float(v[j]) for j in order},
            })
        return out

    def strongest_correlations(self, n: int = 5) -> list[tuple[str, str, float]]:
        p = len(self.names)
        pairs = [(self.names[i], self.names[j], float(self.corr[i, j])) for i in range(p) for j in range(i + 1, p)]
        pairs = [x for x in pairs if np.isfinite(x[2])]
        return sorted(pairs, key=lambda x: -abs(x[2]))[:n]

    def summary(self, names: Sequence[str] | None = None) -> str:
        """Plain-words table: value, both standard errors, SE as % of the range."""
        names = list(self.names if names is None else names)
        rows = [f"{'parameter':<24} {'value':>11} {'SE (CRLB)':>11} {'SE (HAC)':>11} {'SE/range':>9}"]
        for n in names:
            i = self.names.index(n)
            rows.append(f"{n:<24} {self.theta[i]:>11.5g} {self.se_crlb[i]:>11.3g} {self.se_hac[i]:>11.3g} "
                        f"{100 * self.se_hac[i] / self.span[i]:>8.1f}%")
        return "\n".join(rows)

    def to_dict(self) -> dict:
        def fin(x):
            return [float(v) if np.isfinite(v) else None for v in np.ravel(x)]

        return {
            "names": list(self.names),
            "units": list(self.units),
            "theta": fin(self.theta),
            "se_crlb": fin(self.se_crlb),
            "se_hac": fin(self.se_hac),
            "se_fraction_of_range": fin(self.relative_se("hac")),
            "identifiable": [bool(v) for v in self.identifiable()],
            "hac_lags": self.hac_lags,
            "strongest_correlations": [{"a": a, "b": b, "corr": c} for a, b, c in self.strongest_correlations(8)],
            "unidentifiable_directions": self.unidentifiable_directions(),
            "correlation": [fin(row) for row in self.corr],
        }


def newey_west_lags(n: int) -> int:
    """The usual automatic truncation ``floor(4 (n / 100)^(2/9))``."""
    return int(math.floor(4.0 * (n / 100.0) ** (2.0 / 9.0)))


def _pinv_sym(A: np.ndarray, rcond: float = 1e-12) -> np.ndarray:
    w, V = np.linalg.eigh(A)
    keep = w > rcond * max(float(np.max(w)), 1e-300)
    winv = np.where(keep, 1.0 / np.where(keep, w, 1.0), 0.0)
    return (V * winv) @ V.T


def identifiability(
    J: np.ndarray,
    rho: np.ndarray,
    n_samples: int,
    names: Sequence[str],
    units: Sequence[str],
    theta: np.ndarray,
    span: np.ndarray,
    *,
    hac_lags: int | None = None,
    rcond: float = 1e-12,
) -> Identifiability:
    """Identifiability from whitened residuals and their Jacobian.

    Args:
        J: ``(n k, p)`` Jacobian of the whitened residuals (rows sample-major: sample t,
            channel c at ``t k + c``) [1 / physical unit].
        rho: ``(n k,)`` whitened residuals at ``theta``.
        n_samples: n (so that rows can be grouped per sample for the HAC estimate).
        names, units, theta, span: the parameters, their values and bound ranges.
        hac_lags: Newey-West lag (default :func:`newey_west_lags`).
        rcond: relative eigenvalue cut-off of the pseudo-inverse; an information matrix
            that is singular in some direction gives ``inf`` standard errors for the
            parameters that direction involves.
    """
    J = np.asarray(J, dtype=float)
    rho = np.asarray(rho, dtype=float)
    p = J.shape[1]
    span = np.asarray(span, dtype=float)
    F = J.T @ J
    D = np.diag(span)
    Fs = D @ F @ D  # information per unit of bound range: comparable across parameters
    w, V = np.linalg.eigh(Fs)
    order = np.argsort(w)
    w, V = w[order], V[:, order]
    keep = w > rcond * max(float(np.max(w)), 1e-300)
    cov_s = (V[:, keep] / w[keep]) @ V[:, keep].T
    cov = D @ cov_s @ D
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    # a direction the data cannot see at all (cut off) makes the parameters in it unbounded
    if not np.all(keep):
        involved = np.any(np.abs(V[:, ~keep]) > 1e-3, axis=1)
        se = np.where(involved, np.inf, se)

    k = J.shape[0] // n_samples
    L = newey_west_lags(n_samples) if hac_lags is None else int(hac_lags)
    s = (J * rho[:, None]).reshape(n_samples, k, p).sum(axis=1)  # per-sample scores
    S = bartlett_meat(s, L)
    # the sandwich uses the same pseudo-inverse; S from white residuals ~ F in expectation
    cov_hac = cov @ S @ cov
    se_hac = np.sqrt(np.maximum(np.diag(cov_hac), 0.0))
    se_hac = np.where(np.isinf(se), np.inf, se_hac)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.sqrt(np.diag(cov))
        corr = cov / np.outer(d, d)
    return Identifiability(
        names=tuple(names), units=tuple(units), theta=np.asarray(theta, dtype=float), span=span, fim=F,
        se_crlb=se, se_hac=se_hac, corr=corr, eigenvalues=w, eigenvectors=V, hac_lags=L, cov_hac=cov_hac,
    )
