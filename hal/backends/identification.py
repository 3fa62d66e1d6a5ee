"""FRF experiment plumbing every backend shares: request -> multisine, capture -> FrfResult.

The signal processing itself is :mod:`hal.frf`; this maps the HAL messages onto it.
"""

from __future__ import annotations

import numpy as np

from hal import frf
from hal.messages import FrfRequest, FrfResult
from hal.safety import Rejected


def design_excitation(req: FrfRequest, fs_hz: float) -> frf.Multisine:
    """The Schroeder-phased multisine of ``req`` at ``fs_hz`` (rms ``req.rms_n`` N)."""
    try:
        return frf.design_multisine(
            fs_hz, req.period_samples, req.f_min_hz, req.f_max_hz,
            n_lines=None if req.grid == "harmonic" else req.n_lines,
            grid=req.grid, phases="schroeder", seed=req.seed, rms=req.rms_n,
        )  # fmt: skip
    except ValueError as exc:
        field, sep, reason = str(exc).partition(": ")
        raise Rejected(field if sep else "excitation", reason if sep else str(exc)) from None


def estimate_to_result(
    req: FrfRequest,
    ms: frf.Multisine,
    u: np.ndarray,
    y: np.ndarray,
    w: np.ndarray,
    meta: dict,
) -> FrfResult:
    """Estimate ``P = Y/U`` (m/N) from the capture and record how it was measured."""
    est = frf.estimate_frf(ms, u, y, w=w, transient_periods=req.transient_periods)
    meta = dict(
        meta,
        method=str(est.meta.get("method", "")),
        n_periods=int(est.n_periods),
        transient_periods=req.transient_periods,
        period_samples=ms.period_samples,
        excitation="multisine",
        excitation_rms_n=float(ms.rms),
        excitation_grid=ms.grid,
        excitation_lines=int(ms.bins.size),
        controller_in_loop=True,
    )
    return FrfResult(
        experiment_id=req.experiment_id,
        status="ok",
        frequencies_hz=est.frequencies_hz,
        response=est.response,
        variance=np.real(est.variance),
        meta=meta,
    )
