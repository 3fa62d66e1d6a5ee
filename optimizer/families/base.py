"""The controller-family extension point: parameters ``theta`` -> what the drive executes.

A family fixes a controller structure and its parameter box. Lifecycle, as the tuner uses it:

1. at construction the family is bound to the axis sample rate ``fs`` (Hz) — the discrete filters
   it produces are only valid at that rate;
2. ``names`` / ``lower`` / ``upper`` / ``log_scale`` define the search box the optimiser explores
   (DIRECT works on the unit cube mapped through ``to_unit`` / ``from_unit``);
3. for every batch of candidate points the feasibility check calls ``frequency_response`` (all
   candidates and frequencies at once) and multiplies it with the measured plant FRF;
4. only a feasible point is turned into a :class:`hal.messages.ControllerMsg` by ``to_description``
   and sent to the machine.

``frequency_response`` is the response of exactly the discrete sections ``to_description``
returns (Tustin-discretised continuous design, evaluated at ``z = exp(j 2 pi f / fs)``), so the
feasibility check sees what the drive executes, not the continuous design.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from hal.messages import ControllerMsg
from optimizer import unit_box
from optimizer.frf_data import sos_frequency_response


def tustin_sos(num: np.ndarray, den: np.ndarray, fs: float) -> np.ndarray:
    """Tustin (bilinear, no prewarping) map of continuous second-order sections.

    num, den: ``(..., 3)`` coefficients of ``c0 s^2 + c1 s + c2`` (s in rad/s); fs in Hz.
    Returns normalised discrete sections ``(..., 6)`` ``[b0 b1 b2 1 a1 a2]``. A pole at
    ``s = 0`` maps to ``z = 1``.
    """
    k = 2.0 * fs
    k2 = k * k

    def poly(c: np.ndarray) -> np.ndarray:
        c0, c1, c2 = c[..., 0], c[..., 1], c[..., 2]
        return np.stack(
            [c0 * k2 + c1 * k + c2, 2.0 * (c2 - c0 * k2), c0 * k2 - c1 * k + c2], axis=-1
        )

    b = poly(np.asarray(num, float))
    a = poly(np.asarray(den, float))
    a0 = a[..., :1]
    return np.concatenate([b / a0, a / a0], axis=-1)


class ControllerError(ValueError):
    """An invalid parameter vector or family setting; ``field`` names the offending part."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


#: SI units of the parameter names the families use (ratios are dimensionless, ``"1"``)
_UNITS = {"k": "N/m", "kp": "N/m", "ki": "N/(m s)", "kd": "N s/m"}


def parameter_unit(name: str) -> str:
    """The unit of a family parameter by the families' naming convention: gains ``k``, ``kp``
    (N/m), ``ki`` (N/(m s)), ``kd`` (N s/m); frequencies ``f*`` (Hz); ratios ``r*``, damping
    ratios ``zeta*`` and reset coefficients ``gamma*`` (``"1"``); ``""`` when unknown."""
    if name in _UNITS:
        return _UNITS[name]
    if name.startswith("f"):
        return "Hz"
    if name.startswith(("r", "zeta", "gamma")):
        return "1"
    return ""


class ControllerFamily(ABC):
    """Abstract family. Subclasses set ``names``, ``lower``, ``upper``, ``log_scale``,
    ``integrators`` and implement :meth:`sections`.

    Units of each parameter are given by the subclass docstring (SI; frequencies in Hz).
    """

    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    log_scale: np.ndarray
    integrators: int

    def __init__(self, fs: float) -> None:
        if not (np.isfinite(fs) and fs > 0):
            raise ControllerError("fs", f"must be finite and > 0 Hz, got {fs}")
        self.fs = float(fs)

    @property
    def dim(self) -> int:
        return len(self.names)

    @property
    def units(self) -> tuple[str, ...]:
        """The SI unit of each parameter (:func:`parameter_unit`)."""
        return tuple(parameter_unit(n) for n in self.names)

    # ------------------------------------------------------------------ to implement
    @abstractmethod
    def sections(self, theta: np.ndarray) -> np.ndarray:
        """Discrete sos of validated ``theta (n, d)``: ``(n, n_sections, 6)`` at ``self.fs``."""

    def _set_box(
        self,
        default_lower: np.ndarray,
        default_upper: np.ndarray,
        lower: np.ndarray | None,
        upper: np.ndarray | None,
    ) -> None:
        """``lower``/``upper`` (defaults when None), all log-scaled; checked: one finite positive
        bound per parameter, each lower bound below its upper bound (errors name the field)."""
        self.lower = np.array(default_lower if lower is None else lower, dtype=float)
        self.upper = np.array(default_upper if upper is None else upper, dtype=float)
        names = tuple(self.names)
        for name, arr in (("lower", self.lower), ("upper", self.upper)):
            if arr.shape != (len(names),) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise ControllerError(name, f"expected {len(names)} finite positive bounds {names}")
        bad = np.flatnonzero(self.lower >= self.upper)
        if bad.size:
            raise ControllerError(f"lower.{names[bad[0]]}", "must be below its upper bound")
        self.log_scale = np.ones(len(names), dtype=bool)

    def _check_specific(self, theta: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Family-specific checks beyond the box; raise ``ControllerError``."""

    # ------------------------------------------------------------------ provided
    def validate_theta(self, theta: np.ndarray) -> np.ndarray:
        """Return ``theta`` as float ``(n, d)``; raise ``ControllerError`` naming the parameter."""
        t = np.asarray(theta, dtype=float)
        if t.ndim == 1:
            t = t[None, :]
        if t.ndim != 2 or t.shape[1] != self.dim:
            raise ControllerError(
                "theta", f"expected shape (n, {self.dim}) for {self.names}, got {np.shape(theta)}"
            )
        for j, name in enumerate(self.names):
            col = t[:, j]
            if not np.all(np.isfinite(col)):
                raise ControllerError(f"theta.{name}", "contains NaN or inf")
            tol = 1e-9 * max(abs(self.lower[j]), abs(self.upper[j]))
            lo_bad = col < self.lower[j] - tol
            hi_bad = col > self.upper[j] + tol
            if np.any(lo_bad | hi_bad):
                v = col[lo_bad | hi_bad][0]
                raise ControllerError(
                    f"theta.{name}",
                    f"{v:g} outside [{self.lower[j]:g}, {self.upper[j]:g}]",
                )
        self._check_specific(t)
        return t

    def frequency_response(self, theta: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
        """Discrete response ``C(e^{j 2 pi f / fs})`` (N/m), ``theta (n, d)`` -> ``(n, n_freq)``.

        f_hz in Hz, must be > 0 for families with an integrator (pole at ``z = 1``).
        """
        t = self.validate_theta(theta)
        return sos_frequency_response(self.sections(t), np.asarray(f_hz, float), self.fs)

    def one_theta(self, theta: np.ndarray, fs: float | None = None) -> np.ndarray:
        """``theta`` as one float parameter vector ``(d,)`` for a description at ``fs`` (Hz,
        None = the family's); ``ControllerError`` for another rate or another shape (the
        discrete filters are only valid at the family's rate)."""
        if fs is not None and abs(fs - self.fs) > 1e-9 * self.fs:
            raise ControllerError("fs", f"family is bound to {self.fs} Hz, asked for {fs} Hz")
        t = np.asarray(theta, dtype=float)
        if t.ndim != 1:
            raise ControllerError("theta", f"expected one parameter vector (d,), got {t.shape}")
        return t

    def to_description(self, theta: np.ndarray, fs: float | None = None) -> ControllerMsg:
        """The linear description of one ``theta (d,)``: all sections in ``c_pre``.

        fs: must equal the family's rate (Hz) when given; the filters are only valid there.
        """
        t = self.one_theta(theta, fs)
        sos = self.sections(self.validate_theta(t))[0]
        return ControllerMsg(fs_hz=self.fs, c_pre=sos)

    def to_unit(self, theta: np.ndarray) -> np.ndarray:
        """Map parameters to ``[0, 1]^d`` (log-scaled where ``log_scale``)."""
        return unit_box.to_unit(theta, self.lower, self.upper, self.log_scale)

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_unit`: unit-cube points as parameters in the box."""
        return unit_box.from_unit(np.asarray(u, float), self.lower, self.upper, self.log_scale)
