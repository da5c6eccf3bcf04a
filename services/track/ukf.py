"""Unscented Kalman filter vectorised over the sigma points: filterpy's ``UnscentedKalmanFilter`` with
``MerweScaledSigmaPoints``, the same math without its per-sigma-point Python loops
(docs/servo-and-tracker.md, section "Tracker model").

With n = dim_x and λ = α²(n + κ) − n (Van der Merwe's scaled sigma points)::

    weights       Wm₀ = λ/(n+λ),   Wc₀ = Wm₀ + 1 − α² + β,   Wmᵢ = Wcᵢ = 1/(2(n+λ))   (i = 1 … 2n)
    sigma points  U upper triangular, UᵀU = (n+λ)·P (scipy's cholesky: LAPACK potrf, upper);
                  χ₀ = x,  χᵢ = x + Uᵢ,  χₙ₊ᵢ = x − Uᵢ   (Uᵢ the i-th row of U)
    predict       Yᵢ = f(χᵢ, Δt);   x⁻ = Σ Wmᵢ Yᵢ;   P⁻ = Σ Wcᵢ (Yᵢ − x⁻)(Yᵢ − x⁻)ᵀ + Q
    update        χ = sigma points of (x⁻, P⁻);   Zᵢ = h(χᵢ);   ẑ = Σ Wmᵢ Zᵢ
                  S = Σ Wcᵢ (Zᵢ − ẑ)(Zᵢ − ẑ)ᵀ + R;   Pxz = Σ Wcᵢ (χᵢ − x⁻)(Zᵢ − ẑ)ᵀ
                  K = Pxz·S⁻¹;   x = x⁻ + K(z − ẑ);   P = P⁻ − K·S·Kᵀ

``fx(X, dt)`` and ``hx(X)`` take all 2n+1 sigma points at once, one per *column* of X (n, 2n+1), and
return one column per point (a function written for one state vector s works unchanged).

As in filterpy, the update uses the sigma points ``predict`` drew from (x⁻, P⁻); unlike filterpy, they are
drawn afresh once ``x`` has been reassigned (a re-initialisation, or an update). The sums are filterpy's
matrix products in filterpy's order, so predict-then-update gives filterpy's x and P bit for bit on the same
numpy/BLAS.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.linalg.lapack import dpotrf


class UnscentedFilter:
    """UKF with Van der Merwe's scaled sigma points (α, β, κ); ``x`` (n,), ``P``, ``Q`` (n, n), ``R`` (m, m)
    are plain attributes, set them as with filterpy's. See the module docstring for the math."""

    def __init__(self, dim_x: int, dim_z: int, fx: Callable[[np.ndarray, float], np.ndarray],
                 hx: Callable[[np.ndarray], np.ndarray], alpha: float, beta: float, kappa: float = 0.0) -> None:
        n = self.n = int(dim_x)
        self.fx, self.hx = fx, hx
        self.x = np.zeros(n)
        self.P, self.Q, self.R = np.eye(n), np.eye(n), np.eye(int(dim_z))
        lam = alpha ** 2 * (n + kappa) - n
        self._scale = lam + n
        self.Wm = np.full(2 * n + 1, 0.5 / (n + lam))
        self.Wc = self.Wm.copy()
        self.Wm[0] = lam / (n + lam)
        self.Wc[0] = lam / (n + lam) + (1 - alpha ** 2 + beta)
        self._wc = self.Wc[:, None]
        self._spread = np.vstack((np.zeros(n), np.eye(n), -np.eye(n)))   # χ = x + spread·U
        self._prior: tuple[np.ndarray, np.ndarray] | None = None   # the last predict's (x⁻, its sigma points)

    def sigma_points(self, x: np.ndarray, P: np.ndarray) -> np.ndarray:
        """(2n+1, n): χ₀ = x, then x + Uᵢ, then x − Uᵢ (filterpy's order); LinAlgError unless P is positive definite."""
        a = self._scale * P
        if not np.isfinite(a).all():
            raise np.linalg.LinAlgError(f"P has non-finite entries; the filter diverged:\n{P}")
        u, info = dpotrf(a, lower=0, clean=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"P is not positive definite (Cholesky failed at its {info}-th leading "
                                        f"minor), so it has no sigma points:\n{P}")
        return x + np.dot(self._spread, u)   # exact: each row of spread·U is 0, Uᵢ or −Uᵢ

    def _transform(self, sigmas: np.ndarray, noise: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unscented transform of the rows of ``sigmas``: (mean, covariance + noise, deviations from the mean)."""
        mean = np.dot(self.Wm, sigmas)
        dev = sigmas - mean
        return mean, np.dot(dev.T, self._wc * dev) + noise, dev

    def predict(self, dt: float) -> None:
        """x, P ← the prior x⁻, P⁻ after a step of ``dt`` (process noise ``Q``)."""
        ys = np.ascontiguousarray(self.fx(self.sigma_points(self.x, self.P).T, dt).T)
        self.x, self.P, _ = self._transform(ys, self.Q)
        self._prior = self.x, self.sigma_points(self.x, self.P)

    def update(self, z: np.ndarray) -> None:
        """x, P ← the posterior given the measurement ``z`` (m,) (noise ``R``)."""
        if self._prior is not None and self._prior[0] is self.x:
            sigmas = self._prior[1]
        else:
            sigmas = self.sigma_points(self.x, self.P)
        zs = np.ascontiguousarray(self.hx(sigmas.T).T)
        zp, s, dz = self._transform(zs, self.R)
        terms = self._wc[:, :, None] * ((sigmas - self.x)[:, :, None] * dz[:, None, :])
        pxz = terms.sum(axis=0)   # Σᵢ in order i = 0 … 2n, as filterpy's loop
        k = np.dot(pxz, np.linalg.inv(s))
        self.x = self.x + np.dot(k, np.asarray(z, float) - zp)
        self.P = self.P - np.dot(k, np.dot(s, k.T))
