"""The elementwise work of the GP's marginal likelihood and its gradient, compiled (numba).

A hyperparameter fit of the tuner's GP (:mod:`optimizer.gaussian_process`) evaluates the
likelihood ~50 times; besides LAPACK's factorisation and inverse, each evaluation was about
two dozen array operations over ``(n, n)`` with a temporary each (the covariance, the
gradient's weights ``alpha alpha^T - K^-1``, the symmetrised inverse). The ones after the
scaled distances and their ``exp`` are now two compiled passes. The distances and the ``exp``
stay numpy's: its SIMD loop is ~7x faster than a scalar ``exp`` in a compiled loop (measured
here on 1e5 values), which also is why the covariance for predictions stays array operations.

Sums run in another order than numpy's, so values agree to rounding, not to the bit
(``tests/test_gaussian_process.py``). ``cache=True``: compiled once per machine.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["nll_gradient", "nll_matrices"]

_SQRT5 = math.sqrt(5.0)


@njit(
    "Tuple((float64[:, ::1], float64[:, ::1], float64[:, ::1]))"
    "(float64[:, ::1], float64[:, ::1], float64, float64)",
    cache=True,
)
def nll_matrices(
    r: np.ndarray, ex: np.ndarray, s2: float, noise: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For the likelihood at one hyperparameter point, from the scaled distances ``r (n, n)``
    and ``ex = exp(-sqrt5 r)``: the training covariance ``K`` (``noise`` on the diagonal), its
    noise-free part ``Kf`` and ``B = s2 5/3 (1 + sqrt5 r) exp(-sqrt5 r)`` (``dK/dlog l_d = B
    (x_d - x'_d)^2 / l_d^2``)."""
    n = r.shape[0]
    k = np.empty((n, n))
    kf = np.empty((n, n))
    base = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            rij, e = r[i, j], ex[i, j]
            f = s2 * (1.0 + _SQRT5 * rij + (5.0 / 3.0) * rij * rij) * e
            kf[i, j] = f
            k[i, j] = f
            base[i, j] = s2 * (5.0 / 3.0) * (1.0 + _SQRT5 * rij) * e
        k[i, i] += noise
    return k, kf, base


@njit(
    "float64[::1](float64[:, ::1], float64[::1], float64[:, ::1], float64[:, ::1], "
    "float64[:, ::1], float64[::1], float64)",
    cache=True,
)
def nll_gradient(
    kinv_lower: np.ndarray, alpha: np.ndarray, kf: np.ndarray, base: np.ndarray,
    sq: np.ndarray, inv_l2: np.ndarray, noise: float,
) -> np.ndarray:  # fmt: skip
    """Gradient of the negative log marginal likelihood in ``[log l_1..l_d, log s2, log
    noise]``: ``-1/2 tr(W dK/dp)`` with ``W = alpha alpha^T - K^-1``. kinv_lower: ``K^-1`` in
    its lower triangle (LAPACK ``potri``; the upper one is not read); sq: ``(n*n, d)`` squared
    coordinate differences (row ``i*n + j``); the matrices are symmetric, so each pair is
    summed once."""
    n, d = alpha.shape[0], sq.shape[1]
    g = np.zeros(d + 2)
    trace = 0.0
    for i in range(n):
        for j in range(i + 1):
            w = alpha[i] * alpha[j] - kinv_lower[i, j]
            if i != j:
                w *= 2.0  # the (j, i) entry too
            else:
                trace += w
            wb = w * base[i, j]
            for c in range(d):
                g[c] += wb * sq[i * n + j, c]
            g[d] += w * kf[i, j]
    for c in range(d):
        g[c] *= -0.5 * inv_l2[c]
    g[d] *= -0.5
    g[d + 1] = -0.5 * noise * trace
    return g
