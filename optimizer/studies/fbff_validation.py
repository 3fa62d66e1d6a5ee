"""Seed 004 on the simulated population: the 12-move comparison (issue 12).

Per machine: the FRF measured through the HAL sim backend as a job measures it, then
:class:`optimizer.fbff.pipeline.FbffPipeline` — (a) linear feedback + rigid-body feedforward and
(b) CgLp reset feedback + rigid-body with 2nd-order filter feedforward, both f1-maximised, and
their sequential counterparts — and the 12 moves of each on the axis. Prints one JSON row per
machine and writes seed Figs. 3-7 as PNGs (``--plots DIR``)::

    .venv/bin/python -m optimizer.studies.fbff_validation --machines wb-ref wb-001 wb-002 \
        wb-003 wb-004 --plots runs/fbff
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from optimizer.fbff.pipeline import LINEAR, RESET, FbffConfig, FbffPipeline
from optimizer.frf_data import Frd
from optimizer.identification import estimate_mass, identification_request

__all__ = ["run_machine", "goal_summary", "write_figures"]


def goal_summary(reduction: list[float]) -> dict[str, Any]:
    """The issue's goals on one machine's RMS reductions (percent per move)."""
    r = np.asarray(reduction, float)
    return {
        "moves_lower": int(np.sum(r > 0)),
        "best_reduction_pct": round(float(np.max(r)), 2),
        "median_reduction_pct": round(float(np.median(r)), 2),
        "goal_wb_ref": bool(np.sum(r > 0) >= 10 and np.max(r) >= 30 and np.median(r) >= 15),
    }


def run_machine(machine: str, cfg: FbffConfig, plots: Path | None = None) -> dict[str, Any]:
    """The comparison on one simulated machine (in-process axis behind the HAL guard)."""
    from hal.backends.sim import SimAxis
    from optimizer.experiment_client import AxisClient

    t0 = time.perf_counter()
    axis = SimAxis(machine)
    axis.configure()
    axis.activate()
    try:
        client = AxisClient(axis)
        fs = client.info().fs_hz
        req = identification_request(f"{machine}-frf", fs, 10.0, 4000.0, 300, 40.0, cfg.seed)
        res = client.measure_frf(req)
        if res.status != "ok":
            raise RuntimeError(f"FRF {res.status}: {res.reason}")
        plant = Frd(res.frequencies_hz, res.response, res.variance)
        mass = estimate_mass(plant, (40.0, 200.0))
        pipe = FbffPipeline(client, plant, fs, mass, cfg, f"study-{machine}")
        out = pipe.report()
        objects = pipe.objects()
    finally:
        axis.shutdown()
    if plots is not None:
        out["plots"] = [str(p) for p in write_figures(plots / machine, plant, fs, objects)]
    if out["rms_reduction_per_move"] is not None:
        out["goals"] = goal_summary(out["rms_reduction_per_move"])
    out["machine"] = machine
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out


def write_figures(out_dir: Path, plant: Frd, fs: float, objects: dict[str, Any]) -> list[Path]:
    """Seed Figs. 3-7: FRF with both feedforward fits, ``|S_fb|``, ``|S_fb&ff|`` with the
    bound, the 12 errors, RMS per move as bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fits = objects["fits"]
    pa, pb = objects["problems"]
    _, sim_a, _, sim_b = objects["designs"]
    res_a, res_b = objects["results"]
    f = plant.frequencies_hz
    paths: list[Path] = []

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    ax1.loglog(f, np.abs(plant.response), "C0", label="plant FRF P")
    for fit, style in ((fits.rigid, "k--"), (fits.filtered, "r--")):
        inv = 1.0 / fit.response(f, fs)
        ax1.loglog(f, np.abs(inv), style, label=f"1 / C_ff: {fit.name}")
        ax2.semilogx(f, np.angle(inv * np.exp(0j), deg=True), style)
    ax2.semilogx(f, np.angle(plant.response, deg=True), "C0")
    ax1.set_ylabel("|P| (m/N)"), ax2.set_ylabel("phase (deg)"), ax2.set_xlabel("f (Hz)")
    ax1.legend(fontsize=8), fig.suptitle("Fig. 3: FRF and the feedforward fits (inverse)")
    paths.append(_save(fig, out_dir / "fig3_ff_fits.png"))

    fig, ax = plt.subplots(figsize=(8, 4))
    for prob, d, c, lab in ((pa, sim_a, "C0", LINEAR), (pb, sim_b, "C3", RESET)):
        th = d.theta[None, :]
        ax.semilogx(
            prob.loop.f_hz, 20 * np.log10(np.abs(prob.loop.s_sidf(th)[0])), c, label=f"{lab} (SIDF)"
        )
        if prob.family.reset:
            ax.semilogx(prob.loop.f_hz, 20 * np.log10(prob.loop.s_pseudo(th)[0]), c + ":",
                        label=f"{lab} (pseudo-sensitivity, HOSIDFs)")  # fmt: skip
    ax.axhline(pa.s_max_db, color="k", ls="--", label="W_fb")
    ax.set_xlabel("f (Hz)"), ax.set_ylabel("|S_fb| (dB)"), ax.legend(fontsize=8)
    ax.set_title("Fig. 4: |S_fb| (feedback only)")
    paths.append(_save(fig, out_dir / "fig4_s_fb.png"))

    fig, ax = plt.subplots(figsize=(8, 4))
    for prob, d, c, lab in ((pa, sim_a, "C0", LINEAR), (pb, sim_b, "C3", RESET)):
        ev = prob.evaluate(np.r_[d.theta, d.x_ff][None, :])
        ff = prob.loop.f_hz
        ax.semilogx(ff, 20 * np.log10(ev["s_ff"][0]), c, label=f"{lab}, f1 = {d.f1_hz:.0f} Hz")
        ax.semilogx(ff, 20 * np.log10(prob.bound.w(ff, d.f1_hz)), c + "--", lw=0.8,
                    label=f"W_fb&ff(f, {d.f1_hz:.0f} Hz)")  # fmt: skip
    ax.set_xlabel("f (Hz)"), ax.set_ylabel("|S_fb&ff| (dB)"), ax.legend(fontsize=8)
    ax.set_title("Fig. 5: |S_fb&ff| with the bound at each design's f1")
    paths.append(_save(fig, out_dir / "fig5_s_fbff.png"))

    fig, ax = plt.subplots(figsize=(10, 4))
    t = np.arange(res_a.e.size) / fs
    ax.plot(t, res_a.e * 1e6, "C0", lw=0.7, label=LINEAR)
    ax.plot(t, res_b.e * 1e6, "C3", lw=0.7, label=RESET)
    r = res_a.r - res_a.r.min()
    ax.plot(t, r / max(r.max(), 1e-12) * np.max(np.abs(res_a.e)) * 1e6, "k", lw=0.8,
            label="reference (scaled)")  # fmt: skip
    ax.set_xlabel("t (s)"), ax.set_ylabel("e (µm)"), ax.legend(fontsize=8)
    ax.set_title("Fig. 6: errors over the 12 moves")
    paths.append(_save(fig, out_dir / "fig6_errors.png"))

    fig, ax = plt.subplots(figsize=(8, 4))
    from optimizer.fbff.moves import rms_per_move

    ra, rb = rms_per_move(res_a.e, res_a.segments), rms_per_move(res_b.e, res_b.segments)
    k = np.arange(1, ra.size + 1)
    ax.bar(k - 0.2, ra * 1e9, 0.4, color="C0", label=LINEAR)
    ax.bar(k + 0.2, rb * 1e9, 0.4, color="C3", label=RESET)
    ax.set_xlabel("move"), ax.set_ylabel("RMS error (nm)"), ax.set_xticks(k), ax.legend()
    ax.set_title("Fig. 7: RMS error per move")
    paths.append(_save(fig, out_dir / "fig7_rms.png"))
    return paths


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--machines", nargs="+", default=["wb-ref"])
    ap.add_argument("--plots", type=Path, default=None, help="directory for the PNG figures")
    ap.add_argument("--sensitivity", choices=["hosidf", "sidf"], default="hosidf")
    ap.add_argument("--maxiter", type=int, default=FbffConfig.maxiter)
    ap.add_argument("--popsize", type=int, default=FbffConfig.popsize)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--refine", type=int, default=0, help="feedforward refinement experiments")
    ap.add_argument("--dwell", type=float, default=FbffConfig.dwell_s, help="dwell per move (s)")
    ap.add_argument("--max-accel", type=float, default=FbffConfig.max_accel_m_s2,
                    help="peak acceleration of the longest moves (m/s^2)")  # fmt: skip
    args = ap.parse_args(argv)
    cfg = FbffConfig(sensitivity=args.sensitivity, maxiter=args.maxiter, popsize=args.popsize,
                     seed=args.seed, refine_experiments=args.refine, dwell_s=args.dwell,
                     max_accel_m_s2=args.max_accel)  # fmt: skip
    for m in args.machines:
        print(json.dumps(run_machine(m, cfg, args.plots)), flush=True)


if __name__ == "__main__":
    main()
