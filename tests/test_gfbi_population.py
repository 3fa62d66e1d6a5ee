"""The GFBI population study's validations (issue 11): use case 2's settling time in the 200 ms
validation window and on the job task's own 100 ms dwell, each the worst of the moves' settling
times of its own experiment on the simulated wb-ref axis."""

from __future__ import annotations

import numpy as np
import pytest

from optimizer import metrics
from optimizer.studies import gfbi_population as gp


@pytest.fixture(scope="module")
def reference():
    """wb-ref's axis and context, and the GFA's reference linear controller on it."""
    from optimizer.families.industrial import IndustrialFamily
    from optimizer.gfa import reference_linear
    from optimizer.tuning.gfbi import GfbiSpec

    axis, ctx = gp._context("wb-ref", 0)
    fam = IndustrialFamily(ctx.fs, 2)
    th = reference_linear(ctx.mass_kg, GfbiSpec().reference_bandwidth_hz, 0.1)
    return axis, ctx, fam.to_description(th)


def test_use_case_2_is_validated_in_the_window_and_on_the_task_dwell(reference):
    axis, ctx, ctrl = reference
    window = gp._validate(axis, ctx, "t-window", ctrl, 0)
    task = gp._validate_task(axis, ctx, "t", ctrl, 0)
    for dwell, eid, got in ((0.2, "t-window", window["worst_settling_ms"]),
                            (0.1, "t-task", task["task_settling_ms"])):  # fmt: skip
        res = gp._run(axis, ctx, f"{eid}-again", ctrl, 0, dwell)
        assert [m.dwell_s for m in gp._trajectory(dwell).moves] == [dwell, dwell]
        per_move = metrics.settling_times(res.e, ctx.fs, res.segments, gp.E_B_M)
        assert got == pytest.approx(1e3 * float(np.max(per_move)), abs=1e-3)
    # the last one is the task-dwell run again (the same noise seed)
    unsettled = metrics.unsettled_moves(res.e, res.segments, gp.E_B_M)
    assert task["task_censored"] == bool(unsettled.size)


def test_the_summary_has_the_task_dwell_medians():
    rows = []
    for serial, parallel in ((10.0, 5.0), (20.0, -5.0), (None, 1.0)):
        uc = {name: {"gfa_feasible": True} for name in gp.CONTROLLERS}
        uc.update(reduction_serial=1.0, reduction_parallel=2.0,
                  reduction_task_settling_ms_serial=serial,
                  reduction_task_settling_ms_parallel=parallel)  # fmt: skip
        rows.append({"vibration": uc, "settling": uc})
    other = gp.summarise(rows)["settling"]["other_medians"]
    assert other["reduction_task_settling_ms_serial"] == 15.0  # None left out
    assert other["reduction_task_settling_ms_parallel"] == 1.0
