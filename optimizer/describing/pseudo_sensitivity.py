"""Pseudo-sensitivity of a reset control system from HOSIDFs (DESIGN.md §5.5, seed 002 §2-2-2, §4).

Plain loop (``C_pre = 1``, ``C_par = 0``): error ``e`` drives the reset element ``R``, then the
linear controller ``C`` and the plant ``P``. For a reference ``sin(w t)`` the approximate steady
error is ``sum_n |S_n| sin(n w t + angle S_n)`` with

    S_1 = 1 / (1 + L_1),   L_1 = P(jw) C(jw) H_1(w)
    S_n = -L_n(nw) |S_1| e^{j n angle S_1} / (1 + L_bl(nw)),   n >= 2
    L_n = P(jnw) C(jnw) H_n(w),   L_bl = P(jnw) C(jnw) R_bl(jnw)

and the pseudo-sensitivity is ``S_inf(w) = max_t |e(t)|``. Arrays of harmonics have shape
``(n_max, n_w)``: row ``n - 1`` belongs to harmonic ``n`` of the input frequency ``w`` (rad/s),
so the FRFs passed in must be evaluated at ``n w`` (a harmonic frequency grid).
The prediction holds where the error crosses zero twice per period (seed 002, Assumption 2):
check it with :func:`resets_per_period`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

FrfLike = np.ndarray | Callable[[np.ndarray], np.ndarray]


def harmonic_grid(omega: np.ndarray, n_max: int) -> np.ndarray:
    """Frequencies ``n w`` (rad/s), shape ``(n_max, n_w)``, at which to evaluate the FRFs."""
    w = np.atleast_1d(np.asarray(omega, dtype=float))
    if w.ndim != 1 or not np.all(np.isfinite(w) & (w > 0)):
        raise ValueError("omega: expected a 1-D array of finite frequencies > 0 rad/s")
    if int(n_max) != n_max or n_max < 1:
        raise ValueError(f"n_max: must be an integer >= 1, got {n_max!r}")
    return np.arange(1, int(n_max) + 1)[:, None] * w[None, :]


def _at_harmonics(name: str, frf: FrfLike, grid: np.ndarray) -> np.ndarray:
    vals = frf(grid) if callable(frf) else frf
    arr = np.asarray(vals, dtype=complex)
    if arr.shape != grid.shape:
        raise ValueError(f"{name}: expected shape {grid.shape} (n_max, n_w), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf")
    return arr


def harmonic_sensitivities(
    omega: np.ndarray,
    h: np.ndarray,
    r_bl: FrfLike,
    loop_linear: FrfLike,
) -> np.ndarray:
    """``S_n(w)`` for ``n = 1..n_max``, complex, shape ``(n_max, n_w)``.

    ``h``: HOSIDFs of the reset element, ``(n_max, n_w)`` (see ``hosidf.hosidf``).
    ``r_bl``: base linear system FRF at ``n w``; ``loop_linear``: ``P C`` at ``n w``. Each is an
    ``(n_max, n_w)`` array or a callable taking the frequency array in rad/s.
    """
    h = np.asarray(h, dtype=complex)
    if h.ndim != 2:
        raise ValueError(f"h: expected shape (n_max, n_w), got {h.shape}")
    grid = harmonic_grid(omega, h.shape[0])
    if grid.shape != h.shape:
        raise ValueError(f"h: expected shape {grid.shape} for {grid.shape[1]} frequencies")
    pc = _at_harmonics("loop_linear", loop_linear, grid)
    rbl = _at_harmonics("r_bl", r_bl, grid)
    return loop_sensitivities(h, rbl, pc, 1.0)


def loop_sensitivities(
    h: np.ndarray,
    r_bl: np.ndarray,
    plant: np.ndarray,
    post: np.ndarray | complex,
    pre: np.ndarray | complex = 1.0,
    par: np.ndarray | complex = 0.0,
) -> np.ndarray:
    """``S_n`` of the generalised loop ``u = C_post R(C_pre e) + C_par e`` (seed 002 Fig. 3-5).

    Every argument holds FRFs at the harmonic grid ``n w``, shape ``(..., n_max, n_w)`` with
    leading candidate axes (broadcast; scalars allowed): ``h`` the reset element's HOSIDFs
    (row ``n - 1`` for harmonic ``n`` of the input frequency ``w``), ``r_bl`` its base linear
    system, ``plant`` ``P``. The reset input is ``C_pre e``, so harmonic ``n`` of the element
    turns with ``n`` times the phase of ``C_pre(jw)`` (row 0 of ``pre``). Under the seed's
    assumption 3 the harmonics ``n >= 2`` of ``e`` see the base linear loop ``L_bl = P (C_post
    R_bl C_pre + C_par)``::

        S_1 = 1 / (1 + P (C_post H_1' + C_par)),   H_n' = H_n |C_pre(jw)| e^{j n angle C_pre(jw)}
        S_n = -P C_post H_n' |S_1| e^{j n angle S_1} / (1 + L_bl(j n w))

    Returns ``S_n`` with the broadcast shape. ``C_pre = 1, C_par = 0`` is DESIGN.md §5.5.
    """
    h, r_bl, plant, post, pre, par = np.broadcast_arrays(
        *(np.asarray(x, dtype=complex) for x in (h, r_bl, plant, post, pre, par))
    )
    if h.ndim < 2:
        raise ValueError(f"h: expected shape (..., n_max, n_w), got {h.shape}")
    n = np.arange(1, h.shape[-2] + 1)[:, None]
    pre1 = pre[..., :1, :]
    h_eff = h * np.abs(pre1) * np.exp(1j * n * np.angle(pre1))
    s = np.empty_like(h_eff)
    s1 = 1.0 / (1.0 + plant[..., 0, :] * (post[..., 0, :] * h_eff[..., 0, :] + par[..., 0, :]))
    s[..., 0, :] = s1
    hi = (..., slice(1, None), slice(None))
    l_bl = plant[hi] * (post[hi] * r_bl[hi] * pre[hi] + par[hi])
    rot = np.abs(s1)[..., None, :] * np.exp(1j * n[1:] * np.angle(s1)[..., None, :])
    s[hi] = -(plant[hi] * post[hi] * h_eff[hi]) * rot / (1.0 + l_bl)
    return s


def error_waveform(s_n: np.ndarray, n_phase: int = 1024) -> np.ndarray:
    """One period of ``sum_n |S_n| sin(n phi + angle S_n)`` at ``phi = 2 pi k / n_phase``.

    ``s_n`` is ``(..., n_max, n_w)``; returns ``(..., n_w, n_phase)``, per unit reference
    amplitude.
    """
    s_n = np.asarray(s_n, dtype=complex)
    n_max = s_n.shape[-2]
    if n_phase < 2 * n_max + 1:
        raise ValueError(f"n_phase: need at least {2 * n_max + 1} points for {n_max} harmonics")
    # sum_n S_n e^{j n phi} evaluated by one inverse FFT per frequency; its imaginary part is
    # sum |S_n| sin(n phi + angle S_n).
    coeff = np.zeros((*s_n.shape[:-2], s_n.shape[-1], n_phase), dtype=complex)
    coeff[..., 1 : n_max + 1] = np.swapaxes(s_n, -1, -2)
    return (np.fft.ifft(coeff, axis=-1) * n_phase).imag


def pseudo_sensitivity(s_n: np.ndarray, n_phase: int = 4096) -> np.ndarray:
    """``S_inf(w) = max_t |sum_n |S_n| sin(n w t + angle S_n)|`` for each column of ``s_n``
    (``(..., n_max, n_w)`` -> ``(..., n_w)``).

    The largest ``|e|`` on ``n_phase`` phases per period is refined by Newton steps on
    ``de/dphi = 0``, so the result does not carry the grid's ``(pi n / n_phase)^2`` error.
    """
    s_n = np.asarray(s_n, dtype=complex)
    wave = np.abs(error_waveform(s_n, n_phase))
    k = np.argmax(wave, axis=-1)
    best = np.take_along_axis(wave, k[..., None], axis=-1)[..., 0]
    n = np.arange(1, s_n.shape[-2] + 1)[:, None]
    phi = (2 * np.pi * k / n_phase)[..., None, :]
    step_max = 2 * np.pi / n_phase
    for _ in range(3):
        rot = s_n * np.exp(1j * n * phi)
        d1 = np.sum(n * rot, axis=-2).real  # d/dphi of Im(sum S_n e^{j n phi})
        d2 = -np.sum(n**2 * rot, axis=-2).imag
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(d2 != 0, -d1 / d2, 0.0)
        phi = phi + np.clip(step, -step_max, step_max)[..., None, :]
    refined = np.abs(np.sum(s_n * np.exp(1j * n * phi), axis=-2).imag)
    return np.maximum(best, refined)


def count_zero_crossings(e_period: np.ndarray) -> np.ndarray:
    """Resets (zero crossings) in one sampled period of the error, per row (seed 002 §4-1-2).

    ``e_period`` is ``(..., n_samples)``; returns ``(...)``. A sample counts as crossing when
    its sign (0 counting as positive) differs from the previous one. The sampled period is
    truncated, so a crossing between the last and the first sample may be missed; a periodic
    error with odd harmonics only crosses an even number of times, so an odd count gets one
    added, as the seed prescribes.
    """
    e = np.asarray(e_period, dtype=float)
    if e.ndim < 1 or e.shape[-1] < 2:
        raise ValueError("e_period: need at least 2 samples per period")
    pos = e >= 0.0
    count = np.sum(pos[..., 1:] != pos[..., :-1], axis=-1)
    return count + (count % 2)


def resets_per_period(s_n: np.ndarray, n_phase: int = 4096) -> np.ndarray:
    """Number of zero crossings per period of the predicted error, one per frequency."""
    return count_zero_crossings(error_waveform(s_n, n_phase))


def prediction_valid(s_n: np.ndarray, n_phase: int = 4096) -> np.ndarray:
    """True where the predicted error crosses zero exactly twice per period (Assumption 2)."""
    return resets_per_period(s_n, n_phase) == 2
