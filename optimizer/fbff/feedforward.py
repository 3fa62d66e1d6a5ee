"""The feedforward of seed 004, eqs. 6-7, as the drive executes it (DESIGN.md §3.2).

``u_ff*(k) = a1 r + a2 v + a3 a + a4 j + a5 s`` (gains in N/m, N s/m, N s^2/m = kg, N s^3/m,
N s^4/m) passes the discrete filter ``C_ff*(z)`` (second-order sections at the axis rate), so
on the FRF grid::

    C_ff(jf) = [sum_k a_k (j 2 pi f)^(k-1)] · C_ff*(e^{j 2 pi f Ts})        (N/m)

The reference derivatives are exact (analytic), so the polynomial is the continuous one and
only the filter is discrete, as in the seed.

A plant delay ``tau`` cannot be undone by a causal filter, but the setpoint generator knows the
reference's derivatives: ``(a2 s + a3 s^2) e^{s tau}`` truncated after ``s^4`` is what the
jerk and snap gains ``a4, a5`` buy (:func:`rigid_gains`).
"""

from __future__ import annotations

import numpy as np

from optimizer.families.base import tustin_sos
from optimizer.frf_data import sos_frequency_response

__all__ = ["rigid_gains", "gain_polynomial", "ff_response", "filter_sos", "IDENTITY_SOS"]

IDENTITY_SOS = np.array([[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]])


def rigid_gains(a2: np.ndarray, a3: np.ndarray, tau_s: np.ndarray) -> np.ndarray:
    """``a1..a5`` ``(..., 5)`` of ``(a2 s + a3 s^2) e^{s tau}`` up to ``s^4``: viscous
    ``a2`` (N s/m), mass ``a3`` (kg) and the delay ``tau`` (s) it leads by."""
    a2, a3, t = (np.asarray(x, float) for x in (a2, a3, tau_s))
    a2, a3, t = np.broadcast_arrays(a2, a3, t)
    return np.stack(
        [
            np.zeros_like(a2),
            a2,
            a3 + a2 * t,
            a3 * t + a2 * t**2 / 2.0,
            a3 * t**2 / 2.0 + a2 * t**3 / 6.0,
        ],
        axis=-1,
    )


def gain_polynomial(gains: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
    """``sum_k a_k (j 2 pi f)^(k-1)``: ``gains (..., 5)``, ``f_hz (n_f,)`` -> ``(..., n_f)``."""
    g = np.asarray(gains, float)
    s = 2j * np.pi * np.asarray(f_hz, float)
    powers = s[None, :] ** np.arange(5)[:, None]  # (5, n_f)
    return g @ powers


def ff_response(
    gains: np.ndarray, sos: np.ndarray | None, f_hz: np.ndarray, fs: float
) -> np.ndarray:
    """``C_ff(jf)`` (N/m) of seed eq. 7: ``gains (..., 5)``, ``sos (..., k, 6)`` (None: no
    filter) at ``f_hz`` (Hz) for the axis rate ``fs`` (Hz) -> ``(..., n_f)``."""
    poly = gain_polynomial(gains, f_hz)
    if sos is None:
        return poly
    return poly * sos_frequency_response(sos, np.asarray(f_hz, float), fs)


def filter_sos(
    fz_hz: np.ndarray, zeta_z: np.ndarray, fp_hz: np.ndarray, zeta_p: np.ndarray, fs: float
) -> np.ndarray:
    """The 2nd-order filter ``C_ff*`` with unit DC gain, Tustin at ``fs`` Hz::

        C_ff*(s) = (s^2/wz^2 + 2 zeta_z s/wz + 1) / (s^2/wp^2 + 2 zeta_p s/wp + 1)

    ``(..., 1, 6)``; frequencies in Hz. Proper, stable for ``zeta_p > 0``; unit DC gain keeps
    ``a2, a3`` the viscous and mass terms."""
    wz, wp = 2 * np.pi * np.asarray(fz_hz, float), 2 * np.pi * np.asarray(fp_hz, float)
    zz, zp = np.asarray(zeta_z, float), np.asarray(zeta_p, float)
    wz, wp, zz, zp = np.broadcast_arrays(wz, wp, zz, zp)
    one = np.ones_like(wz)
    num = np.stack([1.0 / wz**2, 2 * zz / wz, one], axis=-1)
    den = np.stack([1.0 / wp**2, 2 * zp / wp, one], axis=-1)
    return tustin_sos(num, den, fs)[..., None, :]
