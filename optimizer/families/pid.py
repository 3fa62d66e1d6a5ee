"""PID with a first-order low-pass, exactly seed 000 §4:

``C(s) = 2 pi f (kd s^2 + kp s + ki) / (s (s + 2 pi f))``, ``theta = [kp, ki, kd, f]``
with kp in N/m, ki in N/(m s), kd in N s/m, f (low-pass corner) in Hz.

Discretised by plain Tustin (no prewarping): the only corner Tustin moves noticeably is the
low-pass ``f`` (a 2 kHz corner lands at 1.87 kHz at 10 kHz), the optimiser tunes ``f`` directly
on the discrete response anyway, and prewarping at one frequency would distort the PID zeros
instead. The integrator maps to a pole at ``z = 1``.

Default box for a ~1.5 kg stage at 10 kHz aiming at 100–300 Hz bandwidth, from the mass line
``|C(j w_c)| = m w_c^2`` and textbook PID placement (:func:`textbook_theta`: derivative zero at
``f_c/3``, integrator at ``f_c/10``, low-pass at ``5 f_c``) which gives
``kd ~ 0.95 m w_c``, ``kp ~ 0.32 m w_c^2``, ``ki ~ 0.03 m w_c^3``. For m = 1.5 kg and
``f_c`` = 50..400 Hz: kd 450..3600, kp 4.7e4..3e6, ki 2.9e5..1.9e8. The box is that range
widened by ~2x at each end so that the feasible set (stable and ``|S| < 2``) sits inside it:
kp 2e4..5e6 N/m, ki 1e5..5e8 N/(m s), kd 100..8000 N s/m, f 300..3000 Hz, all log-scaled.
(A pure ``fc = sqrt(kp/m)/2pi`` rule of thumb underestimates the crossover of a PD on a mass:
the derivative dominates the gain at ``f_c``.)
"""

from __future__ import annotations

import numpy as np

from optimizer.families.base import ControllerError, ControllerFamily, tustin_sos

PID_NAMES = ("kp", "ki", "kd", "f")
PID_LOWER = np.array([2e4, 1e5, 100.0, 300.0])
PID_UPPER = np.array([5e6, 5e8, 8000.0, 3000.0])
#: the wide box ``[kp, ki, kd, f]`` of the identification PID and the textbook loop-shaping rule,
#: which place a crossover anywhere from ~10 Hz to ~1 kHz
WIDE_LOWER = np.array([1e3, 1e3, 10.0, 100.0])
WIDE_UPPER = np.array([1e7, 1e9, 2e4, 4500.0])


def pid_continuous(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous numerator/denominator ``(n, 3)`` of seed 000's PID + low-pass (s in rad/s)."""
    t = np.atleast_2d(np.asarray(theta, float))
    kp, ki, kd, f = t[:, 0], t[:, 1], t[:, 2], t[:, 3]
    wf = 2.0 * np.pi * f
    num = np.stack([wf * kd, wf * kp, wf * ki], axis=-1)
    den = np.stack([np.ones_like(wf), wf, np.zeros_like(wf)], axis=-1)
    return num, den


def textbook_theta(mass_kg: float, crossover_hz: float) -> np.ndarray:
    """Loop-shaping PID for a rigid mass: crossover ``f_c`` on the mass line ``m w^2``.

    Derivative zero at ``f_c/3``, integrator zero at ``f_c/10``, low-pass at ``5 f_c``; the
    proportional gain is set so that ``|C(j w_c)| = m w_c^2`` including the low-pass.
    """
    if not (mass_kg > 0 and crossover_hz > 0):
        raise ControllerError("mass_kg/crossover_hz", "must both be > 0")
    wc = 2.0 * np.pi * crossover_hz
    wd, wi, wf = wc / 3.0, wc / 10.0, 5.0 * wc
    # C = kp (1 + wi/s + s/wd) wf/(s+wf) ; solve |C(j wc)| = m wc^2 for kp
    shape = abs((1.0 + wi / (1j * wc) + 1j * wc / wd) * wf / (1j * wc + wf))
    kp = mass_kg * wc**2 / shape
    return np.array([kp, kp * wi, kp / wd, wf / (2.0 * np.pi)])


class PidFamily(ControllerFamily):
    """Seed 000 PID + low-pass; parameters ``kp`` N/m, ``ki`` N/(m s), ``kd`` N s/m, ``f`` Hz."""

    names = PID_NAMES
    integrators = 1

    def __init__(
        self,
        fs: float = 10_000.0,
        lower: np.ndarray | None = None,
        upper: np.ndarray | None = None,
    ) -> None:
        super().__init__(fs)
        self._set_box(PID_LOWER, PID_UPPER, lower, upper)
        if self.upper[3] >= self.fs / 2.0:
            raise ControllerError("upper.f", f"low-pass corner must stay below fs/2={fs / 2} Hz")

    @classmethod
    def wide(cls, fs: float) -> PidFamily:
        """The family on the wide box :data:`WIDE_LOWER`..:data:`WIDE_UPPER` at ``fs`` (Hz)."""
        return cls(fs, lower=WIDE_LOWER, upper=WIDE_UPPER)

    def pid_theta(self, theta: np.ndarray) -> np.ndarray:
        """``[kp, ki, kd, f]`` ``(n, 4)``: theta itself (see :func:`pid_of`)."""
        return np.atleast_2d(np.asarray(theta, float))

    def _check_specific(self, theta: np.ndarray) -> None:
        if np.any(theta[:, 3] >= self.fs / 2.0):
            raise ControllerError("theta.f", f"low-pass corner must be < fs/2 = {self.fs / 2} Hz")

    def sections(self, theta: np.ndarray) -> np.ndarray:
        num, den = pid_continuous(theta)
        return tustin_sos(num, den, self.fs)[:, None, :]


def pid_of(family: ControllerFamily, theta: np.ndarray) -> list[float] | None:
    """``[kp, ki, kd, f]`` of a point of a PID + low-pass family in any coordinates (the families
    with ``pid_theta``), None for other controllers (tables and loop plots skip them)."""
    if not hasattr(family, "pid_theta"):
        return None
    return [float(x) for x in family.pid_theta(theta)[0]]
