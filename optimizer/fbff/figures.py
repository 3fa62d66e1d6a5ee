"""Seed 004's Figs. 3-7 as PNGs: the FRF with both feedforward fits (as inverses), ``|S_fb|``
(SIDF and pseudo-sensitivity), ``|S_fb&ff|`` with the bound at each design's ``f1``, the
errors of the 12 moves with the scaled reference, RMS per move as bars (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from optimizer.fbff.moves import rms_per_move
from optimizer.fbff.pipeline import LINEAR, RESET
from optimizer.frf_data import Frd

__all__ = ["write_figures"]


def write_figures(out_dir: Path, plant: Frd, fs: float, objects: dict[str, Any]) -> list[Path]:
    """Seed Figs. 3-7 into ``out_dir`` from ``objects`` (``fits``, ``problems`` (a, b),
    ``designs`` (seq a, sim a, seq b, sim b), ``results`` (a, b) of the 12 moves); their
    paths."""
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
        ax2.semilogx(f, np.degrees(np.unwrap(np.angle(inv))), style)
    ax2.semilogx(f, np.degrees(np.unwrap(np.angle(plant.response))), "C0")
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
