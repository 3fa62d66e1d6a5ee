"""The fleet report: per machine the validated worst-case settling time (ms) of the individually
tuned controller (``ESC``), the common designs (``common``: machine in the loop; ``common-frf``:
FRF only) and the job's FBA; the fleet's worst and median of each; and ``fleet.png`` (one bar
group per machine, the medians as lines; a panel for each validation).

A controller that did not settle within the validation window counts as not settled (None in
the table, and as worse than any settled one in the worst / median: the median of a fleet
where most machines did not settle is "not settled" too).

The same again on the task's own dwell (``task_settling_ms``, ``task_summary``,
``median_reduction_individual_vs_common_task``; a job's ``task_settling_ms``): after the task's
shorter rest a loop's slow tail carries into the next move (README, the dwell carry-over).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from services.jobs.result import tuned_name

__all__ = ["fleet_report", "DESIGNS", "individual_times"]

DESIGNS = ("ESC", "common", "common-frf", "FBA")


#: the two validations: (settling-time key, censored key) of a job's result's controller
WINDOW = ("worst_settling_ms", "censored")
TASK = ("task_settling_ms", "task_censored")


def individual_times(
    result: dict[str, Any] | None, keys: tuple[str, str] = WINDOW
) -> dict[str, float | None]:
    """``ESC`` (the job's tuned controller: its result's ``tuned``, or listed first in a result
    from before that field) and ``FBA`` (the first baseline whose name starts with FBA) of one
    job's result, in ms, of the validation ``keys`` (:data:`WINDOW` or :data:`TASK`)."""
    controllers = (result or {}).get("controllers") or {}
    out: dict[str, float | None] = {"ESC": None, "FBA": None}
    tuned = tuned_name(result)
    if tuned is not None:
        out["ESC"] = _settled(controllers.get(tuned) or {}, keys)
        fba = next((n for n in controllers if n != tuned and n.upper().startswith("FBA")), None)
        if fba is not None:
            out["FBA"] = _settled(controllers[fba], keys)
    return out


def _settled(c: dict[str, Any], keys: tuple[str, str]) -> float | None:
    ms, censored = keys
    return None if c.get(censored, False) else c.get(ms)


def _stats(values: list[float | None]) -> dict[str, float | None]:
    """Worst and median (ms) with not settled as +inf; None where that is the answer."""
    if not values:
        return {"worst_ms": None, "median_ms": None, "settled": 0}
    x = np.array([math.inf if v is None else v for v in values], float)

    def fin(v: float) -> float | None:
        return round(float(v), 3) if math.isfinite(v) else None

    return {"worst_ms": fin(x.max()), "median_ms": fin(np.median(x)),
            "settled": int(np.isfinite(x).sum())}  # fmt: skip


def fleet_report(
    fleet_id: str, jobs: list[Any], common: dict[str, dict[str, float | None]],
    info: dict[str, Any], run_dir: Path, common_task: dict[str, dict[str, float | None]],
) -> dict[str, Any]:  # fmt: skip
    """The report (module docstring); ``common`` maps a common design to its per-machine
    times in the validation window, ``common_task`` on the task's dwell, ``info`` what the
    common design did (theta, subset, log)."""
    machines: dict[str, dict[str, Any]] = {}
    for j in jobs:
        m = (j.spec.get("axis") or {}).get("machine", j.id)
        entry: dict[str, Any] = {"job_id": j.id, "state": j.state}
        for field, keys, designs_ in (("worst_settling_ms", WINDOW, common),
                                      ("task_settling_ms", TASK, common_task)):  # fmt: skip
            times = individual_times(j.result, keys) if j.state == "done" else {}
            times = {"ESC": times.get("ESC"), "FBA": times.get("FBA")}
            for name, per in designs_.items():
                times[name] = per.get(m)
            entry[field] = times
        machines[m] = entry
    designs = [d for d in DESIGNS if d in ("ESC", "FBA") or d in common]
    summary, reduction = _summary(machines, designs, "worst_settling_ms")
    task_summary, task_reduction = _summary(machines, designs, "task_settling_ms")
    run_dir.mkdir(parents=True, exist_ok=True)
    png = _plot(machines, designs, {"worst_settling_ms": summary, "task_settling_ms": task_summary},
                run_dir / "fleet.png")  # fmt: skip
    return {
        "fleet_id": fleet_id, "machines": machines, "summary": summary,
        "median_reduction_individual_vs_common": reduction, "task_summary": task_summary,
        "median_reduction_individual_vs_common_task": task_reduction, "common_design": info,
        "plot": str(png),
    }  # fmt: skip


def _summary(
    machines: dict[str, dict[str, Any]], designs: list[str], field: str
) -> tuple[dict[str, Any], float | None]:
    """Worst / median per design of the machines' ``field`` and the individual ESC's median
    reduction (%) against the common design's."""
    summary = {d: _stats([v[field].get(d) for v in machines.values()]) for d in designs}
    esc, com = summary["ESC"]["median_ms"], summary.get("common", {}).get("median_ms")
    reduction = None if esc is None or com is None or com <= 0 else round(100 * (1 - esc / com), 1)
    return summary, reduction


#: the plot's panels: a machine entry's field and its axis label
_PANELS = {
    "worst_settling_ms": "validation window: worst-case settling time (ms)",
    "task_settling_ms": "task's dwell: worst-case settling time (ms)",
}


def _plot(
    machines: dict[str, dict[str, Any]], designs: list[str], summaries: dict[str, Any],
    path: Path,
) -> Path:  # fmt: skip
    """One panel per validation (``summaries``: field -> its summary), bars per machine."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(machines)
    x = np.arange(len(names))
    width = 0.8 / len(designs)
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(max(6.0, 0.6 * len(names) + 2), 7.0))
    for ax, (field, label) in zip(axes, _PANELS.items(), strict=True):
        top = max([v for m in machines.values() for v in m[field].values()
                   if v is not None] or [1.0])  # fmt: skip
        for i, d in enumerate(designs):
            vals = [machines[n][field].get(d) for n in names]
            h = [top * 1.05 if v is None else v for v in vals]
            bars = ax.bar(x + (i - (len(designs) - 1) / 2) * width, h, width, label=d)
            for b, v in zip(bars, vals, strict=True):
                if v is None:  # not settled before its window ended
                    b.set_hatch("//")
                    b.set_alpha(0.4)
            med = summaries[field][d]["median_ms"]
            if med is not None:
                ax.axhline(med, color=bars[0].get_facecolor(), lw=1, ls="--")
        ax.set_ylabel(label, fontsize=8)
    axes[-1].set_xticks(x, names, rotation=45, ha="right")
    axes[0].set_title("individual ESC vs common vs FBA (dashed: medians; hatched: not settled)",
                      fontsize=9)  # fmt: skip
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
