"""PNG plots of seed 002's figures for a job whose designs report describing-function curves
(the GFA designs' ``describing`` entry, :meth:`optimizer.gfa.GfaProblem.curves`).

- ``hosidf.png``: the open loop's SIDF and HOSIDFs ``|L_n|`` (dB) of each design over the input
  frequency (Hz), as seed 002 Fig. 5-14 (a linear design: ``|L|`` only);
- ``pseudo_sensitivity.png``: the designs' pseudo-sensitivity (``|S|`` for a linear one) with the
  reference linear controller's ``|S_lin|`` and the GFA's target bands shaded;
- ``stages.png``: the validation error (um) of every controller over the first move's time (ms)
  with the stages marked (tracking: the reference moving; settling + bonding: at rest, the RMS
  window of ``rmse_nm``) and ``+-e_b``.

Nothing here knows a family: a controller is drawn when its result entry carries the curves.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from services.mcap_log import read_log  # noqa: E402

__all__ = ["write_describing_plots", "plot_hosidf", "plot_pseudo_sensitivity", "plot_stages"]


def _curves(result: dict[str, Any]) -> dict[str, dict]:
    return {n: c["describing"] for n, c in result.get("controllers", {}).items()
            if isinstance(c.get("describing"), dict)}  # fmt: skip


def plot_hosidf(result: dict[str, Any], path: Path) -> Path:
    """Open-loop SIDF and HOSIDFs of every design (module docstring)."""
    curves = _curves(result)
    fig, axes = plt.subplots(1, len(curves), figsize=(5 * len(curves), 4), sharey=True,
                             squeeze=False)  # fmt: skip
    for ax, (name, c) in zip(axes[0], curves.items(), strict=True):
        f = np.asarray(c["f_hz"])
        for n, level in c["open_loop_db"].items():
            lab = "SIDF |L_1|" if n == "1" else f"HOSIDF |L_{n}|"
            y = np.array([np.nan if v is None else v for v in level], float)
            ax.semilogx(f, y, lw=1.4 if n == "1" else 0.9, label=lab)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(name)
        ax.set_xlabel("input frequency (Hz)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("open loop (dB)")
    fig.suptitle("Open loop: SIDF and HOSIDFs (seed 002 Fig. 5-14)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_pseudo_sensitivity(result: dict[str, Any], path: Path) -> Path:
    """Pseudo-sensitivity of every design vs the linear reference's sensitivity."""
    curves = _curves(result)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    first = next(iter(curves.values()))
    f = np.asarray(first["f_hz"])
    for lo, hi in first.get("bands_hz", ()):
        ax.axvspan(lo, hi, color="0.9", zorder=0)
    ax.semilogx(f, first["reference_sensitivity_db"], "k--", lw=1, label="|S_lin| (reference)")
    for name, c in curves.items():
        what = "S_inf" if len(c["open_loop_db"]) > 1 else "|S|"
        ax.semilogx(np.asarray(c["f_hz"]), c["sensitivity_db"], lw=1.2, label=f"{name}: {what}")
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("dB")
    ax.set_title("Pseudo-sensitivity vs linear sensitivity (target bands shaded)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_stages(log_path: Path, result: dict[str, Any], path: Path) -> Path:
    """Validation errors over the first move with the stages marked (module docstring)."""
    log = read_log(log_path)
    by_id = {x.request.experiment_id: x for x in log.experiments}
    e_b = float(result["e_b_m"])
    fig, ax = plt.subplots(figsize=(10, 4.5))
    seg = None
    for name, c in result.get("controllers", {}).items():
        x = by_id.get(c.get("validation_id") or "")
        if x is None or x.result.status != "ok" or not x.result.e.size:
            continue
        res = x.result
        seg = res.segments[0]
        t_ms = 1e3 * np.arange(seg[0], seg[2]) / res.fs_hz
        rms = c.get("rmse_nm")
        lab = name if rms is None else f"{name} (RMS at rest {rms / 1e3:.2f} um)"
        ax.plot(t_ms, 1e6 * res.e[seg[0] : seg[2]], lw=0.8, label=lab)
        fs = res.fs_hz
    if seg is not None:
        t0, t1, t2 = (1e3 * s / fs for s in seg)
        ax.axvspan(t0, t1, color="tab:red", alpha=0.08, label="tracking stage")
        ax.axvspan(t1, t2, color="tab:green", alpha=0.06, label="settling + bonding stages")
    ax.axhline(1e6 * e_b, color="k", lw=0.8, ls="--", label="±e_b")
    ax.axhline(-1e6 * e_b, color="k", lw=0.8, ls="--")
    ax.set_ylim(-12e6 * e_b, 12e6 * e_b)
    ax.set_xlabel("time (ms)")
    ax.set_ylabel("error e (um)")
    ax.set_title("Validation errors of the first move, stages marked (seed 002 Fig. 5-2)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_describing_plots(log_path: Path, result: dict[str, Any]) -> list[Path]:
    """The three plots next to the log when some design carries curves (else none)."""
    if not _curves(result):
        return []
    out = Path(log_path).parent
    return [
        plot_hosidf(result, out / "hosidf.png"),
        plot_pseudo_sensitivity(result, out / "pseudo_sensitivity.png"),
        plot_stages(Path(log_path), result, out / "stages.png"),
    ]
