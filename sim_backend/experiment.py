"""Closed-loop experiments on a simulated stage: motion tasks and injected-signal runs.

The stage only runs the loop and captures signals; designing excitations and estimating FRFs is
signal processing that a real drive needs too, so it lives in ``hal.frf``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim_backend import kernels
from sim_backend.controller import ControllerDescription
from sim_backend.noise import gaussian_noise
from sim_backend.runtime import feedforward_input, pack
from sim_backend.stage_model import Stage
from sim_backend.trajectory import TaskSignals

_NO_INJECTION = np.zeros(0)


@dataclass(frozen=True)
class SafetyLimits:
    """Trip limits of one experiment: ``|e|`` (m), ``|u|`` command (N), duration (s)."""

    max_abs_error_m: float = 1e-3
    max_abs_force_n: float = float("inf")
    max_duration_s: float = 60.0


_DEFAULT_LIMITS = SafetyLimits()


@dataclass
class MotionResult:
    """Captured signals of one experiment, truncated at a trip.

    ``u`` is the total plant-input command (N) at each sample (feedback + feedforward +
    injection), applied one sample later; ``y`` the encoder reading (m); ``e = r − y``.
    ``segments`` rows are (start, end_of_motion, end_of_dwell) of every move of every repetition.
    """

    status: str
    fs: float
    r: np.ndarray
    y: np.ndarray
    e: np.ndarray
    u: np.ndarray
    u_ff: np.ndarray
    segments: np.ndarray
    reason: str | None = None
    trip_sample: int | None = None
    meta: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def _run(
    stage: Stage,
    desc: ControllerDescription,
    r1: np.ndarray,
    ff1: np.ndarray,
    repetitions: int,
    w: np.ndarray,
    seed: int,
    limits: SafetyLimits,
    noise: bool,
    nonlinear: bool,
    segments: np.ndarray,
    meta: dict,
) -> MotionResult:
    """``r1`` (m) and the feedforward input ``ff1`` (before ``c_ff``) of one repetition;
    ``w`` (N) the injected signal over the whole run, or empty."""
    packed = pack(desc, stage.fs)
    n_total = r1.size * repetitions
    n_max = math.floor(limits.max_duration_s * stage.fs)
    n = min(n_total, n_max)
    plant = stage.kernel_plant
    nlp = stage.nonlinear_vector()
    if not nonlinear:
        k = kernels
        nlp[[k.P_COULOMB, k.P_CABLE, k.P_CABLE3, k.P_RIPPLE, k.P_COGGING, k.P_STACK_K]] = 0.0
        nlp[k.P_STRIBECK] = 1.0  # a harmless divisor once Coulomb friction is off
    if noise:
        nz = gaussian_noise(seed, n, nlp[kernels.P_NOISE])
    else:
        nz = np.zeros(n)
        nlp[kernels.P_QUANT] = 0.0  # ideal encoder: no quantisation either
    r, u_ff, y, e, u = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    status, ran = kernels.closed_loop(
        plant.vector, plant.at_rest(float(r1[0])), nlp, r1, ff1, packed.c_ff, w, nz,
        *packed.args(), int(stage.params["axis"]["delay_samples"]), limits.max_abs_error_m,
        limits.max_abs_force_n, r, u_ff, y, e, u,
    )  # fmt: skip
    reason = None
    if status == kernels.STATUS_ERROR_LIMIT:
        reason = (
            f"|e| = {abs(e[ran - 1]):.3g} m exceeds max_abs_error_m = {limits.max_abs_error_m:g}"
        )
    elif status == kernels.STATUS_FORCE_LIMIT:
        reason = (
            f"|u| = {abs(u[ran - 1]):.3g} N exceeds max_abs_force_n = {limits.max_abs_force_n:g}"
        )
    elif status == kernels.STATUS_NON_FINITE:
        reason = "non-finite value in the loop"
    elif ran < n_total:
        status = -1
        reason = (
            f"duration {n_total / stage.fs:g} s exceeds max_duration_s = {limits.max_duration_s:g}"
        )
    return MotionResult(
        status="ok" if status == kernels.STATUS_OK else "tripped",
        fs=stage.fs,
        r=r[:ran],
        y=y[:ran],
        e=e[:ran],
        u=u[:ran],
        u_ff=u_ff[:ran],
        segments=segments,
        reason=reason,
        trip_sample=None if status == kernels.STATUS_OK else ran - 1,
        meta={"machine_id": stage.machine_id, "seed": seed, **meta},
    )


def run_motion(
    stage: Stage,
    desc: ControllerDescription,
    signals: TaskSignals,
    repetitions: int = 1,
    seed: int = 0,
    limits: SafetyLimits | None = None,
    noise: bool = True,
    nonlinear: bool = True,
) -> MotionResult:
    """Execute a motion task ``repetitions`` times back to back under ``desc``.

    ``noise=False`` gives an ideal encoder (no noise, no quantisation); ``nonlinear=False``
    drops friction, cable, ripple and position-dependent stiffness (the linearised plant, for
    ground-truth comparisons). Raises ControllerError for a description the runtime refuses.
    """
    if repetitions < 1:
        raise ValueError("repetitions: must be >= 1")
    if abs(signals.fs - stage.fs) > 1e-9 * stage.fs:
        raise ValueError(f"signals.fs: {signals.fs} Hz, the axis runs at {stage.fs} Hz")
    limits = limits or _DEFAULT_LIMITS
    offsets = np.arange(0, repetitions * signals.n, signals.n)[:, None, None]
    segments = (signals.segments + offsets).reshape(-1, 3)
    meta = {"repetitions": repetitions}
    ff1 = feedforward_input(desc, (signals.r, signals.v, signals.a, signals.j, signals.s))
    return _run(
        stage, desc, signals.r, ff1, repetitions, _NO_INJECTION, seed, limits, noise, nonlinear,
        segments, meta,
    )  # fmt: skip


def run_injection(
    stage: Stage,
    desc: ControllerDescription,
    w: np.ndarray,
    seed: int = 0,
    limits: SafetyLimits | None = None,
    noise: bool = True,
    nonlinear: bool = True,
    position_m: float = 0.0,
) -> MotionResult:
    """Hold ``position_m`` under ``desc`` while ``w`` (N) is added at the plant input.

    Captures the total plant input ``u``, ``y`` and ``e`` (FRF identification experiments).
    """
    w = np.ascontiguousarray(np.asarray(w, dtype=float))
    if w.ndim != 1 or not np.all(np.isfinite(w)):
        raise ValueError("w: expected a finite 1-D excitation (N)")
    limits = limits or _DEFAULT_LIMITS
    r = np.full(w.size, float(position_m))
    no_moves = np.zeros((0, 3), dtype=np.int64)
    meta = {"position_m": position_m}
    return _run(
        stage, desc, r, np.zeros(w.size), 1, w, seed, limits, noise, nonlinear, no_moves, meta
    )
