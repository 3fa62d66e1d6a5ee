"""Gaussian-process regression on the unit cube (Matérn 5/2, ARD), for the tuner's surrogate.

``y`` is normalised (zero mean, unit variance) before the fit; the kernel is
``s2 (1 + sqrt5 r + 5/3 r^2) exp(-sqrt5 r)`` with ``r^2 = sum_d (x_d - x'_d)^2 / l_d^2``, plus
``noise`` on the diagonal. Hyperparameters (``log l_d``, ``log s2``, ``log noise``) maximise the
log marginal likelihood (analytic gradient, L-BFGS-B inside fixed bounds, deterministic starts),
so the same data always give the same model (a resumed tuner replays its choices).

Why our own and not a library: scikit-learn is not a dependency, and the tuner needs little —
a few hundred points in 4–8 dimensions, a fit in milliseconds, predictions vectorised over
thousands of candidates; 100 lines of numpy do that, with the likelihood's elementwise work
compiled (:mod:`optimizer.matern_kernel`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_solve, lapack, solve_triangular
from scipy.optimize import minimize

from optimizer.kernel_arrays import kernel_array
from optimizer.matern_kernel import nll_gradient, nll_matrices

__all__ = ["GaussianProcess", "fit_gp"]

_SQRT5 = np.sqrt(5.0)

# bounds of the log hyperparameters: lengthscales in the unit cube, signal and noise variance of
# the normalised data (noise >= 1e-6: a jitter that keeps the Cholesky factor well posed)
_LOG_L = (np.log(0.02), np.log(3.0))
_LOG_S2 = (np.log(0.05), np.log(20.0))
_LOG_NOISE = (np.log(1e-6), np.log(0.5))


def _matern(x1: np.ndarray, x2: np.ndarray, ell: np.ndarray, s2: float) -> np.ndarray:
    a, b = x1 / ell, x2 / ell
    # |a - b|^2 by a matrix product: no (m, n, d) temporary for thousands of candidates
    r2 = np.sum(a * a, axis=1)[:, None] + np.sum(b * b, axis=1)[None, :] - 2.0 * (a @ b.T)
    r = np.sqrt(np.maximum(r2, 0.0))
    return s2 * (1.0 + _SQRT5 * r + (5.0 / 3.0) * r * r) * np.exp(-_SQRT5 * r)


@dataclass(frozen=True)
class GaussianProcess:
    """A fitted GP: training points ``x (n, d)`` in the unit cube, the normalisation of ``y``,
    lengthscales ``ell (d,)``, signal variance ``s2`` and noise variance ``noise`` (normalised
    units), and the Cholesky factor of the training covariance."""

    x: np.ndarray
    y_mean: float
    y_std: float
    ell: np.ndarray
    s2: float
    noise: float
    chol: np.ndarray
    alpha: np.ndarray

    def predict(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and standard deviation of the latent function at ``xs (m, d)``, in
        the units of ``y`` (no observation noise added)."""
        ks = _matern(np.atleast_2d(xs), self.x, self.ell, self.s2)
        mu = ks @ self.alpha
        v = solve_triangular(self.chol, ks.T, lower=True, check_finite=False)
        var = np.maximum(self.s2 - np.sum(v * v, axis=0), 1e-12)
        return self.y_mean + self.y_std * mu, self.y_std * np.sqrt(var)


def _nll(p: np.ndarray, x: np.ndarray, y: np.ndarray, sq: np.ndarray) -> tuple[float, np.ndarray]:
    """Negative log marginal likelihood and its gradient in the log hyperparameters ``p``.

    sq: ``(n*n, d)`` squared coordinate differences of ``x`` (rows ``i*n + j``, C-contiguous)."""
    n, d = x.shape
    ell, s2, noise = np.exp(p[:d]), float(np.exp(p[d])), float(np.exp(p[d + 1]))
    inv_l2 = 1.0 / (ell * ell)
    # r^2 as a product with sq: no (n, n, d) temporary
    r = np.sqrt(np.maximum(sq @ inv_l2, 0.0)).reshape(n, n)
    k, kf, base = nll_matrices(r, np.exp(-_SQRT5 * r), s2, noise)
    c, info = lapack.dpotrf(k, lower=1, clean=0)
    if info != 0:
        return 1e10, np.zeros_like(p)
    alpha = cho_solve((c, True), y, check_finite=False)
    nll = 0.5 * y @ alpha + np.sum(np.log(np.diag(c))) + 0.5 * n * np.log(2 * np.pi)
    kinv, info = lapack.dpotri(c, lower=1)
    if info != 0:
        return 1e10, np.zeros_like(p)
    g = nll_gradient(kernel_array(kinv, float), kernel_array(alpha, float), kf, base, sq,
                     inv_l2, noise)  # fmt: skip
    return float(nll), g


def fit_gp(x: np.ndarray, y: np.ndarray, start: np.ndarray | None = None) -> GaussianProcess:
    """Fit a GP to ``y (n,)`` at ``x (n, d)`` (unit cube); ``start``: log hyperparameters
    ``[log l_1..l_d, log s2, log noise]`` of an earlier fit to start from (besides the default
    start). Raises ``ValueError`` for fewer than 2 points or non-finite data."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if x.ndim != 2 or y.shape != (x.shape[0],) or x.shape[0] < 2:
        raise ValueError(f"x, y: expected (n, d) and (n,) with n >= 2, got {x.shape}, {y.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("x, y: must be finite")
    d = x.shape[1]
    mean, std = float(np.mean(y)), float(np.std(y))
    std = std if std > 0 else 1.0
    yn = (y - mean) / std
    sq = ((x[:, None, :] - x[None, :, :]) ** 2).reshape(-1, d)
    bounds = [_LOG_L] * d + [_LOG_S2, _LOG_NOISE]
    starts = [np.r_[np.full(d, np.log(0.3)), 0.0, np.log(1e-2)]]
    if start is not None and np.asarray(start).shape == (d + 2,):
        starts.append(np.clip(np.asarray(start, float), [b[0] for b in bounds],
                              [b[1] for b in bounds]))  # fmt: skip
    best = None
    for p0 in starts:
        res = minimize(_nll, p0, args=(x, yn, sq), jac=True, method="L-BFGS-B", bounds=bounds,
                       options={"maxiter": 60})  # fmt: skip
        if best is None or res.fun < best.fun:
            best = res
    assert best is not None
    p = best.x
    ell, s2, noise = np.exp(p[:d]), float(np.exp(p[d])), float(np.exp(p[d + 1]))
    k = _matern(x, x, ell, s2) + noise * np.eye(x.shape[0])
    chol = np.linalg.cholesky(k)
    alpha = cho_solve((chol, True), yn, check_finite=False)
    return GaussianProcess(x, mean, std, ell, s2, noise, chol, alpha)


def log_hyperparameters(gp: GaussianProcess) -> np.ndarray:
    """``[log l_1..l_d, log s2, log noise]`` of a fit (a warm start for the next one)."""
    return np.r_[np.log(gp.ell), np.log(gp.s2), np.log(gp.noise)]


def condition(gp: GaussianProcess, x: np.ndarray, y: np.ndarray) -> GaussianProcess:
    """``gp``'s hyperparameters and normalisation conditioned on other data ``(x, y)``: the
    posterior without a new fit (a Cholesky factor, O(n^3))."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    k = _matern(x, x, gp.ell, gp.s2) + gp.noise * np.eye(x.shape[0])
    chol = np.linalg.cholesky(k)
    alpha = cho_solve((chol, True), (y - gp.y_mean) / gp.y_std, check_finite=False)
    return GaussianProcess(x, gp.y_mean, gp.y_std, gp.ell, gp.s2, gp.noise, chol, alpha)
