"""Checks shared by the fleet tests: the fleet report's common-design figures are the settling
times of the validation experiments logged in ``common.mcap``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from optimizer import metrics
from services.mcap_log import read_log


def check_common_times(machines: dict[str, Any], common_log: Path) -> int:
    """Each machine's ``common`` / ``common-frf`` worst settling time (ms; None = not settled)
    in the validation window and on the task's dwell equals the one of its logged validation
    trace at the job's default ``e_b`` (1 um), each trace of the dwell it names (200 / 100 ms,
    the job's defaults); returns how many validations were checked (four per machine)."""
    checked = 0
    for x in read_log(common_log).experiments:
        eid = x.request.experiment_id
        for field, kind, dwell in (
            ("worst_settling_ms", "val", 0.2),
            ("task_settling_ms", "task", 0.1),
        ):
            for design, tag in (("common", f"-{kind}-esc-"), ("common-frf", f"-{kind}-frf-")):
                if tag in eid:
                    m = eid.rsplit(tag, 1)[1]
                    assert all(mv.dwell_s == dwell for mv in x.request.trajectory.moves), eid
                    r = x.result
                    ts = metrics.worst_settling_time(r.e, r.fs_hz, r.segments, 1e-6)
                    unsettled = metrics.unsettled_moves(r.e, r.segments, 1e-6).size
                    want = None if unsettled else round(1e3 * ts, 3)
                    got = machines[m][field][design]
                    assert got == want or np.isclose(got, want), (m, field, design, got, want)
                    checked += 1
    assert checked == 4 * len(machines)
    return checked
