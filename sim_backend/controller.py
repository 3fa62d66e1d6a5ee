"""The portable controller description a drive executes (DESIGN.md §3.2).

::

    e ──▶ C_pre ──▶ N ──▶ C_post ──┬──▶ (+) ──▶ u_fb
     └──────────▶ C_par ───────────┘
    u = u_fb + C_ff(z) · (a1·r + a2·v + a3·a + a4·j + a5·s)

All filters are discrete-time second-order sections (scipy.signal ``sos`` layout,
``[b0, b1, b2, 1, a1, a2]`` per row) at the axis sample rate ``fs`` (Hz). The error ``e`` is
in m, the output ``u`` in N. ``N`` is identity, a HIGS, or a reset element.

This module is plain data plus validation; :mod:`sim_backend.runtime` executes it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit


class ControllerError(ValueError):
    """An invalid controller description; ``field`` names the offending part."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


def identity_sos() -> np.ndarray:
    """One pass-through section (gain 1)."""
    return np.array([[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]])


def zero_sos() -> np.ndarray:
    """One section with gain 0 (an absent branch)."""
    return np.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class Higs:
    """Hybrid integrator-gain system, projection form (DESIGN.md §5.5).

    ``u_k = clip(u_{k-1} + omega_h Ts e_k, between 0 and k_h e_k)``.

    omega_h: integrator gain in rad/s. k_h: sector gain (dimensionless on its own signal).
    """

    omega_h: float
    k_h: float


@dataclass(frozen=True)
class Reset:
    """Reset element: discrete base linear system plus reset matrix.

    ``x_{k+1} = A x_k + B v_k``, ``w_k = C x_k + D v_k``; when the trigger signal crosses zero
    (``t_k t_{k-1} <= 0``) the state jumps ``x_k <- A_rho x_k`` before the output is formed.
    The trigger is the element input ``v`` or, with ``trigger_sos``, ``e`` through that filter.
    Matrices are the discrete-time ones at ``fs`` (build them with
    :func:`reset_from_continuous`).
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    a_rho: np.ndarray
    trigger_sos: np.ndarray | None = None


@dataclass(frozen=True)
class ControllerDescription:
    """One controller as a drive receives it. ``fs`` in Hz; gains in N/m for ``e -> u``.

    ``ff_gains`` are ``a1..a5`` multiplying reference position (m), velocity (m/s),
    acceleration (m/s^2), jerk (m/s^3) and snap (m/s^4); the sum goes through ``c_ff``.
    """

    fs: float
    c_pre: np.ndarray = field(default_factory=identity_sos)
    nonlinear: Higs | Reset | None = None
    c_post: np.ndarray = field(default_factory=identity_sos)
    c_par: np.ndarray = field(default_factory=zero_sos)
    c_ff: np.ndarray = field(default_factory=identity_sos)
    ff_gains: np.ndarray = field(default_factory=lambda: np.zeros(5))

    @property
    def is_linear(self) -> bool:
        return self.nonlinear is None


def reset_from_continuous(
    a: np.ndarray,
    b: np.ndarray,
    c: np.ndarray,
    d: np.ndarray,
    a_rho: np.ndarray,
    fs: float,
    trigger_sos: np.ndarray | None = None,
) -> Reset:
    """Discretise a continuous base linear system (rad/s) by Tustin at ``fs`` Hz."""
    from scipy.signal import cont2discrete

    a = np.atleast_2d(np.asarray(a, float))
    n = a.shape[0]
    b = np.asarray(b, float).reshape(n, 1)
    c = np.asarray(c, float).reshape(1, n)
    d = np.asarray(d, float).reshape(1, 1)
    ad, bd, cd, dd, _ = cont2discrete((a, b, c, d), 1.0 / fs, method="bilinear")
    return Reset(ad, bd, cd, dd, np.atleast_2d(np.asarray(a_rho, float)), trigger_sos)


def gfore(omega_r: float, gamma: float, fs: float) -> Reset:
    """GFORE ``A_R = -w_r, B_R = w_r, C_R = 1, D_R = 0, A_rho = gamma`` (w_r in rad/s)."""
    return reset_from_continuous([[-omega_r]], [[omega_r]], [[1.0]], [[0.0]], [[gamma]], fs)


def clegg(omega_i: float, fs: float) -> Reset:
    """Clegg integrator ``omega_i / s`` (rad/s) reset to zero at every zero crossing."""
    return reset_from_continuous([[0.0]], [[omega_i]], [[1.0]], [[0.0]], [[0.0]], fs)


_SOS_OK, _SOS_NON_FINITE, _SOS_A0, _SOS_RADIUS = range(4)


@njit(cache=True)
def _pole_radius(a1: float, a2: float) -> float:
    disc = a1 * a1 - 4.0 * a2
    if disc < 0.0:
        return math.sqrt(a2)  # complex pair: |p|^2 = a2
    root = math.sqrt(disc)
    return max(abs(-a1 + root), abs(-a1 - root)) / 2.0


@njit(cache=True)
def _sos_problem(sos: np.ndarray, max_radius: float) -> tuple[int, int, float]:
    """First problem of an (n, 6) sos array: (code, section, pole radius); compiled, as every
    experiment validates its filters and numpy calls on a few rows cost ~10x more."""
    for i in range(sos.shape[0]):
        for j in range(6):
            if not np.isfinite(sos[i, j]):
                return _SOS_NON_FINITE, i, 0.0
        if sos[i, 3] != 1.0:
            return _SOS_A0, i, 0.0
        radius = _pole_radius(sos[i, 4], sos[i, 5])
        if radius >= max_radius:
            return _SOS_RADIUS, i, radius
    return _SOS_OK, 0, 0.0


def section_pole_radius(sos: np.ndarray) -> np.ndarray:
    """Largest pole magnitude of each section ``z^2 + a1 z + a2``."""
    arr = np.asarray(sos, float)
    return np.array([_pole_radius(a1, a2) for a1, a2 in arr[:, 4:6].tolist()])


def _check_sos(name: str, sos: np.ndarray, *, stable: bool, max_radius: float = 1.0) -> np.ndarray:
    """Shape, finiteness, ``a0 = 1`` and (``stable``) every pole inside the unit circle, or
    (not ``stable``) no pole beyond ``max_radius``."""
    arr = np.ascontiguousarray(sos, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 6 or arr.shape[0] < 1:
        raise ControllerError(name, f"expected an (n, 6) sos array, got shape {arr.shape}")
    code, i, radius = _sos_problem(arr, 1.0 if stable else max_radius)
    if code == _SOS_NON_FINITE:
        raise ControllerError(name, "contains NaN or inf")
    if code == _SOS_A0:
        raise ControllerError(name, "a0 of every section must be 1 (normalised sos)")
    if code == _SOS_RADIUS:
        what = "unstable section" if stable else "pole outside the unit circle"
        raise ControllerError(f"{name}[{i}]", f"{what}, pole magnitude {radius:.6g}")
    return arr


def _check_matrix(name: str, m: np.ndarray, shape: tuple[int, int]) -> None:
    arr = np.asarray(m, dtype=float)
    if arr.shape != shape:
        raise ControllerError(name, f"expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ControllerError(name, "contains NaN or inf")


def validate(desc: ControllerDescription, fs: float) -> None:
    """Refuse a description this runtime cannot execute at sample rate ``fs`` (Hz).

    Integrators (poles on the unit circle) are allowed in ``c_pre``/``c_post``/``c_par``;
    ``c_ff`` and the reset trigger filter act open loop and must be strictly stable.
    Raises :class:`ControllerError` naming the field.
    """
    if not math.isfinite(desc.fs) or abs(desc.fs - fs) > 1e-9 * fs:
        raise ControllerError("fs", f"description is for {desc.fs} Hz, the axis runs at {fs} Hz")
    for name in ("c_pre", "c_post", "c_par"):
        _check_sos(name, getattr(desc, name), stable=False, max_radius=1.0 + 1e-9)
    _check_sos("c_ff", desc.c_ff, stable=True)
    gains = np.asarray(desc.ff_gains, float)
    if gains.shape != (5,) or not all(math.isfinite(g) for g in gains.tolist()):
        raise ControllerError("ff_gains", "expected 5 finite gains a1..a5")
    nl = desc.nonlinear
    if nl is None:
        return
    if isinstance(nl, Higs):
        if not (np.isfinite(nl.omega_h) and nl.omega_h > 0):
            raise ControllerError("nonlinear.omega_h", "must be finite and > 0 rad/s")
        if not (np.isfinite(nl.k_h) and nl.k_h > 0):
            raise ControllerError("nonlinear.k_h", "must be finite and > 0")
        return
    if isinstance(nl, Reset):
        a = np.atleast_2d(np.asarray(nl.a, float))
        n = a.shape[0]
        _check_matrix("nonlinear.a", nl.a, (n, n))
        _check_matrix("nonlinear.b", nl.b, (n, 1))
        _check_matrix("nonlinear.c", nl.c, (1, n))
        _check_matrix("nonlinear.d", nl.d, (1, 1))
        _check_matrix("nonlinear.a_rho", nl.a_rho, (n, n))
        if np.max(np.abs(np.linalg.eigvals(a))) > 1.0 + 1e-9:
            raise ControllerError("nonlinear.a", "base linear system is unstable")
        if nl.trigger_sos is not None:
            _check_sos("nonlinear.trigger_sos", nl.trigger_sos, stable=True)
        return
    raise ControllerError("nonlinear", f"unknown element {type(nl).__name__}")
