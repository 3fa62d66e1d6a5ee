"""The seed-004 comparison as one pipeline, shared by the study and the ``fbff`` job family.

1. the two feedforward fits on the measured FRF (:mod:`~optimizer.fbff.ff_fit`);
2. (a) linear feedback + rigid-body feedforward: sequential and simultaneous f1 design;
3. the 12 moves with (a) on the axis; the two strongest bands of its error spectrum;
4. (b) CgLp feedback with a shaping filter in each band + rigid-body and 2nd-order filter
   feedforward: sequential and simultaneous f1 design;
5. the 12 moves with (b); RMS error per move and worst settling time of both.

Experiments go through an :class:`~optimizer.experiment_client.ExperimentClient`, so the same
code runs on an in-process axis (study) and through a job's logged axis link (jobs).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.signal import find_peaks, welch

from hal.messages import (
    ControllerMsg,
    ExperimentRequest,
    ExperimentResult,
    SafetyLimits,
    TrajectoryMsg,
)
from optimizer.experiment_client import ExperimentClient
from optimizer.families.cglp import CglpFamily
from optimizer.fbff.bound import DEFAULT_BOUND_POINTS, Bound
from optimizer.fbff.design import (
    FbffDesign,
    FbffProblem,
    FfSpace,
    design_sequential,
    design_simultaneous,
)
from optimizer.fbff.ff_fit import FfFit, first_resonance_hz, fit_rigid, fit_rigid_filter
from optimizer.fbff.moves import DEFAULT_DISTANCES_M, rms_per_move, settling_per_move, twelve_moves
from optimizer.frf_data import Frd

__all__ = ["FbffConfig", "Fits", "fit_both", "error_bands", "controller_msg", "run_pipeline",
           "LINEAR", "RESET"]  # fmt: skip

LINEAR, RESET = "linear+rigid", "reset+filtered"


@dataclass(frozen=True)
class FbffConfig:
    """Settings: bound shape ``bound_points`` ``((f/f1, dB), ...)``, ``f1_fixed_hz`` (None:
    maximised), ``sensitivity`` model of ``|S_fb|`` (``"hosidf"`` / ``"sidf"``), its bound
    ``s_max_db``; the differential evolution's ``maxiter`` x ``popsize`` per design; the move
    set (``distances_m``, ``max_accel_m_s2``, ``dwell_s``), ``e_b_m`` for the settling
    times; ``band_range_hz`` where the error bands are looked for, ``n_bands`` (<= 2)."""

    bound_points: tuple[tuple[float, float], ...] = DEFAULT_BOUND_POINTS
    f1_fixed_hz: float | None = None
    sensitivity: str = "hosidf"
    s_max_db: float = 6.0
    maxiter: int = 30
    popsize: int = 6
    seed: int = 0
    distances_m: tuple[float, ...] = DEFAULT_DISTANCES_M
    max_accel_m_s2: float = 120.0
    dwell_s: float = 0.025
    e_b_m: float = 1e-6
    band_range_hz: tuple[float, float] = (5.0, 200.0)
    n_bands: int = 2
    limits: SafetyLimits = field(default_factory=SafetyLimits)


@dataclass(frozen=True)
class Fits:
    """Both feedforward fits and the first ``resonance`` ``(f_res, f_anti)`` (Hz)."""

    rigid: FfFit
    filtered: FfFit
    resonance: tuple[float, float]


def fit_both(plant: Frd, fs: float, mass_kg: float) -> Fits:
    """Rigid body below half the first resonance, rigid + filter up to 1.5 times it."""
    res = first_resonance_hz(plant, mass_kg)
    f0 = float(plant.frequencies_hz[0])
    rigid = fit_rigid(plant, fs, (f0, res[0] / 2))
    filtered = fit_rigid_filter(plant, fs, rigid, res, (f0, 1.5 * res[0]))
    return Fits(rigid, filtered, res)


def error_bands(
    e: np.ndarray, fs: float, n: int, f_range_hz: tuple[float, float], width: float = 1.3
) -> tuple[tuple[float, float], ...]:
    """The ``n`` strongest peaks of the error's power spectrum (Welch) inside ``f_range_hz``,
    each as a box ``(f / width, f * width)`` (Hz) for a shaping filter; fewer if the spectrum
    has fewer peaks there."""
    nper = int(min(e.size, 2 ** int(np.log2(max(fs / 2.0, 16)))))
    f, p = welch(np.asarray(e, float), fs=fs, nperseg=nper)
    sel = (f >= f_range_hz[0]) & (f <= f_range_hz[1])
    idx = np.flatnonzero(sel)
    peaks, _ = find_peaks(p[idx])
    order = peaks[np.argsort(p[idx][peaks])[::-1]]
    out: list[tuple[float, float]] = []
    for k in order:
        fk = float(f[idx][k])
        if all(not (lo <= fk <= hi) for lo, hi in out):
            out.append((max(fk / width, 0.5), fk * width))
        if len(out) == n:
            break
    return tuple(sorted(out))


def controller_msg(problem: FbffProblem, design: FbffDesign) -> ControllerMsg:
    """The drive's description: the family's feedback, the design's feedforward gains and
    filter."""
    msg = problem.family.to_description(design.theta)
    update: dict[str, Any] = {"ff_gains": np.asarray(design.gains, float)}
    if design.sos is not None:
        update["c_ff"] = np.asarray(design.sos, float)
    return msg.model_copy(update=update)


def _problem(family: CglpFamily, fit: FfFit, filtered: bool, plant: Frd, fs: float,
             cfg: FbffConfig) -> FbffProblem:  # fmt: skip
    return FbffProblem(family, FfSpace(fit, filtered, fs), plant, Bound(cfg.bound_points),
                       cfg.sensitivity, cfg.s_max_db, cfg.f1_fixed_hz)  # fmt: skip


def _pair(problem: FbffProblem, cfg: FbffConfig, name: str) -> tuple[FbffDesign, FbffDesign]:
    seq = design_sequential(problem, cfg.maxiter, cfg.popsize, cfg.seed, f"{name} sequential")
    x0 = np.r_[seq.theta, seq.x_ff] if seq.feasible else None
    sim = design_simultaneous(problem, x0, cfg.maxiter, cfg.popsize, cfg.seed, name)
    return seq, sim


def _moves_report(res: ExperimentResult, fs: float, e_b: float) -> dict[str, Any]:
    if res.status != "ok":
        return {"status": res.status, "reason": res.reason, "rms_nm": None,
                "worst_settling_ms": None}  # fmt: skip
    rms = rms_per_move(res.e, res.segments)
    ts = settling_per_move(res.e, fs, res.segments, e_b)
    return {
        "status": "ok",
        "rms_nm": [round(float(x) * 1e9, 3) for x in rms],
        "settling_ms": [round(float(x) * 1e3, 3) for x in ts],
        "worst_settling_ms": round(float(np.max(ts)) * 1e3, 3),
    }


def run_pipeline(
    client: ExperimentClient,
    plant: Frd,
    fs: float,
    mass_kg: float,
    cfg: FbffConfig,
    job: str,
    progress: Callable[[str], None] = lambda _msg: None,
) -> dict[str, Any]:
    """Steps 1-5 of the module docstring; returns a JSON-ready report plus the objects the
    plots need under ``"_objects"`` (problems, designs, fits, traces)."""
    traj: TrajectoryMsg = twelve_moves(cfg.distances_m, cfg.max_accel_m_s2, cfg.dwell_s, fs=fs)
    fits = fit_both(plant, fs, mass_kg)
    progress("designing linear feedback + rigid-body feedforward")
    pa = _problem(CglpFamily(fs, fits.rigid.a3, reset=False), fits.rigid, False, plant, fs, cfg)
    seq_a, sim_a = _pair(pa, cfg, LINEAR)

    def run(problem: FbffProblem, design: FbffDesign, tag: str) -> ExperimentResult:
        req = ExperimentRequest(
            experiment_id=f"{job}-moves12-{tag}", controller=controller_msg(problem, design),
            trajectory=traj, channels=["r", "e", "u"], seed=cfg.seed + 10**6, limits=cfg.limits,
        )  # fmt: skip
        return client.run_experiment(req)

    if not sim_a.feasible:
        raise ValueError("bound_points: no linear design meets the bound and |S_fb| limit")
    progress("12 moves with linear + rigid")
    res_a = run(pa, sim_a, "linear")
    if res_a.status != "ok":
        raise RuntimeError(f"the linear design's 12 moves ended {res_a.status}: {res_a.reason}")
    hi = min(cfg.band_range_hz[1], 2.0 * sim_a.f1_hz)
    bands = error_bands(res_a.e, fs, cfg.n_bands, (cfg.band_range_hz[0], hi))
    progress(f"designing reset feedback + filtered feedforward (bands {bands} Hz)")
    fam_b = CglpFamily(fs, fits.rigid.a3, reset=True, shape_boxes_hz=bands)
    pb = _problem(fam_b, fits.filtered, True, plant, fs, cfg)
    seq_b, sim_b = _pair(pb, cfg, RESET)
    if not sim_b.feasible:
        raise ValueError("bound_points: no reset design meets the bound and |S_fb| limit")
    progress("12 moves with reset + filtered")
    res_b = run(pb, sim_b, "reset")
    ra, rb = _moves_report(res_a, fs, cfg.e_b_m), _moves_report(res_b, fs, cfg.e_b_m)
    reduction = None
    if ra["rms_nm"] is not None and rb["rms_nm"] is not None:
        a, b = np.array(ra["rms_nm"]), np.array(rb["rms_nm"])
        reduction = [round(float(x), 2) for x in 100.0 * (1.0 - b / a)]
    return {
        "controllers": {
            LINEAR: {**sim_a.report(pa), **ra, "f1_sequential_hz": round(seq_a.f1_hz, 3)},
            RESET: {
                **sim_b.report(pb),
                **rb,
                "f1_sequential_hz": round(seq_b.f1_hz, 3),
                "bands_hz": [list(b) for b in bands],
            },  # fmt: skip
        },
        "rms_reduction_per_move": reduction,
        "fits": {
            "resonance_hz": list(fits.resonance),
            **{
                name: {
                    "a2": f.a2,
                    "a3": f.a3,
                    "tau_s": f.tau_s,
                    "filter": list(f.filter_params),
                    "rms_residual": f.rms_residual,
                }
                for name, f in (("rigid", fits.rigid), ("filtered", fits.filtered))
            },
        },  # fmt: skip
        "moves": [{"distance_m": m.distance_m, "move_time_s": m.move_time_s} for m in traj.moves],
        "_objects": {
            "fits": fits,
            "problems": (pa, pb),
            "designs": (seq_a, sim_a, seq_b, sim_b),
            "results": (res_a, res_b),
        },  # fmt: skip
    }
