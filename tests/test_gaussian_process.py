"""The tuner's Gaussian process (optimizer/gaussian_process.py) against closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import approx_fprime
from scipy.spatial.distance import cdist
from scipy.stats import multivariate_normal

from optimizer.gaussian_process import _nll, condition, fit_gp


def _matern52(a: np.ndarray, b: np.ndarray, ell: np.ndarray, s2: float) -> np.ndarray:
    r = cdist(a / ell, b / ell)  # scipy's distance, not ours
    return s2 * (1 + np.sqrt(5) * r + 5 / 3 * r**2) * np.exp(-np.sqrt(5) * r)


def test_marginal_likelihood_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    x = rng.random((40, 3))
    y = np.sin(5 * x[:, 0]) + x[:, 1] ** 2
    y = (y - y.mean()) / y.std()
    sq = ((x[:, None, :] - x[None, :, :]) ** 2).reshape(-1, 3)
    p = np.log([0.3, 0.5, 0.8, 1.2, 1e-2])
    nll, g = _nll(p, x, y, sq)
    # the value: scipy's Gaussian log density of y under the kernel's covariance
    k = _matern52(x, x, np.exp(p[:3]), np.exp(p[3])) + np.exp(p[4]) * np.eye(40)
    assert nll == pytest.approx(-multivariate_normal(np.zeros(40), k).logpdf(y), rel=1e-9)
    fd = approx_fprime(p, lambda q: _nll(q, x, y, sq)[0], 1e-6)
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-4)


def test_posterior_is_the_closed_form_and_fits_a_smooth_function():
    rng = np.random.default_rng(1)
    x = rng.random((80, 2))

    def f(z: np.ndarray) -> np.ndarray:
        return np.sin(6 * z[:, 0]) + 0.5 * z[:, 1]

    gp = fit_gp(x, f(x))
    xt = rng.random((300, 2))
    mu, sd = gp.predict(xt)
    # the closed form: m + s (k*^T (K + n I)^-1 (y - m) / s), var = s^2 (k** - k*^T K^-1 k*)
    k = _matern52(x, x, gp.ell, gp.s2) + gp.noise * np.eye(80)
    ks = _matern52(xt, x, gp.ell, gp.s2)
    yn = (f(x) - gp.y_mean) / gp.y_std
    want_mu = gp.y_mean + gp.y_std * ks @ np.linalg.solve(k, yn)
    want_var = gp.y_std**2 * (gp.s2 - np.sum(ks * np.linalg.solve(k, ks.T).T, axis=1))
    np.testing.assert_allclose(mu, want_mu, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(sd**2, np.maximum(want_var, 1e-12 * gp.y_std**2), rtol=1e-5,
                               atol=1e-9)  # fmt: skip
    # a smooth function from 80 points: held-out error a few % of its spread, honest sd
    err = mu - f(xt)
    assert np.sqrt(np.mean(err**2)) < 0.05 * np.std(f(xt))
    assert np.mean(np.abs(err) <= 3 * sd + 1e-3) > 0.9


def test_condition_keeps_hyperparameters_and_interpolates_new_data():
    rng = np.random.default_rng(2)
    x = rng.random((30, 2))
    gp = fit_gp(x, x[:, 0] ** 2)
    x2 = rng.random((50, 2))
    g2 = condition(gp, x2, x2[:, 0] ** 2)
    np.testing.assert_array_equal(g2.ell, gp.ell)
    mu, _ = g2.predict(x2)
    np.testing.assert_allclose(mu, x2[:, 0] ** 2, atol=0.02)


def test_compiled_likelihood_gradient_equals_the_array_formula():
    # -1/2 tr((alpha alpha^T - K^-1) dK/dp) with the full matrices, as numpy computes it; the
    # compiled passes sum each symmetric pair once, so they agree to rounding
    rng = np.random.default_rng(4)
    n, d = 120, 4
    x = rng.random((n, d))
    y = np.cos(4 * x[:, 0]) * x[:, 2] + 0.05 * rng.standard_normal(n)
    y = (y - y.mean()) / y.std()
    sq = ((x[:, None, :] - x[None, :, :]) ** 2).reshape(-1, d)
    for p in (np.log([0.2, 0.5, 1.0, 2.0, 1.5, 1e-3]), np.log([0.05, 3.0, 0.1, 0.4, 0.1, 0.3])):
        ell, s2, noise = np.exp(p[:d]), np.exp(p[d]), np.exp(p[d + 1])
        r = cdist(x / ell, x / ell)
        ex = np.exp(-np.sqrt(5) * r)
        kf = s2 * (1 + np.sqrt(5) * r + 5 / 3 * r**2) * ex
        kinv = np.linalg.inv(kf + noise * np.eye(n))
        w = np.outer(kinv @ y, kinv @ y) - kinv
        base = s2 * 5 / 3 * (1 + np.sqrt(5) * r) * ex
        want = np.r_[
            [-0.5 * np.sum(w * base * sq[:, c].reshape(n, n)) / ell[c] ** 2 for c in range(d)],
            -0.5 * np.sum(w * kf),
            -0.5 * noise * np.trace(w),
        ]
        _, g = _nll(p, x, y, sq)
        np.testing.assert_allclose(g, want, rtol=1e-7, atol=1e-9 * np.max(np.abs(want)))
