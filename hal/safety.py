"""Safety interlocks applied by the node around every backend call (DESIGN.md §7).

Three layers, in order:

1. :func:`clip_limits` — the requested trip limits never exceed the axis's hard limits.
2. :func:`check_experiment` / :func:`check_frf` — a request the axis cannot execute is rejected
   before anything moves, with the field and the reason.
3. :func:`check_trace` — the captured trace is checked again on ``|e|``, ``|u|``, non-finite values
   and duration, so a backend (or drive firmware) that failed to trip is still caught and the
   result says ``tripped``. The node then brings the axis back to its safe state.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np

from hal.messages import (
    AxisInfo,
    ControllerMsg,
    ExperimentRequest,
    ExperimentResult,
    FieldError,
    FrfRequest,
    HardLimits,
    SafetyLimits,
)

_R = TypeVar("_R")


class Rejected(FieldError):
    """A request the axis cannot execute (safety checks, a backend, a drive, the setpoint or
    excitation design); ``field`` uses the request's field path. Answered as a result with
    ``status = "rejected"``, ``field`` and ``reason``."""

    def as_result(self, result_type: type[_R], experiment_id: str, meta: dict | None = None) -> _R:
        """The answer to the rejected request (an ``ExperimentResult`` or ``FrfResult``)."""
        extra = {} if meta is None else {"meta": meta}
        return result_type(
            experiment_id=experiment_id, status="rejected", field=self.field, reason=self.reason,
            **extra,
        )  # fmt: skip


def clip_limits(requested: SafetyLimits, hard: HardLimits) -> SafetyLimits:
    """Each requested limit, but no larger than the hard one."""
    return SafetyLimits(
        max_abs_e_m=min(requested.max_abs_e_m, hard.max_abs_e_m),
        max_abs_u_n=min(requested.max_abs_u_n, hard.max_abs_u_n),
        max_duration_s=min(requested.max_duration_s, hard.max_duration_s),
    )


def check_controller(ctrl: ControllerMsg, info: AxisInfo) -> None:
    """Reject a controller of the wrong rate, element or size for this axis."""
    if abs(ctrl.fs_hz - info.fs_hz) > 1e-9 * info.fs_hz:
        raise Rejected("controller.fs_hz", f"is {ctrl.fs_hz} Hz, the axis runs at {info.fs_hz} Hz")
    if ctrl.nonlinear.kind not in info.nonlinear_supported:
        raise Rejected(
            "controller.nonlinear.kind",
            f"{ctrl.nonlinear.kind!r} not supported (axis supports {info.nonlinear_supported})",
        )
    for name in ("c_pre", "c_post", "c_par", "c_ff"):
        sos = getattr(ctrl, name)
        if sos.shape[0] < 1 or sos.shape[0] > info.max_sos_sections:
            raise Rejected(
                f"controller.{name}",
                f"{sos.shape[0]} sections, the axis takes 1..{info.max_sos_sections}",
            )
        if not np.all(np.isfinite(sos)):
            raise Rejected(f"controller.{name}", "contains NaN or inf")
    if ctrl.ff_gains.shape != (5,) or not np.all(np.isfinite(ctrl.ff_gains)):
        raise Rejected("controller.ff_gains", "expected 5 finite gains a1..a5")


def check_experiment(req: ExperimentRequest, info: AxisInfo, limits: SafetyLimits) -> None:
    """Reject what the axis cannot execute: controller, stroke, experiment length."""
    check_controller(req.controller, info)
    lo, hi = info.hard_limits.stroke_m
    pos = np.cumsum([req.trajectory.start_m] + [m.distance_m for m in req.trajectory.moves])
    bad = np.flatnonzero((pos < lo) | (pos > hi))
    if bad.size:
        i = int(bad[0])
        name = "trajectory.start_m" if i == 0 else f"trajectory.moves[{i - 1}].distance_m"
        raise Rejected(
            name, f"position {pos[i] * 1e3:.3f} mm outside the stroke [{lo * 1e3}, {hi * 1e3}] mm"
        )
    duration = req.trajectory.duration_s() * req.repetitions
    if duration > limits.max_duration_s:
        raise Rejected(
            "trajectory",
            f"{req.repetitions} repetition(s) last {duration:.3f} s, "
            f"limit {limits.max_duration_s:.3f} s",
        )
    if not req.channels:
        raise Rejected("channels", "capture at least one channel")


def check_frf(req: FrfRequest, info: AxisInfo, limits: SafetyLimits) -> None:
    """Reject an FRF measurement outside the band, force or time the axis allows."""
    check_controller(req.controller, info)
    if req.f_max_hz >= info.fs_hz / 2:
        raise Rejected("f_max_hz", f"must be below Nyquist {info.fs_hz / 2} Hz")
    if req.f_min_hz < info.fs_hz / req.period_samples:
        raise Rejected(
            "f_min_hz",
            f"below the resolution fs/period_samples = {info.fs_hz / req.period_samples} Hz",
        )
    # a multisine's peak is a few times its RMS; keep the RMS well inside the force limit
    if 3.0 * req.rms_n > limits.max_abs_u_n:
        raise Rejected("rms_n", f"3 x {req.rms_n} N exceeds |u| limit {limits.max_abs_u_n} N")
    duration = req.period_samples * req.periods / info.fs_hz
    if duration > limits.max_duration_s:
        raise Rejected(
            "periods", f"measurement lasts {duration:.3f} s, limit {limits.max_duration_s:.3f} s"
        )


def _first_violation(x: np.ndarray, limit: float) -> int | None:
    """Index of the first sample that is non-finite or beyond ``|limit|``."""
    if x.size == 0:
        return None
    bad = ~np.isfinite(x) | (np.abs(x) > limit)
    idx = int(np.argmax(bad))
    return idx if bad[idx] else None


def check_trace(result: ExperimentResult, limits: SafetyLimits) -> ExperimentResult:
    """Return ``result`` as ``tripped`` if its trace breaks the limits, else unchanged.

    Checks the first offending sample over ``e`` (m), ``u`` (N) and the trace length (s).
    """
    if result.status != "ok":
        return result
    trips: list[tuple[int, str]] = []
    for name, limit in (("e", limits.max_abs_e_m), ("u", limits.max_abs_u_n)):
        x = getattr(result, name)
        k = _first_violation(x, limit)
        if k is not None:
            what = "non-finite" if not np.isfinite(x[k]) else f"|{name}| = {abs(x[k]):.4g}"
            trips.append((k, f"{what} beyond limit {limit:.4g} at sample {k}"))
    for name in ("r", "y", "u_ff"):
        x = getattr(result, name)
        k = _first_violation(x, np.inf)
        if k is not None:
            trips.append((k, f"non-finite {name} at sample {k}"))
    n = max((getattr(result, c).size for c in ("r", "y", "e", "u", "u_ff")), default=0)
    if result.fs_hz > 0 and n / result.fs_hz > limits.max_duration_s * (1 + 1e-9):
        k = int(limits.max_duration_s * result.fs_hz)
        trips.append((k, f"duration {n / result.fs_hz:.3f} s beyond {limits.max_duration_s} s"))
    if not trips:
        return result
    k, reason = min(trips)
    meta = dict(result.meta, tripped_by="node")
    return result.model_copy(
        update={"status": "tripped", "reason": reason, "trip_sample": k, "meta": meta}
    )
