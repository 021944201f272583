"""Heat and wave kernel signatures (paper eqs. 3-4).

Both are computed from the Laplace-Beltrami eigenpairs only. The spectrum is
first scaled to unit surface area (``lambda * area``), so that the time and
energy ranges, which follow the rules of their authors, are chosen the same way
for a shape and a scaled copy; each descriptor function is then divided by its
mass-weighted norm, which removes the remaining dependence on size. Descriptors
are therefore invariant to rigid motions and to uniform scaling.
"""

from __future__ import annotations

import numpy as np


def _unit_area_spectrum(evals: np.ndarray, mass: np.ndarray) -> np.ndarray:
    return np.asarray(evals, dtype=np.float64) * float(mass.sum())


def hks(evals: np.ndarray, evecs: np.ndarray, mass: np.ndarray, n: int) -> np.ndarray:
    """Heat kernel signature ``h_t(x) = sum_i exp(-lambda_i t) phi_i(x)^2`` at ``n`` times.

    Times are log-spaced between ``4 ln 10 / lambda_max`` and ``4 ln 10 / lambda_1``
    (Sun et al. 2009) of the unit-area spectrum.
    """
    if n == 0:
        return np.empty((evecs.shape[0], 0))
    lam = _unit_area_spectrum(evals, mass)
    pos = lam[lam > 1e-10]
    t = np.geomspace(4 * np.log(10) / pos.max(), 4 * np.log(10) / pos.min(), n)
    phi2 = evecs**2 * float(mass.sum())  # unit-area normalisation of the eigenvectors
    return _normalise(phi2 @ np.exp(-np.outer(lam, t)), mass)


def wks(evals: np.ndarray, evecs: np.ndarray, mass: np.ndarray, n: int, variance: float = 6.0) -> np.ndarray:
    """Wave kernel signature ``s_e(x) = sum_i f_e(lambda_i)^2 phi_i(x)^2`` at ``n`` energies.

    ``f_e(lambda) = exp(-(e - log lambda)^2 / (2 sigma^2))`` with energies ``e`` evenly
    spaced in log-eigenvalue and ``sigma = variance * step`` (Aubry et al. 2011); each
    energy band is divided by ``sum_i f_e(lambda_i)^2``.
    """
    if n == 0:
        return np.empty((evecs.shape[0], 0))
    lam = _unit_area_spectrum(evals, mass)
    keep = lam > 1e-10
    log_lam = np.log(lam[keep])
    lo, hi = log_lam.min(), log_lam.max()
    sigma = variance * (hi - lo) / n
    e = np.linspace(lo + 2 * sigma, hi - 2 * sigma, n) if hi - lo > 4 * sigma else np.linspace(lo, hi, n)
    coef = np.exp(-((e[None, :] - log_lam[:, None]) ** 2) / (2 * sigma**2))  # (k, n) = f_e(lambda)^2
    phi2 = evecs[:, keep] ** 2 * float(mass.sum())
    desc = (phi2 @ coef) / coef.sum(axis=0)
    return _normalise(desc, mass)


def _normalise(desc: np.ndarray, mass: np.ndarray) -> np.ndarray:
    norms = np.sqrt((mass[:, None] * desc**2).sum(axis=0) / mass.sum())
    return desc / np.where(norms > 0, norms, 1.0)


def signatures(evals, evecs, mass, n_hks: int = 50, n_wks: int = 50, n_eigen: int | None = None, wks_variance: float = 6.0):
    """HKS and WKS side by side, ``(n, n_hks + n_wks)``, from the first ``n_eigen`` eigenpairs."""
    k = len(evals) if n_eigen is None else min(n_eigen, len(evals))
    ev, ph = evals[:k], evecs[:, :k]
    return np.hstack([hks(ev, ph, mass, n_hks), wks(ev, ph, mass, n_wks, wks_variance)])
