"""Packs a :class:`ControllerDescription` into the arrays the compiled loop executes.

A real drive receives the same description; this is the simulator's executor of it. Use
:func:`run_controller` to drive the feedback part with a given error sequence (no plant), and
:func:`feedforward` for the open-loop feedforward path.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from sim_backend import kernels
from sim_backend.controller import ControllerDescription, Higs, Reset, identity_sos, validate
from sim_backend.modal import KernelPlant


class PackedController(NamedTuple):
    """Contiguous float64 arrays for :func:`sim_backend.kernels.closed_loop` (a NamedTuple:
    built once per experiment, 3x cheaper than a frozen dataclass)."""

    pre: np.ndarray
    post: np.ndarray
    par: np.ndarray
    use_par: bool
    nl_kind: int
    higs_p: np.ndarray
    ar: np.ndarray
    br: np.ndarray
    cr: np.ndarray
    dr: float
    arho: np.ndarray
    trig: np.ndarray
    use_trig: bool
    c_ff: np.ndarray

    def args(self) -> tuple:
        """The controller arguments of :func:`sim_backend.kernels.closed_loop` (``c_ff``
        travels separately, with the feedforward input)."""
        return (
            self.pre, self.post, self.par, self.use_par, self.nl_kind, self.higs_p,
            self.ar, self.br, self.cr, self.dr, self.arho, self.trig, self.use_trig,
        )  # fmt: skip


def _f64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float64))


_IDENTITY = [1.0, 0.0, 0.0, 1.0, 0.0, 0.0]


_NO_SECTIONS = np.zeros((0, 6))


def _without_identity(sos: np.ndarray) -> np.ndarray:
    """Drop exact pass-through sections (the loop then skips them; may leave none). Plain
    Python on a few rows: ~5x faster than the numpy expression, once per experiment."""
    arr = _f64(sos)
    rows = arr.tolist()
    if _IDENTITY not in rows:
        return arr
    rows = [row for row in rows if row != _IDENTITY]
    return np.array(rows, dtype=np.float64) if rows else _NO_SECTIONS


# read-only defaults for the parts a description does not use (the loop never writes them)
_NO_HIGS = np.zeros(2)
_NO_RESET_MATRIX = np.zeros((1, 1))
_NO_RESET_VECTOR = np.zeros(1)
_NO_TRIGGER = identity_sos()


def pack(desc: ControllerDescription, fs: float) -> PackedController:
    """Validate ``desc`` for an axis at ``fs`` Hz and pack it (raises ControllerError)."""
    validate(desc, fs)
    nl = desc.nonlinear
    higs_p = _NO_HIGS
    ar = arho = _NO_RESET_MATRIX
    br = cr = _NO_RESET_VECTOR
    dr = 0.0
    trig, use_trig = _NO_TRIGGER, False
    kind = kernels.NL_NONE
    if isinstance(nl, Higs):
        kind = kernels.NL_HIGS
        higs_p = np.array([nl.omega_h / fs, nl.k_h])
    elif isinstance(nl, Reset):
        kind = kernels.NL_RESET
        ar, arho = _f64(nl.a), _f64(nl.a_rho)
        br, cr = _f64(nl.b).ravel(), _f64(nl.c).ravel()
        dr = float(np.asarray(nl.d).ravel()[0])
        if nl.trigger_sos is not None:
            trig, use_trig = _f64(nl.trigger_sos), True
    par = _f64(desc.c_par)
    use_par = all(any(row[:3]) for row in par.tolist())  # a zero section silences it
    return PackedController(
        _without_identity(desc.c_pre), _without_identity(desc.c_post), par, use_par, kind,
        higs_p, ar, br, cr, dr, arho, trig, use_trig, _without_identity(desc.c_ff),
    )  # fmt: skip


def run_controller(desc: ControllerDescription, e: np.ndarray, fs: float) -> np.ndarray:
    """Feedback output ``u_fb`` (N) for the error sequence ``e`` (m) sampled at ``fs`` Hz."""
    packed = pack(desc, fs)
    e = _f64(e)
    n = e.size
    if n == 0:
        return np.zeros(0)
    zero_plant = KernelPlant.zero()
    nlp = np.zeros(kernels.N_PLANT_PARAMS)
    nlp[kernels.P_STRIBECK] = nlp[kernels.P_PITCH] = 1.0  # harmless divisors
    nlp[kernels.P_FORCE_LIMIT] = np.inf  # no saturation
    zeros = np.zeros(n)
    u = np.empty(n)
    scratch = [np.empty(n) for _ in range(4)]
    status, ran = kernels.closed_loop(
        zero_plant.vector, np.zeros(11), nlp, e, zeros, _NO_SECTIONS, np.zeros(0), zeros,
        *packed.args(), 0, np.inf, np.inf, *scratch, u,
    )  # fmt: skip
    return u[:ran]


def feedforward_input(desc: ControllerDescription, derivatives: Sequence[np.ndarray]) -> np.ndarray:
    """``a1 r + a2 v + a3 a + a4 j + a5 s`` (before ``c_ff``) for the five signals r..s (SI,
    a (5, n) array or five arrays); terms with a zero gain cost nothing."""
    out = np.zeros(len(derivatives[0]))
    for g, x in zip(np.asarray(desc.ff_gains, dtype=float).tolist(), derivatives, strict=True):
        if g:
            out += g * x
    return out


def feedforward(
    desc: ControllerDescription, derivatives: np.ndarray, repetitions: int = 1
) -> np.ndarray:
    """``C_ff(z) (a1 r + a2 v + a3 a + a4 j + a5 s)`` for a (5, n) stack of r..s (SI) → N,
    over ``repetitions`` back-to-back copies of it (the filter state carries over)."""
    x = np.tile(feedforward_input(desc, derivatives), repetitions)
    return kernels.sos_filter(_without_identity(desc.c_ff), x)
