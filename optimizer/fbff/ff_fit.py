"""The two automated feedforward fits of seed 004, Fig. 3, on the measured plant FRF.

* **rigid body** (:func:`fit_rigid`): viscous ``a2``, mass ``a3`` and a delay ``tau`` —
  ``C_ff = (a2 s + a3 s^2) e^{s tau}`` realised with the jerk and snap gains
  (:func:`~optimizer.fbff.feedforward.rigid_gains`) — fitted below the first resonance: for
  each ``tau`` the gains are the linear least-squares fit of ``P C_ff = 1``, ``tau`` by a
  bounded scalar search on the same residual (the phase);
* **rigid body + 2nd-order filter** (:func:`fit_rigid_filter`): the same times the filter
  ``C_ff*`` (:func:`~optimizer.fbff.feedforward.filter_sos`), all seven parameters by
  nonlinear least squares on ``1 - P C_ff`` up to past the first resonance, started with the
  filter's zeros on the resonance and its poles on the anti-resonance below it. It may fit
  the resonance closer than the rigid body part alone can follow (seed: "over-fits"), because
  ``|S_fb&ff| = |S_fb| |1 - P C_ff|`` is what the bound limits there.

The residual ``1 - P C_ff`` is the error left per unit reference with the feedback off: the
quantity the seed's bound acts on through ``S_fb&ff``. Frequencies in Hz.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares, minimize_scalar

from optimizer.fbff.feedforward import ff_response, filter_sos, gain_polynomial, rigid_gains
from optimizer.frf_data import Frd

__all__ = ["FfFit", "first_resonance_hz", "fit_rigid", "fit_rigid_filter"]


@dataclass(frozen=True)
class FfFit:
    """A fitted feedforward: ``gains`` a1..a5 (SI, see :mod:`~optimizer.fbff.feedforward`),
    ``sos`` its filter (None: rigid body only), the fitted ``a2`` (N s/m), ``a3`` (kg),
    ``tau_s`` (s), the filter's ``fz_hz, zeta_z, fp_hz, zeta_p`` (NaN without one), ``band_hz``
    fitted over and ``rms_residual``: RMS of ``|1 - P C_ff|`` over that band."""

    name: str
    gains: np.ndarray
    sos: np.ndarray | None
    a2: float
    a3: float
    tau_s: float
    filter_params: tuple[float, float, float, float]
    band_hz: tuple[float, float]
    rms_residual: float

    def response(self, f_hz: np.ndarray, fs: float) -> np.ndarray:
        """``C_ff(jf)`` (N/m) on ``f_hz``."""
        return ff_response(self.gains, self.sos, f_hz, fs)


def first_resonance_hz(plant: Frd, mass_kg: float, f_from_hz: float = 50.0) -> tuple[float, float]:
    """``(resonance, anti-resonance)`` (Hz) of the first mode above ``f_from_hz``: the
    largest peak of ``|P m s^2|`` (the plant over its mass line) below ``fs/4`` of the grid
    and the smallest value of it between half that frequency and the peak."""
    f = plant.frequencies_hz
    g = np.abs(plant.response) * mass_kg * (2 * np.pi * f) ** 2
    sel = np.flatnonzero((f >= f_from_hz) & (f <= f[-1] / 2.0))
    if sel.size < 3:
        raise ValueError(f"plant.frequencies_hz: too few lines above {f_from_hz} Hz")
    # the first mode: the first local peak that rises 6 dB over the mass line
    peaks = [i for i in sel[1:-1] if g[i] >= g[i - 1] and g[i] >= g[i + 1] and g[i] > 2.0]
    k = peaks[0] if peaks else sel[np.argmax(g[sel])]
    below = np.flatnonzero((f >= f[k] / 2.0) & (f < f[k]))
    ka = below[np.argmin(g[below])] if below.size else k
    return float(f[k]), float(f[ka])


def _band(plant: Frd, band_hz: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    f = plant.frequencies_hz
    sel = (f >= band_hz[0]) & (f <= band_hz[1])
    if np.count_nonzero(sel) < 4:
        raise ValueError(f"band_hz: {band_hz} Hz holds fewer than 4 FRF lines")
    return f[sel], plant.response[sel]


def _rigid_ls(f: np.ndarray, p: np.ndarray, tau: float) -> tuple[float, float, float]:
    """``(a2, a3, rms)``: linear least squares of ``P C_ff = 1`` for one ``tau``."""
    basis = np.stack(
        [
            p * gain_polynomial(rigid_gains(1.0, 0.0, tau), f),
            p * gain_polynomial(rigid_gains(0.0, 1.0, tau), f),
        ],
        axis=1,
    )
    a = np.concatenate([basis.real, basis.imag])
    b = np.concatenate([np.ones(f.size), np.zeros(f.size)])
    x, *_ = np.linalg.lstsq(a, b, rcond=None)
    res = basis @ x - 1.0
    return float(x[0]), float(x[1]), float(np.sqrt(np.mean(np.abs(res) ** 2)))


def fit_rigid(
    plant: Frd, fs: float, band_hz: tuple[float, float], max_tau_samples: float = 10.0
) -> FfFit:
    """Rigid body ``a2, a3`` and delay ``tau`` (at most ``max_tau_samples / fs`` s) over
    ``band_hz``; see the module docstring."""
    f, p = _band(plant, band_hz)
    opt = minimize_scalar(
        lambda t: _rigid_ls(f, p, t)[2], bounds=(0.0, max_tau_samples / fs), method="bounded",
        options={"xatol": 1e-3 / fs},
    )  # fmt: skip
    tau = float(opt.x)
    a2, a3, rms = _rigid_ls(f, p, tau)
    nan = float("nan")
    return FfFit("rigid body", rigid_gains(a2, a3, tau), None, a2, a3, tau,
                 (nan, nan, nan, nan), band_hz, rms)  # fmt: skip


def filtered_response(x: np.ndarray, f_hz: np.ndarray, fs: float) -> np.ndarray:
    """``C_ff`` of parameter rows ``x (..., 7) = [a2, a3, tau, fz, zeta_z, fp, zeta_p]``."""
    x = np.asarray(x, float)
    gains = rigid_gains(x[..., 0], x[..., 1], x[..., 2])
    sos = filter_sos(x[..., 3], x[..., 4], x[..., 5], x[..., 6], fs)
    return ff_response(gains, sos, f_hz, fs)


def fit_rigid_filter(
    plant: Frd,
    fs: float,
    rigid: FfFit,
    resonance_hz: tuple[float, float],
    band_hz: tuple[float, float],
) -> FfFit:
    """Rigid body with the 2nd-order filter over ``band_hz`` (which should reach past the
    first ``resonance_hz = (resonance, anti-resonance)``), started from ``rigid``."""
    f, p = _band(plant, band_hz)
    fr, fa = resonance_hz
    ts = 1.0 / fs
    # coordinates of similar scale: a2 (N s/m), log a3, tau in samples, log frequencies/dampings
    x0 = np.array([rigid.a2, np.log(rigid.a3), rigid.tau_s / ts, np.log(fr), np.log(0.05),
                   np.log(fa), np.log(0.05)])  # fmt: skip
    lo = np.array([-50.0, np.log(rigid.a3 / 2), 0.0, np.log(fr / 3), np.log(0.002),
                   np.log(fa / 3), np.log(0.005)])  # fmt: skip
    hi = np.array([50.0, np.log(rigid.a3 * 2), 10.0, np.log(3 * fr), np.log(1.0),
                   np.log(3 * fa), np.log(1.0)])  # fmt: skip
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)

    def params(x: np.ndarray) -> np.ndarray:
        return np.array([x[0], np.exp(x[1]), x[2] * ts, np.exp(x[3]), np.exp(x[4]),
                         np.exp(x[5]), np.exp(x[6])])  # fmt: skip

    def residual(x: np.ndarray) -> np.ndarray:
        r = 1.0 - p * filtered_response(params(x), f, fs)
        return np.concatenate([r.real, r.imag])

    sol = least_squares(residual, x0, bounds=(lo, hi), x_scale="jac", max_nfev=2000)
    q = params(sol.x)
    rms = float(np.sqrt(np.mean(np.abs(1.0 - p * filtered_response(q, f, fs)) ** 2)))
    return FfFit(
        "rigid body + 2nd-order filter",
        rigid_gains(q[0], q[1], q[2]),
        filter_sos(q[3], q[4], q[5], q[6], fs),
        float(q[0]), float(q[1]), float(q[2]),
        (float(q[3]), float(q[4]), float(q[5]), float(q[6])),
        band_hz, rms,
    )  # fmt: skip
