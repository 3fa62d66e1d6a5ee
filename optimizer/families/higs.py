"""HIGS-based lead-lag controller of seed 001 (§2.1, §3, Table 1) and its two comparison families.

Structure (``u = C_ll (e + I_H(e))``, a PI-type lead-lag whose integrator is the HIGS-based
integrator of seed 001 Fig. 2)::

    e ──▶ C_m ──▶ F ──▶ HIGS(omega_h, k_h) ──▶ F^-1 ──▶ omega_i/s · C_ll ──┬──▶ (+) ──▶ u
     └──────────────────────────▶ C_ll ─────────────────────────────────────┘

* ``C_ll(s) = k (1 + s/w_lead) / (1 + s/w_lag)``: the lead-lag (seed 001 eq. 5); its lag pole is
  the seed's first-order low-pass. ``k`` (N/m) is its gain below the lead.
* ``C_m(s) = (1 + s/omega_z) / (1 + s/W)``: the magnitude pre-filter, ``omega_z =
  sqrt(1 + 16/pi^2) omega_h / k_h`` (DESIGN.md §5.5), tamed by a pole at the fixed high ``W`` so
  that it can be executed (the seed's ``1 + s/omega_z`` is improper).
* ``F(s) = w_f^2 (s + W)^2 / (W^2 (s + w_f)^2)``: the frequency-lifting filter (seed 001 eq. 6)
  with fixed high zeros ``W`` (``lift_zero_hz``) and tunable poles ``w_f``; unit DC gain.
* HIGS with ``k_h = 1`` (no loss of generality, seed 001 §3) and tuned ``omega_h``.
* ``omega_i / s``: the integrator ``C*`` of seed 001 Fig. 2. Because ``C_m · HIGS`` has a
  describing function of magnitude ``~k_h`` at all frequencies, the integral path is
  ``~ omega_i / s`` in magnitude with a phase lag of 38 deg instead of 90 deg above ``omega_h``.

In the controller message: ``c_pre = C_m F``, ``nonlinear = higs``, ``c_post = F^-1 omega_i C_ll
/ s``, ``c_par = C_ll``. Putting ``C_ll`` behind the HIGS (instead of in front of the split) keeps
the HIGS input the filtered servo error, as for the integrator it replaces.

theta (all frequencies in Hz, ``omega = 2 pi f``): ``[k (N/m), f_lead, f_lag, f_h, f_i, f_lift]``
(``HigsFamily``, ESC-HIGS, seed 001 Table 1); without ``f_lift`` for ``HigsFamily(lifting=False)``
(FBA-HIGS: the describing-function tuner cannot tune ``F``, so it is omitted); and
``[k, f_lead, f_lag, f_i]`` for :class:`LeadLagPiFamily` (FBA-linear, ``C_ll (1 + omega_i/s)``).

Default box: seed 001 Table 1 upper bounds are normalised (``x pi`` rad/sample, i.e.
``x fs/2`` Hz): lead 75 Hz, lag 656 Hz, ``f_h`` 50 Hz, ``f_i`` 50 Hz, lifting poles 1250 Hz at
10 kHz. The wb-ref stage (1.5 kg) reaches a higher bandwidth than the paper's axis, so the box is
widened ~2x: ``k`` 1e4..5e6 N/m, ``f_lead`` 5..150 Hz, ``f_lag`` 100..1500 Hz, ``f_h`` 2..100 Hz,
``f_i`` 2..100 Hz, ``f_lift`` 20..2500 Hz; all log-scaled (the seed's lower bounds of 0 cannot be
log-scaled and make filters degenerate). ``W`` defaults to ``0.4 fs`` (the seed's value is
illegible in our copy: "sufficiently large so as not to affect the low-pass behaviour of F").

Parallel lag (``HigsFamily(parallel_lag=True)``, ESC-HIGS of the comparison): ``C_par = C_ll
(s + eps + omega_p) / (s + eps)``, a seventh parameter ``f_p`` (default box 1..200 Hz) and the
fixed ``eps = 2 pi leak_hz`` (0.5 Hz). Why: the 25 Hz base-frame mode needs integral action at
low frequency, and the HIGS-based integrator can provide little of it under the circle
certificate (its gain ``omega_i`` must stay small for ``1/k_h + Re G > 0``); linear integral
action in parallel is part of the linear loop, so the circle criterion still applies unchanged to
``G`` (HIGS output to HIGS input) with ``P C_par`` in its closed loop. A lag instead of a pure
integrator: a second integrator next to the one in ``C_post`` would cancel it in ``G`` and
leave an unobservable marginally stable mode in the controller, and the critical-case argument
of the certificate (``G -> K/(j w)``, ``K = omega_i / (1 + omega_p/eps) > 0``) would no longer
hold. Below ``eps`` the HIGS-based integrator alone removes static errors (slowly: with a large
``f_p / leak_hz`` the last nanometres creep off with a time constant ``~ 1/K``).
:class:`HigsShapeFamily` is the same family in loop-shape coordinates (its docstring says why).

All filters are Tustin-discretised without prewarping; :meth:`HigsFamily.linear_parts` returns the
responses of exactly the sections :meth:`HigsFamily.to_description` emits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hal.messages import ControllerMsg, HigsParams, NonlinearElement
from optimizer.describing.higs_df import higs_df
from optimizer.families.base import ControllerError, ControllerFamily, tustin_sos
from optimizer.frf_data import sos_frequency_response

#: ``omega_z k_h / omega_h`` of the magnitude pre-filter (DESIGN.md §5.5).
PREFILTER_RATIO = float(np.sqrt(1.0 + 16.0 / np.pi**2))

HIGS_NAMES = ("k", "f_lead", "f_lag", "f_h", "f_i", "f_lift")
HIGS_LOWER = np.array([1e4, 5.0, 100.0, 2.0, 2.0, 20.0])
HIGS_UPPER = np.array([5e6, 150.0, 1500.0, 100.0, 100.0, 2500.0])
#: the parallel lag of ``HigsFamily(parallel_lag=True)``: name and default bounds (Hz)
PAR_NAME, PAR_LOWER, PAR_UPPER = "f_p", 1.0, 200.0
#: default corner (Hz) of the parallel lag's pole: far below the FRF grid (10 Hz) and the
#: base-frame mode (25 Hz), its time constant (0.32 s) longer than the 200 ms window
PAR_LEAK_HZ = 0.5
LINEAR_NAMES = ("k", "f_lead", "f_lag", "f_i")
_LINEAR_COLS = [0, 1, 2, 4]


def tustin_first_order(num: np.ndarray, den: np.ndarray, fs: float) -> np.ndarray:
    """Tustin map of first-order continuous sections ``(c1 s + c0) / (d1 s + d0)`` (s in rad/s).

    num, den: ``(..., 2)`` as ``[c1, c0]``; fs in Hz. Returns ``(..., 6)`` sections
    ``[b0 b1 0 1 a1 0]``, so no pole/zero pair at ``z = -1`` appears (a first-order filter in
    :func:`tustin_sos` would carry one, cancelled only in exact arithmetic).
    """
    k = 2.0 * fs
    num = np.asarray(num, float)
    den = np.asarray(den, float)
    b0, b1 = num[..., 0] * k + num[..., 1], num[..., 1] - num[..., 0] * k
    a0, a1 = den[..., 0] * k + den[..., 1], den[..., 1] - den[..., 0] * k
    z = np.zeros_like(b0)
    return np.stack([b0 / a0, b1 / a0, z, np.ones_like(b0), a1 / a0, z], axis=-1)


def _check_below_nyquist(family: ControllerFamily, theta: np.ndarray) -> None:
    for j, name in enumerate(family.names):
        if name.startswith("f_") and np.any(theta[:, j] >= family.fs / 2.0):
            raise ControllerError(f"theta.{name}", f"must be < fs/2 = {family.fs / 2} Hz")


def _lead_lag(k: np.ndarray, w_lead: np.ndarray, w_lag: np.ndarray, fs: float) -> np.ndarray:
    """``C_ll`` as one first-order section ``(n, 6)``."""
    num = np.stack([k / w_lead, k], axis=-1)
    den = np.stack([1.0 / w_lag, np.ones_like(k)], axis=-1)
    return tustin_first_order(num, den, fs)


def _integrating_lead_lag(
    k: np.ndarray, w_lead: np.ndarray, w_lag: np.ndarray, w_i: np.ndarray, fs: float
) -> np.ndarray:
    """``omega_i C_ll / s`` as one biquad ``(n, 6)``: pole at ``z = 1`` and at the lag."""
    zero = np.zeros_like(k)
    num = np.stack([zero, k * w_i / w_lead, k * w_i], axis=-1)
    den = np.stack([1.0 / w_lag, np.ones_like(k), zero], axis=-1)
    return tustin_sos(num, den, fs)


@dataclass(frozen=True)
class HigsSections:
    """Discrete sections of a stack of candidates, each ``(n, n_sections, 6)`` at ``fs``."""

    pre: np.ndarray
    post: np.ndarray
    par: np.ndarray
    omega_h: np.ndarray  # (n,) rad/s
    k_h: float


@dataclass(frozen=True)
class HigsParts:
    """Responses ``(n, n_freq)`` of the linear parts: ``pre`` (e -> HIGS input), ``post`` (HIGS
    output -> u) and ``par`` (e -> u, parallel path); ``omega_h`` (n,) rad/s, ``k_h``."""

    pre: np.ndarray
    post: np.ndarray
    par: np.ndarray
    omega_h: np.ndarray
    k_h: float


def higs_df_stack(omega: np.ndarray, omega_h: np.ndarray, k_h: float) -> np.ndarray:
    """HIGS describing function for candidates ``omega_h (n,)`` (rad/s) at ``omega (m,)`` rad/s.

    Uses the homogeneity ``D(omega; omega_h, k_h) = k_h D(k_h omega / omega_h; 1, 1)``.
    """
    x = k_h * np.asarray(omega, float)[None, :] / np.asarray(omega_h, float)[:, None]
    return k_h * higs_df(x, 1.0, 1.0)


class HigsFamily(ControllerFamily):
    """Lead-lag with a HIGS-based integrator (module docstring). ``lifting=False`` drops ``F``
    (the FBA-HIGS comparison controller); ``lift_zero_hz`` is the fixed high frequency ``W`` (Hz)
    of the lifting-filter zeros and of the pre-filter's taming pole; ``k_h`` the HIGS sector gain.
    """

    integrators = 1

    def __init__(
        self,
        fs: float = 10_000.0,
        lifting: bool = True,
        lower: np.ndarray | None = None,
        upper: np.ndarray | None = None,
        lift_zero_hz: float | None = None,
        k_h: float = 1.0,
        parallel_lag: bool = False,
        leak_hz: float = PAR_LEAK_HZ,
    ) -> None:
        super().__init__(fs)
        self.lifting = bool(lifting)
        self.parallel_lag = bool(parallel_lag)
        n = 6 if self.lifting else 5
        names, lo, hi = HIGS_NAMES[:n], HIGS_LOWER[:n], HIGS_UPPER[:n]
        if self.parallel_lag:
            names = (*names, PAR_NAME)
            lo, hi = np.append(lo, PAR_LOWER), np.append(hi, PAR_UPPER)
        self.names = names
        self._set_box(lo, hi, lower, upper)
        if not (np.isfinite(leak_hz) and 0 < leak_hz < self.fs / 2.0):
            raise ControllerError("leak_hz", f"must be in (0, fs/2 = {self.fs / 2}) Hz")
        self.leak_hz = float(leak_hz)
        w_hz = 0.4 * self.fs if lift_zero_hz is None else float(lift_zero_hz)
        if not (np.isfinite(w_hz) and 0 < w_hz < self.fs / 2.0):
            raise ControllerError("lift_zero_hz", f"must be in (0, fs/2 = {self.fs / 2}) Hz")
        self.lift_zero_hz = w_hz
        if not (np.isfinite(k_h) and k_h > 0):
            raise ControllerError("k_h", f"must be finite and > 0, got {k_h}")
        self.k_h = float(k_h)

    def _check_specific(self, theta: np.ndarray) -> None:
        _check_below_nyquist(self, theta)
        w_top = 2.0 * np.pi * self.lift_zero_hz
        wz = PREFILTER_RATIO * 2.0 * np.pi * theta[:, 3] / self.k_h
        if np.any(wz >= w_top):
            raise ControllerError(
                "theta.f_h", f"pre-filter zero must stay below lift_zero_hz = {self.lift_zero_hz}"
            )
        if self.lifting and np.any(theta[:, 5] >= self.lift_zero_hz):
            raise ControllerError("theta.f_lift", f"must be < lift_zero_hz = {self.lift_zero_hz}")

    # ------------------------------------------------------------------ sections
    def higs_sections(self, theta: np.ndarray) -> HigsSections:
        """Discrete ``c_pre``, ``c_post``, ``c_par`` of ``theta (n, d)`` and the HIGS settings."""
        t = self.validate_theta(theta)
        two_pi = 2.0 * np.pi
        k, w_lead, w_lag = t[:, 0], two_pi * t[:, 1], two_pi * t[:, 2]
        w_h, w_i = two_pi * t[:, 3], two_pi * t[:, 4]
        big = np.full_like(k, two_pi * self.lift_zero_hz)
        one = np.ones_like(k)
        wz = PREFILTER_RATIO * w_h / self.k_h
        pre = [
            tustin_first_order(np.stack([1 / wz, one], -1), np.stack([1 / big, one], -1), self.fs)
        ]
        post = []
        if self.lifting:
            wf = two_pi * t[:, 5]
            g = wf**2 / big**2
            zeros = np.stack([one, 2 * big, big**2], -1)
            poles = np.stack([one, 2 * wf, wf**2], -1)
            pre.append(tustin_sos(g[:, None] * zeros, poles, self.fs))
            post.append(tustin_sos(poles / g[:, None], zeros, self.fs))
        post.append(_integrating_lead_lag(k, w_lead, w_lag, w_i, self.fs))
        par = [_lead_lag(k, w_lead, w_lag, self.fs)]
        if self.parallel_lag:
            # (s + eps + w_p) / (s + eps): ~ 1 + w_p/s above eps, DC gain 1 + w_p/eps
            w_p, eps = two_pi * t[:, -1], two_pi * self.leak_hz * one
            par.append(
                tustin_first_order(
                    np.stack([one, eps + w_p], -1), np.stack([one, eps], -1), self.fs
                )
            )
        par = np.stack(par, axis=1)
        return HigsSections(
            pre=np.stack(pre, axis=1),
            post=np.stack(post, axis=1),
            par=par,
            omega_h=w_h,
            k_h=self.k_h,
        )

    def sections(self, theta: np.ndarray) -> np.ndarray:
        raise ControllerError(
            "sections", "a HIGS controller is not one LTI cascade; use higs_sections()"
        )

    # ------------------------------------------------------------------ responses
    def linear_parts(self, theta: np.ndarray, f_hz: np.ndarray) -> HigsParts:
        """Responses of ``c_pre``, ``c_post``, ``c_par`` at ``f_hz`` (Hz, > 0), ``(n, n_freq)``."""
        s = self.higs_sections(theta)
        f = np.asarray(f_hz, float)
        return HigsParts(
            pre=sos_frequency_response(s.pre, f, self.fs),
            post=sos_frequency_response(s.post, f, self.fs),
            par=sos_frequency_response(s.par, f, self.fs),
            omega_h=s.omega_h,
            k_h=s.k_h,
        )

    def describing_response(self, theta: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
        """Controller response with the HIGS replaced by its describing function (N/m).

        ``C_par + C_pre D(2 pi f) C_post``, ``(n, n_freq)``; an approximation (first harmonic
        only), never a stability guarantee. f_hz in Hz, > 0.
        """
        f = np.asarray(f_hz, float)
        if f.ndim != 1 or not np.all(np.isfinite(f) & (f > 0)):
            raise ControllerError("f_hz", "expected a 1-D array of finite frequencies > 0 Hz")
        p = self.linear_parts(theta, f)
        d = higs_df_stack(2.0 * np.pi * f, p.omega_h, p.k_h)
        return p.par + p.pre * d * p.post

    def frequency_response(self, theta: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
        """The describing-function response (:meth:`describing_response`): what an FRF-only
        tuner such as the FBA sees of this family. Not a stability certificate — use
        :func:`optimizer.feasibility.circle.higs_certificate` for that."""
        return self.describing_response(theta, f_hz)

    def to_description(self, theta: np.ndarray, fs: float | None = None) -> ControllerMsg:
        """The drive's description of one ``theta (d,)``; fs (Hz) must equal the family's."""
        t = self.one_theta(theta, fs)
        s = self.higs_sections(t[None, :])
        return ControllerMsg(
            fs_hz=self.fs,
            c_pre=s.pre[0],
            nonlinear=NonlinearElement(
                kind="higs", params=HigsParams(omega_h_rad_s=float(s.omega_h[0]), k_h=s.k_h)
            ),
            c_post=s.post[0],
            c_par=s.par[0],
        )


class LeadLagPiFamily(ControllerFamily):
    """FBA-linear comparison controller: ``C_ll(s) (1 + omega_i/s)`` with the linear integrator
    in place of the HIGS-based one. ``theta = [k (N/m), f_lead, f_lag, f_i]`` (Hz); same box as
    :class:`HigsFamily` for those parameters. One biquad in ``c_pre``."""

    names = LINEAR_NAMES
    integrators = 1

    def __init__(
        self,
        fs: float = 10_000.0,
        lower: np.ndarray | None = None,
        upper: np.ndarray | None = None,
    ) -> None:
        super().__init__(fs)
        self._set_box(HIGS_LOWER[_LINEAR_COLS], HIGS_UPPER[_LINEAR_COLS], lower, upper)

    def _check_specific(self, theta: np.ndarray) -> None:
        _check_below_nyquist(self, theta)

    def sections(self, theta: np.ndarray) -> np.ndarray:
        two_pi = 2.0 * np.pi
        k, w_lead, w_lag, w_i = theta[:, 0], *(two_pi * theta[:, 1:4].T)
        zero = np.zeros_like(k)
        num = np.stack([k / w_lead, k * (1.0 + w_i / w_lead), k * w_i], axis=-1)
        den = np.stack([1.0 / w_lag, np.ones_like(k), zero], axis=-1)
        return tustin_sos(num, den, self.fs)[:, None, :]


#: :class:`HigsShapeFamily` coordinates: crossover ``fc`` (Hz) on the mass line and every other
#: frequency as a ratio to it (``f_x = r_x fc``); the last one only with the parallel lag
SHAPE_HIGS_NAMES = ("fc", "r_lead", "r_lag", "r_h", "r_i", "r_lift", "r_p")
SHAPE_HIGS_LOWER = np.array([50.0, 0.05, 1.0, 0.02, 0.01, 0.1, 0.005])
SHAPE_HIGS_UPPER = np.array([400.0, 2.0, 10.0, 2.0, 1.0, 8.0, 1.0])


class HigsShapeFamily(ControllerFamily):
    """:class:`HigsFamily` (with the lifting filter) in loop-shape coordinates, for the tuner.

    ``theta = [fc, r_lead, r_lag, r_h, r_i, r_lift(, r_p)]``: ``f_lead = r_lead fc`` and so on
    for ``f_lag``, ``f_h``, ``f_i``, ``f_lift`` (and ``f_p`` with ``parallel_lag``), and the gain
    ``k`` set so that the lead-lag crosses the rigid-body mass line at ``fc``:
    ``|C_ll(j w_c)| = m w_c^2`` (``m`` = ``mass_kg`` from the FRF). Why: in the raw
    ``[k, f_lead, ...]`` box the gain and every corner grow together with the bandwidth, so the
    certified set is a thin curved sheet and DIRECT spends its budget on the empty corners of the
    box (the same reason as :class:`~optimizer.baselines.loop_shaping.LoopShapePidFamily` for
    the ESC-linear PID). The controller set is the same: :meth:`raw_theta` maps one-to-one onto
    :class:`HigsFamily`'s ``theta``, whose sections, certificate and description are used as is.
    """

    integrators = 1

    def __init__(
        self,
        fs: float,
        mass_kg: float,
        lower: np.ndarray | None = None,
        upper: np.ndarray | None = None,
        parallel_lag: bool = True,
        lift_zero_hz: float | None = None,
        k_h: float = 1.0,
        leak_hz: float = PAR_LEAK_HZ,
    ) -> None:
        super().__init__(fs)
        if not (np.isfinite(mass_kg) and mass_kg > 0):
            raise ControllerError("mass_kg", f"must be finite and > 0 kg, got {mass_kg}")
        self.mass_kg = float(mass_kg)
        self.parallel_lag = bool(parallel_lag)
        n = 7 if self.parallel_lag else 6
        self.names = SHAPE_HIGS_NAMES[:n]
        self._set_box(SHAPE_HIGS_LOWER[:n], SHAPE_HIGS_UPPER[:n], lower, upper)
        # the raw family only checks what the sections need (below Nyquist, below W)
        self.raw = HigsFamily(
            fs, lower=np.full(n, 1e-12), upper=np.full(n, 1e12), lift_zero_hz=lift_zero_hz,
            k_h=k_h, parallel_lag=parallel_lag, leak_hz=leak_hz,
        )  # fmt: skip
        self.k_h, self.lift_zero_hz, self.leak_hz = k_h, self.raw.lift_zero_hz, leak_hz
        self.lifting = True

    def raw_theta(self, theta: np.ndarray) -> np.ndarray:
        """:class:`HigsFamily` ``theta = [k (N/m), f_lead, ... (Hz)]`` ``(n, d)`` of ``theta``."""
        t = self.validate_theta(theta)
        fc = t[:, 0]
        f = t[:, 1:] * fc[:, None]
        s = 2j * np.pi * fc
        shape = np.abs((1.0 + s / (2 * np.pi * f[:, 0])) / (1.0 + s / (2 * np.pi * f[:, 1])))
        k = self.mass_kg * np.abs(s) ** 2 / shape
        return np.column_stack([k, f])

    def higs_sections(self, theta: np.ndarray) -> HigsSections:
        return self.raw.higs_sections(self.raw_theta(theta))

    def sections(self, theta: np.ndarray) -> np.ndarray:
        return self.raw.sections(theta)

    def linear_parts(self, theta: np.ndarray, f_hz: np.ndarray) -> HigsParts:
        return self.raw.linear_parts(self.raw_theta(theta), f_hz)

    def describing_response(self, theta: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
        return self.raw.describing_response(self.raw_theta(theta), f_hz)

    def frequency_response(self, theta: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
        return self.describing_response(theta, f_hz)

    def to_description(self, theta: np.ndarray, fs: float | None = None) -> ControllerMsg:
        t = np.asarray(theta, dtype=float)
        if t.ndim != 1:
            raise ControllerError("theta", f"expected one parameter vector (d,), got {t.shape}")
        return self.raw.to_description(self.raw_theta(t)[0], fs)
