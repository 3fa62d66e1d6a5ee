"""The fleet report's own logic on hand-made job results: which controller is the individual
one, censoring, the medians and reductions, and the plot's two panels."""

from __future__ import annotations

import struct
from pathlib import Path
from types import SimpleNamespace

from services.fleet.report import TASK, fleet_report, individual_times


def _result(esc: float | None, fba: float, task_esc: float, tuned: str | None = "CMA-ES") -> dict:
    c = {
        "FBA": {"worst_settling_ms": fba, "censored": False, "task_settling_ms": fba + 1.0,
                "task_censored": False},
        "CMA-ES": {"worst_settling_ms": esc, "censored": esc is None,
                   "task_settling_ms": task_esc, "task_censored": False},
    }  # fmt: skip
    return {"controllers": c, **({"tuned": tuned} if tuned else {})}


def test_the_individual_controller_is_the_results_tuned_one():
    r = _result(10.0, 20.0, 11.0)  # the tuned controller listed after the baseline
    assert individual_times(r) == {"ESC": 10.0, "FBA": 20.0}
    assert individual_times(r, TASK) == {"ESC": 11.0, "FBA": 21.0}
    # a result from before the field: the tuned one is listed first
    old = {"controllers": dict(reversed(list(r["controllers"].items())))}
    assert individual_times(old) == {"ESC": 10.0, "FBA": 20.0}
    assert individual_times(_result(None, 20.0, 11.0))["ESC"] is None  # censored


def test_report_medians_reductions_and_a_panel_per_validation(tmp_path: Path):
    jobs = [
        SimpleNamespace(
            id=f"j{i}",
            state="done",
            spec={"axis": {"machine": m}},
            result=_result(esc, 30.0, esc + 0.5),
        )  # fmt: skip
        for i, (m, esc) in enumerate([("wb-001", 10.0), ("wb-002", 12.0), ("wb-003", 20.0)])
    ]
    common = {"common": {"wb-001": 20.0, "wb-002": 24.0, "wb-003": None}}
    common_task = {"common": {"wb-001": 21.0, "wb-002": 25.0, "wb-003": 40.0}}
    rep = fleet_report("f", jobs, common, {}, tmp_path, common_task)
    assert rep["summary"]["ESC"] == {"worst_ms": 20.0, "median_ms": 12.0, "settled": 3}
    # not settled counts as worse than any settled figure
    assert rep["summary"]["common"] == {"worst_ms": None, "median_ms": 24.0, "settled": 2}
    assert rep["median_reduction_individual_vs_common"] == 50.0
    assert rep["task_summary"]["ESC"]["median_ms"] == 12.5
    assert rep["median_reduction_individual_vs_common_task"] == 50.0
    png = Path(rep["plot"]).read_bytes()
    width, height = struct.unpack(">II", png[16:24])  # the IHDR chunk
    assert png[:4] == b"\x89PNG" and height == 700 and width >= 600  # two panels, 7 in at 100 dpi
