"""GFORE-based-integrator (GFBI) controllers of seed 002 (§2-2-4, §3) in the generalised form.

The reference linear controller is :class:`~optimizer.families.industrial.IndustrialFamily`
(seed 002 Fig. 3-1, eqs. 3-1..3-4)::

    C(s) = kp (wt/wd) (s + wd)/(s + wt) · (1 + wi/s) · N(s),   N = prod of skewed notches

Its GFBI versions replace the integral action ``wi/s`` by ``wi · C_PI · R``: the GFORE ``R``
(``A_R = -w_r, B_R = w_r, C_R = 1, D_R = 0, A_rho = gamma``, ``w_r = w_c / sqrt(1 +
Theta_Dinf^2)``, seed eq. 2-20) followed by ``C_PI(s) = (w_c + s)/(w_c s)`` (eq. 2-18). The
error is the reset input in both sequences (seed §3-1: no lead in front of the reset), so in the
generalised form of Fig. 3-5 ``C_pre = 1`` and

* serial (Fig. 3-2, PGFBI · k_P · C_lead · C_lag · N in series)::

      C_post = kp (wt/wd) wi (s + wd)(s + wc) / (wc s (s + wt)) · N
      C_par  = kp (wt/wd) (s + wd)/(s + wt) · N

  the reset output passes through the lead;

* parallel (Fig. 3-4, eqs. 3-5: ``k_P,p = wi + wd``, ``w_i,p = wi wd``, ``k_D,p = 1``, the lag
  in every branch)::

      C_post = kp (wt/wd) wi wd (s + wc) / (wc s (s + wt)) · N
      C_par  = kp (wt/wd) (s + wi + wd)/(s + wt) · N

  the reset output bypasses the derivative action.

Replacing ``C_PI R`` by ``1/s`` gives back ``C`` in both sequences (tested), so the linear
parameters mean what they mean for the reference controller.

theta = the reference controller's ``[kp (N/m), fi (Hz), fd (Hz), ft (Hz), notches...]`` then
``gamma`` (reset matrix, -1 < gamma <= 1, linear axis) and ``fc`` (Hz, ``w_c = 2 pi fc``, the
phase-shift frequency, log axis). In a search ``fc`` is not free: it is set per candidate by the
seed's bisection on the resets per period (:mod:`optimizer.describing.gfbi_loop`).

All linear parts are Tustin-discretised (no prewarping) at ``fs``; the GFORE's base linear
system too (:func:`gfore_discrete`), as the drive executes it. The frequency-domain tools use
the continuous GFORE HOSIDFs with the discrete linear parts (seed §4-1-1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from hal.messages import ControllerMsg, NonlinearElement, ResetParams
from optimizer.describing.hosidf import gfore_hosidf
from optimizer.families.base import ControllerError, ControllerFamily, tustin_sos
from optimizer.families.industrial import IndustrialFamily
from optimizer.frf_data import sos_frequency_response

Sequence = Literal["serial", "parallel"]
SEQUENCES: tuple[str, ...] = ("serial", "parallel")

GAMMA_LOWER, GAMMA_UPPER = -0.6, 0.9
FC_LOWER_HZ, FC_UPPER_HZ = 1.0, 1000.0


@dataclass(frozen=True)
class GfbiSections:
    """Everything a batch of ``n`` GFBI candidates executes: discrete sections ``(n, k, 6)`` of
    ``C_post`` and ``C_par`` (``C_pre = 1``), the GFORE corner ``omega_r`` (rad/s) and
    ``gamma`` ``(n,)``."""

    post: np.ndarray
    par: np.ndarray
    omega_r: np.ndarray
    gamma: np.ndarray


def gfbi_omega_r(omega_c: np.ndarray, gamma: np.ndarray) -> np.ndarray:
    """Vectorised seed eq. 2-20: ``w_r = w_c / sqrt(1 + Theta_Dinf^2)`` (rad/s)."""
    t = 4.0 * (1.0 - gamma) / (np.pi * (1.0 + gamma))
    return omega_c / np.sqrt(1.0 + t * t)


def gfore_discrete(omega_r: np.ndarray, fs: float) -> tuple[np.ndarray, ...]:
    """Tustin map of the scalar GFORE base system ``(-w_r, w_r, 1, 0)`` at ``fs`` Hz:
    ``(a, b, c, d)`` each ``(n,)`` (``scipy.signal.cont2discrete(method='bilinear')``)."""
    h = np.asarray(omega_r, float) / (2.0 * fs)
    return (1.0 - h) / (1.0 + h), 2.0 * h / (1.0 + h), 1.0 / (1.0 + h), h / (1.0 + h)


def gfore_discrete_frf(omega_r: np.ndarray, f_hz: np.ndarray, fs: float) -> np.ndarray:
    """``R_bl(z) = c b / (z - a) + d`` of :func:`gfore_discrete`: ``omega_r (n,)`` (rad/s) and
    ``f_hz`` of any shape (Hz) -> ``(n, *f.shape)``."""
    a, b, c, d = (x[(...,) + (None,) * np.ndim(f_hz)] for x in gfore_discrete(omega_r, fs))
    z = np.exp(2j * np.pi * np.asarray(f_hz, float) / fs)
    return c * b / (z - a) + d


class GfbiFamily(ControllerFamily):
    """Serial or parallel GFBI controller; see the module docstring.

    ``linear`` is the reference linear controller (same ``fs``, notches and linear box).
    """

    integrators = 1

    def __init__(
        self,
        fs: float = 10_000.0,
        sequence: Sequence = "parallel",
        n_notches: int = 2,
        lower: np.ndarray | None = None,
        upper: np.ndarray | None = None,
    ) -> None:
        super().__init__(fs)
        if sequence not in SEQUENCES:
            raise ControllerError("sequence", f"must be one of {SEQUENCES}, got {sequence!r}")
        self.sequence = sequence
        d_lin = 4 + 4 * int(n_notches) if int(n_notches) == n_notches and n_notches >= 0 else 0
        lin_lo = None if lower is None else np.asarray(lower, float)[:d_lin]
        lin_hi = None if upper is None else np.asarray(upper, float)[:d_lin]
        self.linear = IndustrialFamily(fs, n_notches, lin_lo, lin_hi)
        self.names = (*self.linear.names, "gamma", "fc")
        lo = np.concatenate([self.linear.lower, [GAMMA_LOWER, FC_LOWER_HZ]])
        hi = np.concatenate([self.linear.upper, [GAMMA_UPPER, FC_UPPER_HZ]])
        self.lower = lo if lower is None else np.asarray(lower, float)
        self.upper = hi if upper is None else np.asarray(upper, float)
        for name, arr in (("lower", self.lower), ("upper", self.upper)):
            if arr.shape != (self.dim,) or not np.all(np.isfinite(arr)):
                raise ControllerError(name, f"expected {self.dim} finite bounds {self.names}")
        if not (-1.0 < self.lower[-2] and self.upper[-2] <= 1.0):
            raise ControllerError("lower.gamma", "the gamma box must lie in (-1, 1]")
        if self.lower[-1] <= 0:
            raise ControllerError("lower.fc", "must be > 0 Hz")
        bad = np.flatnonzero(self.lower >= self.upper)
        if bad.size:
            raise ControllerError(f"lower.{self.names[bad[0]]}", "must be below its upper bound")
        self.log_scale = np.ones(self.dim, dtype=bool)
        self.log_scale[-2] = False

    @property
    def i_gamma(self) -> int:
        return self.dim - 2

    @property
    def i_fc(self) -> int:
        return self.dim - 1

    def _check_specific(self, theta: np.ndarray) -> None:
        self.linear._check_specific(theta[:, : self.linear.dim])
        if np.any(theta[:, self.i_fc] >= self.fs / 2.0):
            raise ControllerError("theta.fc", f"must be < fs/2 = {self.fs / 2} Hz")

    # ------------------------------------------------------------------ structure
    def gfbi_sections(self, theta: np.ndarray) -> GfbiSections:
        """The generalised form of validated ``theta (n, d)``."""
        t = theta
        two_pi = 2.0 * np.pi
        kp, wi, wd, wt = t[:, 0], two_pi * t[:, 1], two_pi * t[:, 2], two_pi * t[:, 3]
        gamma, wc = t[:, self.i_gamma], two_pi * t[:, self.i_fc]
        zero, one = np.zeros_like(kp), np.ones_like(kp)
        g = kp * wt / wd
        notch_sos = self.linear.sections(t[:, : self.linear.dim])[:, 1:]  # after the PI biquad
        if self.sequence == "serial":
            post_num = (g * wi / wc)[:, None] * np.stack([one, wd + wc, wd * wc], axis=-1)
            par_num = g[:, None] * np.stack([zero, one, wd], axis=-1)
        else:
            post_num = (g * wi * wd / wc)[:, None] * np.stack([zero, one, wc], axis=-1)
            par_num = g[:, None] * np.stack([zero, one, wi + wd], axis=-1)
        post = tustin_sos(post_num, np.stack([one, wt, zero], axis=-1), self.fs)
        par = tustin_sos(par_num, np.stack([zero, one, wt], axis=-1), self.fs)
        return GfbiSections(
            post=np.concatenate([post[:, None], notch_sos], axis=1),
            par=np.concatenate([par[:, None], notch_sos], axis=1),
            omega_r=gfbi_omega_r(wc, gamma),
            gamma=gamma,
        )

    def sections(self, theta: np.ndarray) -> np.ndarray:
        raise ControllerError("sections", "a GFBI controller is not one LTI cascade")

    def parts_response(self, theta: np.ndarray, f_hz: np.ndarray) -> dict[str, np.ndarray]:
        """Discrete FRFs of ``post``, ``par`` and the GFORE base system ``r_bl`` at ``f_hz``
        (any shape, Hz): each ``(n, *f.shape)``; plus ``omega_r``, ``gamma`` ``(n,)``."""
        s = self.gfbi_sections(self.validate_theta(theta))
        f = np.asarray(f_hz, float)
        flat = f.ravel()
        n = s.post.shape[0]
        return {
            "post": sos_frequency_response(s.post, flat, self.fs).reshape((n, *f.shape)),
            "par": sos_frequency_response(s.par, flat, self.fs).reshape((n, *f.shape)),
            "r_bl": gfore_discrete_frf(s.omega_r, f, self.fs),
            "omega_r": s.omega_r,
            "gamma": s.gamma,
        }

    def frequency_response(self, theta: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
        """Base linear system ``C_post R_bl + C_par`` (N/m), ``(n, n_freq)``: the loop whose
        stability the certificate requires first."""
        p = self.parts_response(theta, f_hz)
        return p["post"] * p["r_bl"] + p["par"]

    def describing_response(self, theta: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
        """SIDF of the controller, ``C_post H_1 + C_par`` (N/m), ``(n, n_freq)``: the continuous
        GFORE's first-harmonic describing function with the discrete linear parts."""
        p = self.parts_response(theta, f_hz)
        w = 2.0 * np.pi * np.asarray(f_hz, float)
        return p["post"] * gfore_hosidf(p["omega_r"], p["gamma"], w, 1)[:, 0] + p["par"]

    def to_description(self, theta: np.ndarray, fs: float | None = None) -> ControllerMsg:
        """``C_pre = 1``, the discrete GFORE, ``C_post``, ``C_par`` of one ``theta (d,)``."""
        t = self.one_theta(theta, fs)
        s = self.gfbi_sections(self.validate_theta(t))
        a, b, c, d = (float(x[0]) for x in gfore_discrete(s.omega_r, self.fs))
        reset = ResetParams(
            a=np.array([[a]]),
            b=np.array([[b]]),
            c=np.array([[c]]),
            d=np.array([[d]]),
            a_rho=np.array([[float(s.gamma[0])]]),
        )
        return ControllerMsg(
            fs_hz=self.fs,
            nonlinear=NonlinearElement(kind="reset", params=reset),
            c_post=s.post[0],
            c_par=s.par[0],
        )

    def with_fc(self, theta: np.ndarray, fc_hz: np.ndarray) -> np.ndarray:
        """``theta (n, d)`` with its ``fc`` column set to ``fc_hz (n,)`` (clipped to the box)."""
        t = np.array(np.atleast_2d(theta), dtype=float)
        t[:, self.i_fc] = np.clip(fc_hz, self.lower[self.i_fc], self.upper[self.i_fc])
        return t
