"""Higher-order sinusoidal-input describing functions of reset elements (DESIGN.md §5.5).

Saikumar et al. 2021, for a continuous SISO reset element with base linear system
``dx/dt = A_R x + B_R e``, ``u = C_R x + D_R e`` whose state jumps ``x <- A_rho x`` whenever its
input ``e`` crosses zero. For ``e = sin(omega t)`` in steady state the output is
``sum_n |H_n| sin(n omega t + angle H_n)``; even harmonics vanish. Frequencies in rad/s.

    Lambda  = w^2 I + A_R^2
    Delta   = I + e^{pi A_R / w}
    Delta_r = I + A_rho e^{pi A_R / w}
    Gamma_r = Delta_r^{-1} A_rho Delta Lambda^{-1}
    Theta_D = -(2 w^2 / pi) Delta (Gamma_r - Lambda^{-1})
    H_1     = C_R (j w I - A_R)^{-1} (I + j Theta_D) B_R + D_R
    H_n     = C_R (j n w I - A_R)^{-1} j Theta_D B_R        (odd n >= 3; 0 for even n)

An integrator in the base system (``A_R`` singular, e.g. the Clegg integrator) needs no special
case: ``Lambda = w^2 I + A_R^2`` and ``j w I - A_R`` stay invertible for every ``w > 0`` unless
``A_R`` has eigenvalues at ``+-j w`` (an undamped oscillator), which is refused.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm


@dataclass(frozen=True)
class ResetElement:
    """Continuous-time SISO reset element; matrices ``a (n,n), b (n,1), c (1,n), d (1,1),
    a_rho (n,n)``, time in s (so ``a`` in rad/s)."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    a_rho: np.ndarray

    @staticmethod
    def of(a, b, c, d, a_rho) -> ResetElement:
        """Build from array-likes, checking shapes; errors name the field."""
        a = np.atleast_2d(np.asarray(a, dtype=float))
        n = a.shape[0]
        mats = {
            "a": (a, (n, n)),
            "b": (np.asarray(b, dtype=float).reshape(-1, 1), (n, 1)),
            "c": (np.asarray(c, dtype=float).reshape(1, -1), (1, n)),
            "d": (np.asarray(d, dtype=float).reshape(1, 1), (1, 1)),
            "a_rho": (np.atleast_2d(np.asarray(a_rho, dtype=float)), (n, n)),
        }
        for name, (m, shape) in mats.items():
            if m.shape != shape:
                raise ValueError(f"{name}: expected shape {shape}, got {m.shape}")
            if not np.all(np.isfinite(m)):
                raise ValueError(f"{name}: contains NaN or inf")
        return ResetElement(*(m for m, _ in mats.values()))

    @property
    def order(self) -> int:
        return self.a.shape[0]


def gfore(omega_r: float, gamma: float) -> ResetElement:
    """GFORE: ``A_R = -w_r, B_R = w_r, C_R = 1, D_R = 0, A_rho = gamma`` (``w_r`` in rad/s)."""
    if not (np.isfinite(omega_r) and omega_r > 0):
        raise ValueError(f"omega_r: must be finite and > 0 rad/s, got {omega_r!r}")
    if not (np.isfinite(gamma) and -1.0 <= gamma <= 1.0):
        raise ValueError(f"gamma: must lie in [-1, 1] (open-loop stability), got {gamma!r}")
    return ResetElement.of([[-omega_r]], [[omega_r]], [[1.0]], [[0.0]], [[gamma]])


def clegg(omega_i: float = 1.0) -> ResetElement:
    """Clegg integrator ``omega_i / s`` (rad/s) reset to zero: ``A_R = 0, A_rho = 0``.

    Its describing function is ``(omega_i / (j w)) (1 + j 4 / pi)``.
    """
    if not (np.isfinite(omega_i) and omega_i > 0):
        raise ValueError(f"omega_i: must be finite and > 0 rad/s, got {omega_i!r}")
    return ResetElement.of([[0.0]], [[omega_i]], [[1.0]], [[0.0]], [[0.0]])


def theta_d_inf(gamma: float) -> float:
    """High-frequency limit ``Theta_D,inf = 4 (1 - gamma) / (pi (1 + gamma))`` of a GFORE."""
    if not (np.isfinite(gamma) and -1.0 < gamma <= 1.0):
        raise ValueError(f"gamma: must lie in (-1, 1], got {gamma!r}")
    return 4.0 * (1.0 - gamma) / (np.pi * (1.0 + gamma))


def gfbi_omega_r(omega_c: float, gamma: float) -> float:
    """GFORE corner (rad/s) of a GFBI: ``w_r = w_c / sqrt(1 + Theta_D,inf^2)`` (seed 002, 2-20)."""
    if not (np.isfinite(omega_c) and omega_c > 0):
        raise ValueError(f"omega_c: must be finite and > 0 rad/s, got {omega_c!r}")
    return float(omega_c / np.sqrt(1.0 + theta_d_inf(gamma) ** 2))


def _omega(omega: np.ndarray) -> np.ndarray:
    w = np.atleast_1d(np.asarray(omega, dtype=float))
    if w.ndim != 1 or not np.all(np.isfinite(w) & (w > 0)):
        raise ValueError("omega: expected a 1-D array of finite frequencies > 0 rad/s")
    return w


def theta_d(element: ResetElement, omega: np.ndarray) -> np.ndarray:
    """``Theta_D(w)``, shape ``(n_w, n, n)`` (real), for frequencies ``omega`` (rad/s)."""
    w = _omega(omega)
    a, a_rho = element.a, element.a_rho
    n = element.order
    eye = np.eye(n)
    lam = w[:, None, None] ** 2 * eye + a @ a
    ea = expm(np.pi * a[None, :, :] / w[:, None, None])
    delta = eye + ea
    delta_r = eye + a_rho @ ea
    for name, m in (("Lambda", lam), ("Delta_r", delta_r)):
        cond = np.linalg.cond(m)
        if np.any(~np.isfinite(cond) | (cond > 1e12)):
            i = int(np.argmax(~np.isfinite(cond) | (cond > 1e12)))
            raise ValueError(f"omega: {name} is singular at {w[i]:.6g} rad/s for this element")
    lam_inv = np.linalg.inv(lam)
    gamma_r = np.linalg.solve(delta_r, a_rho @ delta @ lam_inv)
    return -(2.0 * w[:, None, None] ** 2 / np.pi) * (delta @ (gamma_r - lam_inv))


def base_linear_frf(element: ResetElement, omega: np.ndarray) -> np.ndarray:
    """FRF ``R_bl(jw) = C_R (jwI - A_R)^{-1} B_R + D_R`` of the base linear system (rad/s)."""
    w = _omega(omega)
    n = element.order
    m = 1j * w[:, None, None] * np.eye(n) - element.a
    x = np.linalg.solve(m, np.broadcast_to(element.b, (w.size, n, 1)))
    return (element.c @ x)[:, 0, 0] + element.d[0, 0]


def hosidf(element: ResetElement, omega: np.ndarray, n_max: int) -> np.ndarray:
    """HOSIDFs ``H_n(w)`` for ``n = 1..n_max``: complex array of shape ``(n_max, n_w)``.

    Row ``n - 1`` holds ``H_n`` evaluated for input frequency ``omega`` (rad/s); it multiplies
    the harmonic at ``n * omega``. Even rows are exactly 0.
    """
    if int(n_max) != n_max or n_max < 1:
        raise ValueError(f"n_max: must be an integer >= 1, got {n_max!r}")
    n_max = int(n_max)
    w = _omega(omega)
    n = element.order
    eye = np.eye(n)
    jtb = 1j * theta_d(element, w) @ element.b  # (n_w, n, 1)
    out = np.zeros((n_max, w.size), dtype=complex)
    for k in range(1, n_max + 1, 2):
        m = 1j * k * w[:, None, None] * eye - element.a
        h = (element.c @ np.linalg.solve(m, jtb))[:, 0, 0]
        out[k - 1] = h
    out[0] += base_linear_frf(element, w)
    return out


def sidf(element: ResetElement, omega: np.ndarray) -> np.ndarray:
    """First-harmonic describing function ``H_1(w)`` (complex, per rad/s in ``omega``)."""
    return hosidf(element, omega, 1)[0]


def with_linear_filters(
    h: np.ndarray,
    pre_at_w: np.ndarray | None = None,
    post_at_harmonics: np.ndarray | None = None,
) -> np.ndarray:
    """HOSIDFs of ``post(s) · R · pre(s)`` from those of the reset element ``R``.

    ``h`` is ``(n_max, n_w)`` from :func:`hosidf`; ``pre_at_w`` the pre-filter FRF at ``w``
    (reset triggered by the filtered signal, so harmonic ``n`` turns with ``n`` times its
    phase); ``post_at_harmonics`` the post-filter FRF at ``n w``, shape ``(n_max, n_w)``.
    """
    out = np.array(h, dtype=complex)
    n = np.arange(1, out.shape[0] + 1)[:, None]
    if pre_at_w is not None:
        pre = np.asarray(pre_at_w, dtype=complex)
        if pre.shape != (out.shape[1],):
            raise ValueError(f"pre_at_w: expected shape ({out.shape[1]},), got {pre.shape}")
        out = out * np.abs(pre) * np.exp(1j * n * np.angle(pre))
    if post_at_harmonics is not None:
        post = np.asarray(post_at_harmonics, dtype=complex)
        if post.shape != out.shape:
            raise ValueError(f"post_at_harmonics: expected shape {out.shape}, got {post.shape}")
        out = out * post
    return out


def gfbi_hosidf(omega: np.ndarray, omega_c: float, gamma: float, n_max: int) -> np.ndarray:
    """HOSIDFs ``(n_max, n_w)`` of a GFBI: GFORE at :func:`gfbi_omega_r` followed by
    ``C_PI(s) = (w_c + s) / (w_c s)`` (seed 002 §2-2-4, the error is the reset input)."""
    w = _omega(omega)
    h = hosidf(gfore(gfbi_omega_r(omega_c, gamma), gamma), w, n_max)
    s = 1j * np.arange(1, n_max + 1)[:, None] * w[None, :]
    return with_linear_filters(h, post_at_harmonics=(omega_c + s) / (omega_c * s))


def gfore_hosidf(
    omega_r: np.ndarray, gamma: np.ndarray, omega: np.ndarray, n_max: int
) -> np.ndarray:
    """Closed-form HOSIDFs of GFOREs ``(A_R, B_R, C_R, D_R, A_rho) = (-w_r, w_r, 1, 0, gamma)``.

    ``omega_r``, ``gamma``: ``(n,)`` (rad/s, -); ``omega``: ``(n_w,)`` input frequencies in
    rad/s. Returns ``(n, n_max, n_w)``; the scalar case of :func:`hosidf.hosidf`:
    ``Theta_D = (2 w^2 / pi) (1 - gamma) Delta / (Lambda Delta_r)`` with ``Delta = 1 + E``,
    ``Delta_r = 1 + gamma E``, ``E = exp(-pi w_r / w)``, ``Lambda = w^2 + w_r^2``.
    """
    wr = np.asarray(omega_r, float)[:, None, None]
    g = np.asarray(gamma, float)[:, None, None]
    w = np.asarray(omega, float)[None, None, :]
    e = np.exp(-np.pi * wr / w)
    th = (2.0 * w * w / np.pi) * (1.0 - g) * (1.0 + e) / ((w * w + wr * wr) * (1.0 + g * e))
    n = np.arange(1, int(n_max) + 1)[None, :, None]
    h = np.where(n % 2 == 1, wr / (1j * n * w + wr) * (1j * th), 0.0)
    h[:, 0] += (wr / (1j * w + wr))[:, 0]
    return h
