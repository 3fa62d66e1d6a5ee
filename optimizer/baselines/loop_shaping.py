"""Textbook manual loop shaping (LS) baseline for the PID + low-pass family, on the FRF only.

The rule an engineer applies by hand (seed 000 compares with "standard loop-shaping
techniques"):

1. choose a crossover ``f_c`` (Hz) on the measured FRF;
2. place the PID around it: derivative (lead) zero at ``f_c / 3``, integrator zero at
   ``f_c / 10``, low-pass at ``5 f_c`` (the shape of :func:`optimizer.families.pid.textbook_theta`;
   the lead then gives ~ +45..55 deg at ``f_c`` on a mass line);
3. scale the gain so that ``|P(f_c) C(f_c)| = 1`` with the *measured* ``P(f_c)``;
4. accept ``f_c`` when the loop passes the feasibility check (Nyquist, modulus margin ``spec``)
   and its phase margin (at every measured 0 dB crossing) is ``>= min_phase_margin_deg``.

``f_c`` is the highest accepted frequency of the FRF grid in ``[f_min_hz, f_max_hz]``: the engineer
pushes the bandwidth up until the margins run out.

:class:`LoopShapePidFamily` is the same PID + low-pass in the coordinates this rule thinks in
(crossover, zero and corner ratios): a better-conditioned search space for the settling-time
tuner, whose descriptions are exactly those of :class:`~optimizer.families.pid.PidFamily`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from optimizer.families.base import ControllerError, ControllerFamily, tustin_sos
from optimizer.families.pid import pid_continuous
from optimizer.feasibility.checkers import check_family
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.feasibility.uncertainty import PlantSet
from optimizer.frf_data import Frd, sos_frequency_response

__all__ = [
    "LsResult",
    "LoopShapePidFamily",
    "loop_shaping_tune",
    "phase_margin_deg",
    "pid_shape",
]

SHAPE_NAMES = ("fc", "ri", "rd", "rf")
SHAPE_LOWER = np.array([50.0, 0.01, 0.1, 1.0])
SHAPE_UPPER = np.array([300.0, 1.0, 2.0, 16.0])


@dataclass(frozen=True)
class LsResult:
    """theta ``[kp, ki, kd, f]``; crossover_hz and phase_margin_deg of the accepted loop."""

    theta: np.ndarray
    crossover_hz: float
    phase_margin_deg: float


def pid_shape(crossover_hz: np.ndarray) -> np.ndarray:
    """Unit-gain textbook PID ``(n, 4)`` per crossover (Hz): kp = 1, ki = w_c/10, kd = 3/w_c,
    low-pass ``5 f_c``; multiply the first three columns by a gain (N/m) to scale it."""
    fc = np.asarray(crossover_hz, float)
    wc = 2.0 * np.pi * fc
    return np.stack([np.ones_like(fc), wc / 10.0, 3.0 / wc, 5.0 * fc], axis=-1)


def phase_margin_deg(loop: np.ndarray) -> np.ndarray:
    """Smallest phase margin (deg) over the downward 0 dB crossings of ``loop (n, n_freq)``
    (linear interpolation between grid points); ``nan`` when ``|L|`` never crosses 1."""
    L = np.atleast_2d(loop)
    mag = np.abs(L)
    above = mag >= 1.0
    cross = above[:, :-1] & ~above[:, 1:]
    out = np.full(L.shape[0], np.nan)
    for i in range(L.shape[0]):
        for k in np.flatnonzero(cross[i]):
            a, b = np.log(mag[i, k]), np.log(mag[i, k + 1])
            w = a / (a - b)
            z = L[i, k] * (1.0 - w) + L[i, k + 1] * w
            pm = 180.0 + np.degrees(np.angle(z))
            pm = (pm + 180.0) % 360.0 - 180.0
            out[i] = pm if np.isnan(out[i]) else min(out[i], pm)
    return out


def loop_shaping_tune(
    family: Any,
    plant: Frd,
    spec: FeasibilitySpec | None = None,
    min_phase_margin_deg: float = 35.0,
    f_min_hz: float = 20.0,
    f_max_hz: float = 1000.0,
    plants: PlantSet | None = None,
) -> LsResult:
    """The LS controller on the measured ``plant`` (m/N); see the module docstring.
    ``plants``: the plant set the certificate covers (default: from ``plant`` alone).

    ``family`` is the PID + low-pass family (parameters ``[kp, ki, kd, f]``); candidates outside
    its box are clipped into it. Raises ``ValueError`` if no crossover is accepted.
    """
    spec = spec or FeasibilitySpec()
    f = plant.frequencies_hz
    sel = (f >= f_min_hz) & (f <= f_max_hz)
    if not np.any(sel):
        raise ValueError(f"f_min_hz/f_max_hz: [{f_min_hz}, {f_max_hz}] Hz misses the FRF grid")
    fc = f[sel]
    shape = pid_shape(fc)
    shape[:, 3] = np.clip(shape[:, 3], family.lower[3], family.upper[3])
    # unit gain is outside the box on purpose; the sections are linear in (kp, ki, kd)
    c_unit = sos_frequency_response(family.sections(shape), f, family.fs)
    idx = np.flatnonzero(sel)
    gain = 1.0 / np.abs(plant.response[idx] * c_unit[np.arange(idx.size), idx])
    theta = shape.copy()
    theta[:, :3] *= gain[:, None]
    theta = _in_box(family, theta)
    c = family.frequency_response(theta, f)
    loop = plant.response[None, :] * c
    rep = check_family(plant, family, theta, spec, plants)  # the tuner's certificate
    pm = phase_margin_deg(loop)
    ok = rep.feasible & (pm >= min_phase_margin_deg)
    if not np.any(ok):
        raise ValueError("min_phase_margin_deg: no crossover on the FRF meets the margins")
    i = int(np.flatnonzero(ok)[-1])
    return LsResult(theta=theta[i], crossover_hz=float(fc[i]), phase_margin_deg=float(pm[i]))


def _in_box(family: Any, theta: np.ndarray) -> np.ndarray:
    return np.clip(theta, family.lower, family.upper)


class LoopShapePidFamily(ControllerFamily):
    """Seed 000's PID + low-pass parameterised as a loop shape on the rigid-body mass line.

    ``theta = [fc, ri, rd, rf]``: mass-line crossover ``fc`` (Hz), integrator zero
    ``w_i = ri w_c``, derivative zero ``w_d = rd w_c``, low-pass corner ``f = rf fc`` (ratios
    dimensionless), with the gain set so that ``|C(j w_c)| = m w_c^2`` (``m`` = ``mass_kg``, the
    mass the FRF shows). In ``[kp, ki, kd, f]`` (:meth:`pid_theta`):
    ``C = kp (1 + w_i/s + s/w_d) w_f/(s + w_f)``, so ``ki = kp w_i``, ``kd = kp / w_d``.

    Why: the stable, robust PIDs form a thin curved sheet in ``(kp, ki, kd)`` (all three grow
    together with the bandwidth), so most of an axis-aligned box around it is infeasible; here the
    bandwidth is one axis and the shape ratios are nearly independent of it, so the feasible set
    is close to a box. The drive receives exactly the sections of the equivalent ``PidFamily``.
    """

    names = SHAPE_NAMES
    integrators = 1

    def __init__(
        self,
        fs: float,
        mass_kg: float,
        lower: np.ndarray | None = None,
        upper: np.ndarray | None = None,
    ) -> None:
        super().__init__(fs)
        if not (np.isfinite(mass_kg) and mass_kg > 0):
            raise ControllerError("mass_kg", f"must be finite and > 0 kg, got {mass_kg}")
        self.mass_kg = float(mass_kg)
        self._set_box(SHAPE_LOWER, SHAPE_UPPER, lower, upper)
        if self.upper[0] * self.upper[3] >= self.fs / 2.0:
            raise ControllerError("upper", f"fc * rf must stay below fs/2 = {fs / 2} Hz")

    def pid_theta(self, theta: np.ndarray) -> np.ndarray:
        """``[kp (N/m), ki (N/(m s)), kd (N s/m), f (Hz)]`` ``(n, 4)`` of ``theta (n, 4)``."""
        t = np.atleast_2d(np.asarray(theta, float))
        wc = 2.0 * np.pi * t[:, 0]
        wi, wd, wf = t[:, 1] * wc, t[:, 2] * wc, t[:, 3] * wc
        s = 1j * wc
        shape = np.abs((1.0 + wi / s + s / wd) * wf / (s + wf))
        kp = self.mass_kg * wc**2 / shape
        return np.stack([kp, kp * wi, kp / wd, wf / (2.0 * np.pi)], axis=-1)

    def _check_specific(self, theta: np.ndarray) -> None:
        if np.any(theta[:, 0] * theta[:, 3] >= self.fs / 2.0):
            raise ControllerError("theta.rf", f"corner fc * rf must be < fs/2 = {self.fs / 2} Hz")

    def sections(self, theta: np.ndarray) -> np.ndarray:
        num, den = pid_continuous(self.pid_theta(theta))
        return tustin_sos(num, den, self.fs)[:, None, :]
