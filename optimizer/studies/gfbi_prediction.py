"""Predicted vs simulated steady-state error of GFBI loops under a sinusoidal reference (issue 11).

For ``r = A sin(2 pi f t)`` the pseudo-sensitivity predicts the steady error amplitude
``max_t |e| = S_inf(f) A`` from the plant FRF (:class:`~optimizer.describing.gfbi_loop.GfbiLoop`);
the simulation gives the measured one. The error ``20 log10(measured / predicted)`` dB is
reported separately where the seed's assumption 2 holds (two resets per period of the predicted
error) and where it does not.

The HAL runs move profiles only, so the caller supplies ``simulate(ctrl, r) -> e`` (the bench
below drives the simulated axis' sample loop directly with the sampled reference; the linear
plant, no noise: the describing functions assume an LTI plant).

Bench (wb-ref and wb-001, 6 GFBI controllers, 24 frequencies)::

    .venv/bin/python -m optimizer.studies.gfbi_prediction
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hal.messages import ControllerMsg
from optimizer.describing.gfbi_loop import GfbiLoop, resets_of, tune_fc
from optimizer.describing.pseudo_sensitivity import pseudo_sensitivity
from optimizer.families.gfbi import GfbiFamily
from optimizer.gfa import reference_linear

Simulate = Callable[[ControllerMsg, np.ndarray], np.ndarray]


def sine_reference(
    f_hz: float, fs: float, amplitude_m: float, settle_s: float, periods: int
) -> tuple[np.ndarray, int]:
    """``A sin(2 pi f t)`` sampled at ``fs`` for ``settle_s`` plus ``periods`` periods (s, Hz,
    m); returns ``(r, first sample of the measured window)``."""
    n_win = int(round(periods * fs / f_hz))
    n_settle = int(round(settle_s * fs))
    k = np.arange(n_settle + n_win)
    return amplitude_m * np.sin(2 * np.pi * f_hz * k / fs), n_settle


@dataclass(frozen=True)
class PredictionComparison:
    """Per controller and frequency ``(n_c, n_w)``: predicted and measured error amplitude per
    unit reference, predicted and measured resets per period."""

    f_hz: np.ndarray
    predicted: np.ndarray
    measured: np.ndarray
    resets_predicted: np.ndarray
    resets_measured: np.ndarray

    @property
    def error_db(self) -> np.ndarray:
        return 20.0 * np.log10(self.measured / self.predicted)

    def summary(self) -> dict[str, dict[str, float]]:
        """|error| statistics (dB) where assumption 2 holds and where it does not."""
        out = {}
        holds = self.resets_predicted == 2
        for key, mask in (("assumption_2_holds", holds), ("assumption_2_violated", ~holds)):
            err = np.abs(self.error_db[mask])
            out[key] = {
                "points": int(err.size),
                "median_abs_db": round(float(np.median(err)), 2) if err.size else float("nan"),
                "p90_abs_db": round(float(np.quantile(err, 0.9)), 2) if err.size else float("nan"),
                "max_abs_db": round(float(np.max(err)), 2) if err.size else float("nan"),
            }
        return out


def compare(
    loop: GfbiLoop,
    theta: np.ndarray,
    simulate: Simulate,
    amplitude_m: float = 1e-6,
    settle_s: float = 1.0,
    periods: int = 10,
) -> PredictionComparison:
    """Predict on ``loop.f_hz`` and simulate every candidate of ``theta (n, d)`` there."""
    fam = loop.family
    t = fam.validate_theta(theta)
    s_n = loop.sensitivities(t)
    pred = pseudo_sensitivity(s_n)
    n_pred = resets_of(s_n)
    meas = np.empty_like(pred)
    n_meas = np.empty(pred.shape, dtype=int)
    for i, row in enumerate(t):
        ctrl = fam.to_description(row)
        for j, f in enumerate(loop.f_hz):
            r, start = sine_reference(float(f), fam.fs, amplitude_m, settle_s, periods)
            e = np.asarray(simulate(ctrl, r))[start:]
            meas[i, j] = np.max(np.abs(e)) / amplitude_m
            pos = e >= 0.0
            n_meas[i, j] = int(round(np.sum(pos[1:] != pos[:-1]) / periods))
    return PredictionComparison(loop.f_hz, pred, meas, n_pred, n_meas)


def study_controllers(
    loop_serial: GfbiLoop, loop_parallel: GfbiLoop, linear: np.ndarray, f_skip_hz: float
) -> list[tuple[str, GfbiLoop, np.ndarray]]:
    """Six GFBI controllers around ``linear``: serial gamma 0, 0.5; parallel gamma -0.3, 0,
    0.5 with ``fc`` by the bisection for ``f_skip_hz``; parallel gamma 0 at fc = 3 Hz (strongly
    nonlinear: assumption 2 broken over a wide band)."""
    out = []
    for name, loop, gammas in (
        ("serial", loop_serial, (0.0, 0.5)),
        ("parallel", loop_parallel, (-0.3, 0.0, 0.5)),
    ):
        th = np.array([np.r_[linear, g, 50.0] for g in gammas])
        th, _ = tune_fc(loop, th, f_skip_hz)
        out += [
            (f"{name} gamma={g:g} fc={row[-1]:.1f}Hz", loop, row)
            for g, row in zip(gammas, th, strict=True)
        ]
    out.append(("parallel gamma=0 fc=3Hz", loop_parallel, np.r_[linear, 0.0, 3.0]))
    return out


def main(argv: list[str] | None = None) -> None:
    from hal.backends.sim import SimAxis, to_description
    from optimizer.frf_data import Frd
    from sim_backend.experiment import run_motion  # the HAL has move profiles only
    from sim_backend.trajectory import TaskSignals

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--machines", nargs="+", default=["wb-ref", "wb-001"])
    ap.add_argument("--f-skip", type=float, default=30.0, help="f_skip of the fc bisection (Hz)")
    ap.add_argument("--n-freq", type=int, default=24)
    args = ap.parse_args(argv)
    f_val = np.geomspace(5.0, 600.0, args.n_freq)
    f_frf = np.geomspace(0.5, 4900.0, 1500)
    pooled: list[PredictionComparison] = []
    for machine in args.machines:
        axis = SimAxis(machine)
        axis.configure()
        stage = axis.stage
        plant = Frd(f_frf, stage.true_frf(f_frf))
        loops = {s: GfbiLoop(GfbiFamily(stage.fs, s), plant, f_val) for s in ("serial", "parallel")}

        def simulate(ctrl: ControllerMsg, r: np.ndarray, _stage=stage) -> np.ndarray:
            z = np.zeros_like(r)
            sig = TaskSignals(_stage.fs, r, z, z, z, z)
            res = run_motion(_stage, to_description(ctrl), sig, noise=False, nonlinear=False)
            return res.e

        lin = reference_linear(stage.moving_mass_kg)
        for label, loop, th in study_controllers(
            loops["serial"], loops["parallel"], lin, args.f_skip
        ):
            cmp = compare(loop, th[None, :], simulate)
            pooled.append(cmp)
            row = {"machine": machine, "controller": label, **cmp.summary()}
            print(json.dumps(row), flush=True)
    fields = ("predicted", "measured", "resets_predicted", "resets_measured")
    every = PredictionComparison(
        f_val, *(np.concatenate([getattr(c, k) for c in pooled]) for k in fields)
    )
    print(json.dumps({"machine": "all", "controller": "all", **every.summary()}))


if __name__ == "__main__":
    main()
