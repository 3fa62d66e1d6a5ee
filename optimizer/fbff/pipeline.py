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

import dataclasses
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
from optimizer.fbff.refine import refine_feedforward
from optimizer.frf_data import Frd

__all__ = ["FbffConfig", "Fits", "fit_both", "error_bands", "controller_msg", "FbffPipeline",
           "LINEAR", "RESET"]  # fmt: skip

LINEAR, RESET = "linear+rigid", "reset+filtered"


@dataclass(frozen=True)
class FbffConfig:
    """Settings: bound shape ``bound_points`` ``((f/f1, dB), ...)``, ``f1_fixed_hz`` (None:
    maximised), ``sensitivity`` model of ``|S_fb|`` (``"hosidf"`` / ``"sidf"``), its bound
    ``s_max_db``; the differential evolution's ``maxiter`` x ``popsize`` per design; the move
    set (``distances_m``, ``max_accel_m_s2``, ``dwell_s``), ``e_b_m`` for the settling
    times; ``band_range_hz`` where the error bands are looked for, ``n_bands`` (<= 2);
    ``refine_experiments``: machine-in-the-loop refinement of (b)'s feedforward (0: off,
    :mod:`optimizer.fbff.refine`)."""

    bound_points: tuple[tuple[float, float], ...] = DEFAULT_BOUND_POINTS
    f1_fixed_hz: float | None = None
    sensitivity: str = "hosidf"
    s_max_db: float = 6.0
    maxiter: int = 30
    popsize: int = 6
    seed: int = 0
    distances_m: tuple[float, ...] = DEFAULT_DISTANCES_M
    max_accel_m_s2: float = 120.0
    dwell_s: float = 0.06
    e_b_m: float = 1e-6
    band_range_hz: tuple[float, float] = (5.0, 200.0)
    n_bands: int = 2
    refine_experiments: int = 0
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


def _first(sos: np.ndarray | None) -> np.ndarray | None:
    return None if sos is None else sos[0]


def _problem(family: CglpFamily, fit: FfFit, filtered: bool, plant: Frd, fs: float,
             cfg: FbffConfig, second: Frd | None = None) -> FbffProblem:  # fmt: skip
    return FbffProblem(family, FfSpace(fit, filtered, fs), plant, Bound(cfg.bound_points),
                       cfg.sensitivity, cfg.s_max_db, cfg.f1_fixed_hz,
                       () if second is None else (second,))  # fmt: skip


def _pair(
    problem: FbffProblem, cfg: FbffConfig, name: str, extra_start: np.ndarray | None = None
) -> tuple[FbffDesign, FbffDesign]:
    """The sequential design, then the simultaneous one started from it (and from
    ``extra_start``, full parameters, when given)."""
    seq = design_sequential(problem, cfg.maxiter, cfg.popsize, cfg.seed, f"{name} sequential")
    starts = [np.r_[seq.theta, seq.x_ff]] if seq.feasible else []
    if extra_start is not None:
        starts.append(np.clip(extra_start, problem.lower, problem.upper))
    x0 = np.array(starts) if starts else None
    sim = design_simultaneous(problem, x0, cfg.maxiter, cfg.popsize, cfg.seed, name)
    return seq, sim


def _reset_start(pb: FbffProblem, a: FbffDesign, filtered: FfFit) -> np.ndarray:
    """(b)'s parameters that start from the linear design (a): its linear part, a nearly
    linear CgLp (gamma at its upper bound, corner at crossover, band 5), neutral shaping
    filters (gain 1 at each band's centre), (a)'s rigid body with the filter fit's filter."""
    fam = pb.family
    fb = list(a.theta)
    if fam.reset:
        fb += [fam.upper[fam.i_gamma], 1.0, 5.0]
    j = len(fb)
    for _ in range(fam.n_shape):
        lo, hi = fam.lower[j], fam.upper[j]
        fb += [float(np.sqrt(lo * hi)), 1.0, 0.3]
        j += 3
    ff = [*a.x_ff[:3], *filtered.filter_params]
    return np.array(fb + ff, float)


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


class FbffPipeline:
    """Steps 1-5 of the module docstring, run lazily: :meth:`linear` (steps 1-3) and
    :meth:`reset` (steps 4-5, after :meth:`linear`); :meth:`report` the JSON-ready account.
    ``second``: the axis identified at another amplitude; the certificate must hold on it too.
    Experiment ids are ``<job>-moves12-linear`` and ``<job>-moves12-reset``."""

    def __init__(self, client: ExperimentClient, plant: Frd, fs: float, mass_kg: float,
                 cfg: FbffConfig, job: str,
                 progress: Callable[[str], None] = lambda _msg: None,
                 second: Frd | None = None) -> None:  # fmt: skip
        self.client, self.plant, self.fs, self.cfg, self.job = client, plant, fs, cfg, job
        self.second = second
        self.progress = progress
        self.traj: TrajectoryMsg = twelve_moves(
            cfg.distances_m, cfg.max_accel_m_s2, cfg.dwell_s, fs=fs
        )
        self.fits = fit_both(plant, fs, mass_kg)
        self.pa = _problem(CglpFamily(fs, self.fits.rigid.a3, reset=False), self.fits.rigid,
                           False, plant, fs, cfg, second)  # fmt: skip
        self.pb: FbffProblem | None = None
        self.a: dict[str, Any] | None = None
        self.b: dict[str, Any] | None = None
        self.r: dict[str, Any] | None = None

    def _run(self, problem: FbffProblem, design: FbffDesign, tag: str) -> ExperimentResult:
        req = ExperimentRequest(
            experiment_id=f"{self.job}-moves12-{tag}", controller=controller_msg(problem, design),
            trajectory=self.traj, channels=["r", "e", "u"], seed=self.cfg.seed + 10**6,
            limits=self.cfg.limits,
        )  # fmt: skip
        return self.client.run_experiment(req)

    def linear(self) -> dict[str, Any]:
        """(a): its sequential and simultaneous designs, its 12 moves, the error bands."""
        if self.a is None:
            cfg = self.cfg
            self.progress("designing linear feedback + rigid-body feedforward")
            seq, sim = _pair(self.pa, cfg, LINEAR)
            if not sim.feasible:
                raise ValueError(
                    "bound_points: no linear design meets the bound and the |S_fb| limit"
                )
            self.progress("12 moves with linear + rigid")
            res = self._run(self.pa, sim, "linear")
            if res.status != "ok":
                raise RuntimeError(f"the linear design's 12 moves ended {res.status}: {res.reason}")
            hi = min(cfg.band_range_hz[1], 2.0 * sim.f1_hz)
            bands = error_bands(res.e, self.fs, cfg.n_bands, (cfg.band_range_hz[0], hi))
            self.a = {"seq": seq, "sim": sim, "result": res, "bands": bands,
                      "moves": _moves_report(res, self.fs, cfg.e_b_m)}  # fmt: skip
        return self.a

    def reset(self) -> dict[str, Any]:
        """(b): designed with a shaping filter in each band of (a)'s error, its 12 moves."""
        if self.b is None:
            a = self.linear()
            self.progress(
                f"designing reset feedback + filtered feedforward (bands {a['bands']} Hz)"
            )
            fam = CglpFamily(self.fs, self.fits.rigid.a3, reset=True, shape_boxes_hz=a["bands"])
            self.pb = _problem(
                fam, self.fits.filtered, True, self.plant, self.fs, self.cfg, self.second
            )
            start = _reset_start(self.pb, a["sim"], self.fits.filtered)
            seq, sim = _pair(self.pb, self.cfg, RESET, start)
            if not sim.feasible:
                raise ValueError(
                    "bound_points: no reset design meets the bound and the |S_fb| limit"
                )
            self.progress("12 moves with reset + filtered")
            res = self._run(self.pb, sim, "reset")
            self.b = {"seq": seq, "sim": sim, "result": res,
                      "moves": _moves_report(res, self.fs, self.cfg.e_b_m)}  # fmt: skip
        return self.b

    def refine(self) -> dict[str, Any] | None:
        """(b)'s feedforward refined on the axis (None when ``refine_experiments`` is 0):
        the refined design, its 12 moves and what the experiments added."""
        if self.cfg.refine_experiments <= 0:
            return None
        if self.r is None:
            b = self.reset()
            pb = self.pb
            assert pb is not None
            sim: FbffDesign = b["sim"]
            self.progress(f"refining the feedforward on the axis ({self.cfg.refine_experiments})")

            def run(x_ff: np.ndarray, k: int) -> ExperimentResult:
                d = dataclasses.replace(sim, x_ff=x_ff, gains=pb.ff.gains(x_ff[None, :])[0],
                                        sos=_first(pb.ff.sos(x_ff[None, :])))  # fmt: skip
                return self._run(pb, d, f"refine-{k}")

            out = refine_feedforward(pb, sim.theta, sim.x_ff, run, self.cfg.refine_experiments)
            design = dataclasses.replace(
                sim, name=f"{RESET} refined", x_ff=out.x_ff,
                gains=pb.ff.gains(out.x_ff[None, :])[0], sos=_first(pb.ff.sos(out.x_ff[None, :])),
            )  # fmt: skip
            ev = pb.evaluate(np.r_[design.theta, design.x_ff][None, :])
            design = dataclasses.replace(design, f1_hz=float(ev["f1_hz"][0]))
            rms_frf = np.array(b["moves"]["rms_nm"]) if b["moves"]["rms_nm"] else None
            self.r = {"design": design, "result": out, "report": {
                "experiments": out.experiments,
                "rms_nm": [round(float(x) * 1e9, 3) for x in out.rms_m],
                "rms_frf_design_nm": None if rms_frf is None else rms_frf.tolist(),
                "rms_reduction_vs_frf_design_pct": None if rms_frf is None else [
                    round(float(x), 2) for x in 100 * (1 - out.rms_m * 1e9 / rms_frf)],
                "mean_rms_history_nm": [round(x * 1e9, 3) for x in out.best_history_m],
                "feedforward": dict(zip(pb.ff.names, map(float, out.x_ff), strict=True)),
                "ff_gains": [float(g) for g in design.gains],
                "f1_hz": round(design.f1_hz, 3),
            }}  # fmt: skip
        return self.r["report"]

    def linear_report(self) -> dict[str, Any]:
        a = self.linear()
        return {**a["sim"].report(self.pa), **a["moves"],
                "f1_sequential_hz": round(a["seq"].f1_hz, 3)}  # fmt: skip

    def reset_report(self) -> dict[str, Any]:
        b = self.reset()
        assert self.pb is not None
        return {**b["sim"].report(self.pb), **b["moves"],
                "f1_sequential_hz": round(b["seq"].f1_hz, 3),
                "bands_hz": [list(x) for x in self.linear()["bands"]],
                "bound_points": [list(p) for p in self.cfg.bound_points],
                "sensitivity": self.cfg.sensitivity}  # fmt: skip

    def reduction(self) -> list[float] | None:
        """RMS reduction of (b) vs (a) per move, percent."""
        ra, rb = self.linear()["moves"]["rms_nm"], self.reset()["moves"]["rms_nm"]
        if ra is None or rb is None:
            return None
        a, b = np.array(ra), np.array(rb)
        return [round(float(x), 2) for x in 100.0 * (1.0 - b / a)]

    def report(self) -> dict[str, Any]:
        f = self.fits
        return {
            "controllers": {LINEAR: self.linear_report(), RESET: self.reset_report()},
            "rms_reduction_per_move": self.reduction(),
            "refined": self.refine(),
            "fits": {
                "resonance_hz": list(f.resonance),
                **{
                    name: {
                        "a2": x.a2,
                        "a3": x.a3,
                        "tau_s": x.tau_s,
                        "filter": list(x.filter_params),
                        "rms_residual": x.rms_residual,
                    }
                    for name, x in (("rigid", f.rigid), ("filtered", f.filtered))
                },
            },  # fmt: skip
            "moves": [
                {"distance_m": m.distance_m, "move_time_s": m.move_time_s} for m in self.traj.moves
            ],  # fmt: skip
        }

    def objects(self) -> dict[str, Any]:
        """What the figures need."""
        a, b = self.linear(), self.reset()
        return {"fits": self.fits, "problems": (self.pa, self.pb),
                "designs": (a["seq"], a["sim"], b["seq"], b["sim"]),
                "results": (a["result"], b["result"])}  # fmt: skip
