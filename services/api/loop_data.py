"""The loop analysis the dashboard plots, computed from a job's log and result with numpy.

For the measured plant FRF ``P(j 2 pi f)`` (m/N) and each controller the job put on the axis
(the baselines' and the tuned controller's validation experiments, or during the tuning the
best tuning experiment so far): the controller response ``C`` (N/m) evaluated from the very
description the drive ran (its logged second-order sections at the axis rate), ``L = P C``,
``S = 1 / (1 + L)``, the peak ``|S|`` against the job's modulus-margin bound, the crossover, and
``L`` at a few marked frequencies for the Nyquist plot. A HIGS controller is shown with the
HIGS replaced by its describing function (an approximation, first harmonic only; the job
certified it on the FRF with the circle criterion instead).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from optimizer.drive_response import controller_response
from optimizer.families.base import parameter_unit
from services.api.log_tail import LogTail
from services.api.models import float_list
from services.jobs.result import tuned_name

__all__ = ["loop_data", "MARK_FREQUENCIES_HZ"]

#: Frequencies (Hz) marked on the Nyquist curve (those inside the measured band).
MARK_FREQUENCIES_HZ = (20.0, 50.0, 100.0, 200.0, 500.0, 1000.0, 2000.0)


def _plain(obj: Any) -> Any:
    """``obj`` with numpy arrays as (nested) lists: the drive description as JSON."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    return obj


def _crossover(f: np.ndarray, mag: np.ndarray) -> float | None:
    """The first frequency (Hz) where ``|L|`` falls through 1, log-interpolated."""
    above = mag >= 1.0
    idx = np.flatnonzero(above[:-1] & ~above[1:])
    if not idx.size:
        return None
    i = int(idx[0])
    a, b = np.log(mag[i]), np.log(mag[i + 1])
    w = a / (a - b) if a != b else 0.0
    return float(np.exp(np.log(f[i]) + w * (np.log(f[i + 1]) - np.log(f[i]))))


def _controllers(
    tail: LogTail, result: dict[str, Any] | None
) -> tuple[dict[str, dict[str, Any]], str | None]:
    """Name -> the logged experiment of each controller, and the tuned controller's name: the
    result's validation experiments, or (job still running) the validations logged so far and,
    until the tuned controller's own validation is logged, the best tuning experiment so far."""
    out: dict[str, dict[str, Any]] = {}
    if result:
        for name, c in (result.get("controllers") or {}).items():
            x = tail.experiment(c.get("validation_id") or "")
            if x is not None:
                out[name] = {"x": x, "summary": c}
        tuned = tuned_name(result)
        return out, tuned if tuned in out else None
    prefix = f"{tail.job_id}-val-"
    tuned: str | None = None
    tuning_started = False
    for row in tail.rows:
        tuning_started = tuning_started or row.kind == "esc"
        if row.kind == "validation":
            x = tail.experiment(row.experiment_id)
            if x is not None:
                name = row.experiment_id[len(prefix) :].upper()
                out[name] = {"x": x, "summary": {}}
                # the baselines are validated before the tuner's first experiment, the tuned
                # controller after its last, whatever the tuner (ESC, CMA-ES, DIRECT)
                tuned = name if tuning_started else tuned
    settled = [r for r in tail.rows if r.kind == "esc" and r.settling_s is not None]
    if settled and tuned is None:
        best = min(settled, key=lambda r: r.settling_s)
        x = tail.experiment(best.experiment_id)
        if x is not None:
            tuned = "best tuning experiment so far"
            out[tuned] = {"x": x, "summary": {}}
    return out, tuned


def loop_data(
    tail: LogTail, result: dict[str, Any] | None, modulus_margin_db: float
) -> dict[str, Any]:
    """Everything the analysis plots need; see the module docstring. Frequencies in Hz,
    magnitudes in dB, phases in degrees (unwrapped), ``L`` and ``S`` as real/imag parts."""
    frf = tail.contents.frf
    bound = 10.0 ** (modulus_margin_db / 20.0)
    out: dict[str, Any] = {
        "modulus_margin_db": modulus_margin_db,
        "s_bound": bound,
        "circle_radius": 1.0 / bound,  # |1 + L| >= 1/bound  <=>  |S| <= bound
        "frf": None,
        "controllers": {},
        "tuned": None,
    }
    if frf is None or frf.result.status != "ok":
        return out
    f = np.asarray(frf.result.frequencies_hz, dtype=float)
    p = np.asarray(frf.result.response, dtype=complex)
    with np.errstate(divide="ignore"):
        out["frf"] = {
            "frequencies_hz": float_list(f),
            "magnitude_db": float_list(20.0 * np.log10(np.abs(p))),
            "phase_deg": float_list(np.degrees(np.unwrap(np.angle(p)))),
            "coherence": float_list(frf.result.coherence),
        }
    marks = [m for m in MARK_FREQUENCIES_HZ if f[0] <= m <= f[-1]]
    mark_idx = [int(np.argmin(np.abs(np.log(f / m)))) for m in marks]
    controllers, out["tuned"] = _controllers(tail, result)
    for name, item in controllers.items():
        x = item["x"]
        ctrl = x.request.controller
        c, kind = controller_response(ctrl, f)
        loop = p * c
        s = 1.0 / (1.0 + loop)
        s_db = 20.0 * np.log10(np.abs(s))
        k = int(np.argmax(s_db))
        names = list(x.theta_names)
        summary = item["summary"]
        out["controllers"][name] = {
            "experiment_id": x.request.experiment_id,
            "response": kind,
            "l_re": float_list(loop.real),
            "l_im": float_list(loop.imag),
            "s_db": float_list(s_db),
            "l_db": float_list(20.0 * np.log10(np.abs(loop))),
            "peak_s_db": float(s_db[k]),
            "peak_s_hz": float(f[k]),
            "meets_bound": bool(s_db[k] <= modulus_margin_db),
            "crossover_hz": _crossover(f, np.abs(loop)),
            "marks": [
                {"f_hz": float(f[i]), "re": float(loop[i].real), "im": float(loop[i].imag)}
                for i in mark_idx
            ],
            "theta": None if x.theta is None else float_list(x.theta),
            "theta_names": names,
            "theta_units": [parameter_unit(n) for n in names],
            "pid": summary.get("pid"),
            "worst_settling_ms": summary.get("worst_settling_ms"),
            "censored": summary.get("censored"),
            "task_settling_ms": summary.get("task_settling_ms"),
            "task_censored": summary.get("task_censored"),
            "drive": _plain(ctrl.model_dump()),
        }
    return out
