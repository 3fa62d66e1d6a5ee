"""PNG plots of a finished job, drawn from its MCAP log and result (matplotlib, Agg backend).

- ``errors.png``: the error ``e`` (um) of each controller's validation experiment over time (ms),
  the bound ``±e_b`` and each move's settling instant ``t_m + t_s``;
- ``tuning.png``: the ``tau`` bisection (interval and tested ``tau`` per step, samples) and the
  best ``J`` (um) of the inner DIRECT runs over the experiment count, with ``e_b``;
- ``loop.png``: Nyquist of ``L = P C`` around ``-1`` with the modulus-margin circle, and ``|S|``
  (dB) over frequency (Hz) with the bound, on the measured FRF.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from optimizer import metrics  # noqa: E402
from optimizer.drive_response import controller_response  # noqa: E402
from services.mcap_log import LogContents, read_log  # noqa: E402

__all__ = ["write_plots", "plot_errors", "plot_tuning", "plot_loop"]

COLORS = {"ESC": "tab:blue", "FBA": "tab:orange", "LS": "tab:green"}


def _validation(log: LogContents, result: dict[str, Any]) -> dict[str, Any]:
    by_id = {x.request.experiment_id: x for x in log.experiments}
    out = {}
    for name, c in result.get("controllers", {}).items():
        x = by_id.get(c.get("validation_id") or "")
        if x is not None and x.result.status == "ok" and x.result.e.size:
            out[name] = x
    return out


def plot_errors(log: LogContents, result: dict[str, Any], path: Path) -> Path:
    """Error traces with ``±e_b`` and the settling instants; see the module docstring."""
    e_b = float(result["e_b_m"])
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for name, x in _validation(log, result).items():
        res = x.result
        t_ms = 1e3 * np.arange(res.e.size) / res.fs_hz
        ax.plot(t_ms, 1e6 * res.e, lw=0.8, color=COLORS.get(name), label=name)
        ts = metrics.settling_times(res.e, res.fs_hz, res.segments, e_b)
        for seg, t in zip(res.segments, ts, strict=True):
            ax.axvline(1e3 * (seg[1] / res.fs_hz + t), color=COLORS.get(name), ls=":", lw=1.0)
    ax.axhline(1e6 * e_b, color="k", lw=0.8, ls="--", label="±e_b")
    ax.axhline(-1e6 * e_b, color="k", lw=0.8, ls="--")
    ax.set_ylim(-12e6 * e_b, 12e6 * e_b)
    ax.set_xlabel("time (ms)")
    ax.set_ylabel("error e (um)")
    ax.set_title("Validation experiments: error, bound and settling instants (dotted)")
    ax.legend(loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_tuning(log: LogContents, result: dict[str, Any], path: Path) -> Path:
    """The tau bisection and the best J over experiments."""
    hist = result.get("tuner", {}).get("history", [])
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    if hist:
        steps = np.arange(1, len(hist) + 1)
        a1.fill_between(
            steps, [h["tau_lo"] for h in hist], [h["tau_hi"] for h in hist], step="mid",
            alpha=0.25, label="[tau_lo, tau_hi]",
        )  # fmt: skip
        ok = np.array([bool(h["reached"]) for h in hist])
        tau = np.array([h["tau"] for h in hist])
        a1.plot(steps[ok], tau[ok], "o", color="tab:green", label="J* <= e_b")
        a1.plot(steps[~ok], tau[~ok], "x", color="tab:red", label="J* > e_b")
    a1.set_xlabel("bisection step")
    a1.set_ylabel("tau (samples after t_m)")
    a1.set_title("tau bisection")
    a1.legend()
    a1.grid(alpha=0.3)
    its = [it for it in log.iterations if np.isfinite(it.best_j_m)]
    if its:
        n = [it.counts.get("experiments", 0) for it in its]
        a2.semilogy(n, [1e6 * it.best_j_m for it in its], ".-", lw=0.8, ms=3, label="J* (inner)")
    a2.axhline(1e6 * float(result["e_b_m"]), color="k", ls="--", lw=0.8, label="e_b")
    a2.set_xlabel("experiments")
    a2.set_ylabel("best J (um)")
    a2.set_title("J* of the DIRECT runs over experiments")
    a2.legend()
    a2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_loop(
    log: LogContents, result: dict[str, Any], path: Path, modulus_margin_db: float = 6.02
) -> Path:
    """Nyquist of L and |S| with the bound, per controller, on the logged FRF."""
    frf = log.frf
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5))
    if frf is not None:
        f = frf.result.frequencies_hz
        p = frf.result.response
        for name, x in _validation(log, result).items():
            # the sections the drive ran (a HIGS through its describing function)
            loop = p * controller_response(x.request.controller, f)[0]
            a1.plot(loop.real, loop.imag, lw=0.9, color=COLORS.get(name), label=name)
            a2.semilogx(f, 20 * np.log10(np.abs(1.0 / (1.0 + loop))), color=COLORS.get(name),
                        label=name)  # fmt: skip
    radius = 10 ** (-modulus_margin_db / 20)
    phi = np.linspace(0, 2 * np.pi, 200)
    a1.plot(-1 + radius * np.cos(phi), radius * np.sin(phi), "k--", lw=0.8, label="|S| bound")
    a1.plot([-1], [0], "k+", ms=10)
    a1.set_xlim(-3, 1.5)
    a1.set_ylim(-2.5, 2.0)
    a1.set_aspect("equal")
    a1.set_xlabel("Re L")
    a1.set_ylabel("Im L")
    a1.set_title("Nyquist of L = P C (measured P)")
    a1.legend(loc="lower right")
    a1.grid(alpha=0.3)
    a2.axhline(modulus_margin_db, color="k", ls="--", lw=0.8, label="bound")
    a2.set_xlabel("frequency (Hz)")
    a2.set_ylabel("|S| (dB)")
    a2.set_title("Sensitivity")
    a2.legend()
    a2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_plots(
    log_path: str | Path, result: dict[str, Any], out_dir: str | Path | None = None,
    modulus_margin_db: float = 6.02,
) -> list[Path]:  # fmt: skip
    """All plots of a job into ``out_dir`` (default: next to the log); their paths."""
    log = read_log(log_path)
    out = Path(out_dir) if out_dir is not None else Path(log_path).parent
    out.mkdir(parents=True, exist_ok=True)
    return [
        plot_errors(log, result, out / "errors.png"),
        plot_tuning(log, result, out / "tuning.png"),
        plot_loop(log, result, out / "loop.png", modulus_margin_db),
    ]
