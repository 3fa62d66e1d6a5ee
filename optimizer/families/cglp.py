"""Linear feedback with an optional CgLp reset element and 2nd-order shaping filters (seed 004 §3).

Linear part (the industrial form: gain · PI · lead-lag, plus a 2nd-order low-pass), in
loop-shape coordinates anchored on the measured mass ``m`` (kg), so every coordinate is a
ratio to the crossover ``fc``::

    C_lin(s) = kp (s + wi)/s · (wt/wd) (s + wd)/(s + wt) · wl^2/(s^2 + 1.4 wl s + wl^2)
    wi = r_i wc, wd = r_d wc, wt = r_t wc, wl = r_lp wc,  kp: |C_lin(j wc)| = m wc^2

(``|C_lin P| = 1`` at ``fc`` on the mass line ``1/(m s^2)``).

CgLp (Saikumar et al. 2019; seed 004 ref. [7]: the lead-lag and the direct feed-through
localise the phase lead): a resetting lag-lead filter ``R`` with base linear system
``(s/wl_r + 1)/(s/w_r + 1)``, i.e. ``A_R = -w_r, B_R = w_r, C_R = 1 - w_r/wl_r,
D_R = w_r/wl_r`` and reset ``x <- gamma x`` at each zero crossing of ``e``, followed by the
linear lead-lag ``(s/w_r + 1)/(s/wl_r + 1)``, so the base linear system of the pair is 1 (the
linear loop is the base loop) and its SIDF keeps the gain near 1 with a phase lead between
``w_r = r_r wc`` and ``wl_r = b_cg w_r``.

Shaping filters (up to two): ``(s^2 + 2 zeta sqrt(g) w s + w^2) / (s^2 + 2 zeta/sqrt(g) w s
+ w^2)`` at ``f_s`` Hz: gain ``g`` at ``f_s`` and 1 far from it, i.e. ``|S_fb|`` pushed down by
about ``g`` in that band.

Generalised form (DESIGN.md §3.2): ``C_pre = 1``, ``N`` = the reset element (Tustin at the
axis rate), ``C_post`` = linear part · lead-lag · shaping filters, ``C_par = 0``; without the
reset element everything is one LTI cascade. The frequency-domain tools use the continuous
reset element's HOSIDFs with the discrete linear parts, as for the GFBI (seed 002 §4-1-1).

theta = ``[fc (Hz), r_i, r_d, r_t, r_lp]`` + (with reset) ``[gamma, r_r, b_cg]`` + per
shaping filter ``[f_s (Hz), g_s, zeta_s]``.
"""

from __future__ import annotations

import numpy as np

from hal.messages import ControllerMsg, NonlinearElement, ResetParams
from optimizer.describing.hosidf import gfore_hosidf
from optimizer.families.base import ControllerError, ControllerFamily, tustin_sos
from optimizer.frf_data import sos_frequency_response

__all__ = ["CglpFamily", "reset_discrete", "LP_ZETA"]

LP_ZETA = 0.7
LIN_NAMES = ("fc", "r_i", "r_d", "r_t", "r_lp")
LIN_LOWER = np.array([30.0, 0.02, 0.1, 1.2, 2.0])
LIN_UPPER = np.array([400.0, 0.5, 0.9, 10.0, 20.0])
RESET_NAMES = ("gamma", "r_r", "b_cg")
RESET_LOWER = np.array([-0.5, 0.05, 1.5])
RESET_UPPER = np.array([0.95, 2.0, 30.0])
SHAPE_LOWER = np.array([1.0, 1.0, 0.05])
SHAPE_UPPER = np.array([2000.0, 10.0, 1.0])


def reset_discrete(
    omega_r: np.ndarray, c_r: np.ndarray, d_r: np.ndarray, fs: float
) -> tuple[np.ndarray, ...]:
    """Tustin map at ``fs`` Hz of the scalar base systems ``(-w_r, w_r, c_r, d_r)`` (rad/s):
    ``(a, b, c, d)`` each ``(n,)``, the realisation ``scipy.signal.cont2discrete(method=
    'bilinear')`` returns."""
    h = np.asarray(omega_r, float) / (2.0 * fs)
    c_r, d_r = np.asarray(c_r, float), np.asarray(d_r, float)
    return (1.0 - h) / (1.0 + h), 2.0 * h / (1.0 + h), c_r / (1.0 + h), d_r + c_r * h / (1.0 + h)


class CglpFamily(ControllerFamily):
    """See the module docstring. ``mass_kg`` anchors the gain; ``reset`` adds the CgLp;
    ``shape_boxes_hz`` gives one ``(f_lo, f_hi)`` frequency box (Hz) per shaping filter."""

    integrators = 1

    def __init__(
        self,
        fs: float,
        mass_kg: float,
        reset: bool = True,
        shape_boxes_hz: tuple[tuple[float, float], ...] = (),
        lower: np.ndarray | None = None,
        upper: np.ndarray | None = None,
    ) -> None:
        super().__init__(fs)
        if not (np.isfinite(mass_kg) and mass_kg > 0):
            raise ControllerError("mass_kg", f"must be finite and > 0 kg, got {mass_kg}")
        if len(shape_boxes_hz) > 2:
            raise ControllerError("shape_boxes_hz", "at most two shaping filters")
        self.mass_kg = float(mass_kg)
        self.reset = bool(reset)
        self.n_shape = len(shape_boxes_hz)
        names = list(LIN_NAMES)
        lo, hi = [LIN_LOWER], [LIN_UPPER]
        if self.reset:
            names += RESET_NAMES
            lo.append(RESET_LOWER)
            hi.append(RESET_UPPER)
        for k, (a, b) in enumerate(shape_boxes_hz):
            if not (0 < a < b < fs / 2):
                raise ControllerError(f"shape_boxes_hz[{k}]", f"need 0 < f_lo < f_hi < {fs / 2}")
            names += [f"f_s{k + 1}", f"g_s{k + 1}", f"zeta_s{k + 1}"]
            lo.append(np.array([a, SHAPE_LOWER[1], SHAPE_LOWER[2]]))
            hi.append(np.array([b, SHAPE_UPPER[1], SHAPE_UPPER[2]]))
        self.names = tuple(names)
        default_lo, default_hi = np.concatenate(lo), np.concatenate(hi)
        self.lower = np.array(default_lo if lower is None else lower, float)
        self.upper = np.array(default_hi if upper is None else upper, float)
        for name, arr in (("lower", self.lower), ("upper", self.upper)):
            if arr.shape != (self.dim,) or not np.all(np.isfinite(arr)):
                raise ControllerError(name, f"expected {self.dim} finite bounds {self.names}")
        bad = np.flatnonzero(self.lower >= self.upper)
        if bad.size:
            raise ControllerError(f"lower.{self.names[bad[0]]}", "must be below its upper bound")
        self.log_scale = np.ones(self.dim, dtype=bool)
        if self.reset:
            self.log_scale[self.i_gamma] = False
            if not (-1.0 < self.lower[self.i_gamma] and self.upper[self.i_gamma] <= 1.0):
                raise ControllerError("lower.gamma", "the gamma box must lie in (-1, 1]")
        if np.any(self.lower[~self.log_scale] <= -1) or np.any(self.lower[self.log_scale] <= 0):
            raise ControllerError("lower", "log-scaled bounds must be > 0")

    @property
    def i_gamma(self) -> int:
        return len(LIN_NAMES)

    def corner_problems(self, theta: np.ndarray) -> np.ndarray:
        """Per row of ``theta (n, d)``: the index+1 of the first corner at or above 0.45 fs
        (0: none), in the order lead-lag pole, low-pass, CgLp lead-lag pole; a search marks
        such candidates infeasible instead of failing."""
        t = np.atleast_2d(np.asarray(theta, float))
        wc = t[:, 0]
        corners = [t[:, 3] * wc, t[:, 4] * wc]
        if self.reset:
            corners.append(t[:, self.i_gamma + 1] * t[:, self.i_gamma + 2] * wc)
        bad = np.stack(corners, axis=1) >= 0.45 * self.fs
        return np.where(bad.any(axis=1), np.argmax(bad, axis=1) + 1, 0)

    def _check_specific(self, theta: np.ndarray) -> None:
        problem = self.corner_problems(theta)
        if np.any(problem):
            name = ("r_t", "r_lp", "b_cg")[int(problem[problem > 0][0]) - 1]
            raise ControllerError(
                f"theta.{name}", f"puts a corner above 0.45 fs = {0.45 * self.fs} Hz"
            )

    # ------------------------------------------------------------------ structure
    def _continuous_parts(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous ``(num, den)`` ``(n, k, 3)`` of the linear sections of ``C_post`` (or of
        the whole LTI controller without reset): gain·PI·lead-lag, low-pass, lead-lag of the
        CgLp, shaping filters."""
        two_pi = 2.0 * np.pi
        wc = two_pi * t[:, 0]
        wi, wd, wt, wl = (t[:, k] * wc for k in (1, 2, 3, 4))
        zero, one = np.zeros_like(wc), np.ones_like(wc)
        s = 1j * wc
        shape = np.abs((s + wi) / s * (wt / wd) * (s + wd) / (s + wt))
        shape *= np.abs(wl**2 / (s**2 + 2 * LP_ZETA * wl * s + wl**2))
        kp = self.mass_kg * wc**2 / shape
        g = kp * wt / wd
        num = [np.stack([g, g * (wi + wd), g * wi * wd], -1), np.stack([zero, zero, wl**2], -1)]
        den = [np.stack([one, wt, zero], -1), np.stack([one, 2 * LP_ZETA * wl, wl**2], -1)]
        j = len(LIN_NAMES)
        if self.reset:
            wr = t[:, j + 1] * wc
            wlr = t[:, j + 2] * wr
            num.append(np.stack([zero, wlr / wr, wlr], -1))  # (wl_r/w_r)(s + w_r)/(s + wl_r)
            den.append(np.stack([zero, one, wlr], -1))
            j += len(RESET_NAMES)
        for _ in range(self.n_shape):
            w, gs, z = two_pi * t[:, j], t[:, j + 1], t[:, j + 2]
            num.append(np.stack([one, 2 * z * np.sqrt(gs) * w, w**2], -1))
            den.append(np.stack([one, 2 * z / np.sqrt(gs) * w, w**2], -1))
            j += 3
        return np.stack(num, axis=1), np.stack(den, axis=1)

    def sections(self, theta: np.ndarray) -> np.ndarray:
        """Discrete ``(n, k, 6)`` of the linear sections (``C_post``; the whole controller
        without reset)."""
        num, den = self._continuous_parts(theta)
        return tustin_sos(num, den, self.fs)

    def reset_params(self, theta: np.ndarray) -> dict[str, np.ndarray]:
        """Continuous reset element per candidate: ``omega_r`` (rad/s), ``gamma``, ``c_r``,
        ``d_r``, each ``(n,)``."""
        if not self.reset:
            raise ControllerError("reset", "this family has no reset element")
        j = self.i_gamma
        wr = 2 * np.pi * theta[:, 0] * theta[:, j + 1]
        d_r = 1.0 / theta[:, j + 2]
        return {"omega_r": wr, "gamma": theta[:, j], "c_r": 1.0 - d_r, "d_r": d_r}

    def parts_response(self, theta: np.ndarray, f_hz: np.ndarray) -> dict[str, np.ndarray]:
        """Discrete FRFs of ``post``, ``par`` (0) and the reset element's base system ``r_bl``
        at ``f_hz`` (any shape, Hz): ``(n, *f.shape)``; plus the :meth:`reset_params`."""
        t = self.validate_theta(theta)
        f = np.asarray(f_hz, float)
        n = t.shape[0]
        post = sos_frequency_response(self.sections(t), f.ravel(), self.fs).reshape((n, *f.shape))
        rp = self.reset_params(t)
        a, b, c, d = (x[(...,) + (None,) * f.ndim] for x in
                      reset_discrete(rp["omega_r"], rp["c_r"], rp["d_r"], self.fs))  # fmt: skip
        z = np.exp(2j * np.pi * f / self.fs)
        return {"post": post, "par": np.zeros_like(post), "r_bl": c * b / (z - a) + d, **rp}

    def frequency_response(self, theta: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
        """``C`` (N/m) of the base linear system, ``(n, n_freq)``: what the Nyquist test sees."""
        if not self.reset:
            return super().frequency_response(theta, f_hz)
        p = self.parts_response(theta, f_hz)
        return p["post"] * p["r_bl"] + p["par"]

    def hosidf(self, theta: np.ndarray, omega: np.ndarray, n_max: int) -> np.ndarray:
        """HOSIDFs ``(n, n_max, n_w)`` of the continuous reset lag-lead at ``omega`` (rad/s):
        ``c_r`` times the GFORE's, plus ``d_r`` on the first harmonic (the feed-through does
        not reset)."""
        rp = self.reset_params(self.validate_theta(theta))
        h = gfore_hosidf(rp["omega_r"], rp["gamma"], omega, n_max) * rp["c_r"][:, None, None]
        h[:, 0] += rp["d_r"][:, None]
        return h

    def describing_response(self, theta: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
        """SIDF of the controller, ``C_post H_1 + C_par`` (N/m), ``(n, n_freq)``."""
        if not self.reset:
            return self.frequency_response(theta, f_hz)
        p = self.parts_response(theta, f_hz)
        h1 = self.hosidf(theta, 2 * np.pi * np.asarray(f_hz, float), 1)[:, 0]
        return p["post"] * h1 + p["par"]

    def to_description(self, theta: np.ndarray, fs: float | None = None) -> ControllerMsg:
        """One ``theta (d,)`` as the drive runs it (feedforward left at its defaults)."""
        t = self.validate_theta(self.one_theta(theta, fs))
        sos = self.sections(t)[0]
        if not self.reset:
            return ControllerMsg(fs_hz=self.fs, c_pre=sos)
        rp = self.reset_params(t)
        a, b, c, d = (
            float(x[0]) for x in reset_discrete(rp["omega_r"], rp["c_r"], rp["d_r"], self.fs)
        )
        reset = ResetParams(
            a=np.array([[a]]), b=np.array([[b]]), c=np.array([[c]]), d=np.array([[d]]),
            a_rho=np.array([[float(rp["gamma"][0])]]),
        )  # fmt: skip
        return ControllerMsg(
            fs_hz=self.fs, nonlinear=NonlinearElement(kind="reset", params=reset), c_post=sos
        )
