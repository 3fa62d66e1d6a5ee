"""Job specs the process tests share: short windows and a given PID box, so a job reaches its
ESC experiments in seconds (no random box estimate)."""

from __future__ import annotations

from typing import Any

# a box around the feasible PID set of the wb stages
PID_LOWER = [5.7e3, 1e3, 34.7, 100.0]
PID_UPPER = [2.0e6, 3.3e8, 2866.0, 4500.0]


def fast_job(machine: str, n: int, endpoint: str | None = None, **extra: Any) -> dict[str, Any]:
    """``n`` ESC experiments (all in one tau) on ``machine``, no baselines, 15 ms window."""
    axis = {"machine": machine} if endpoint is None else {"machine": machine, "endpoint": endpoint}
    return {
        "axis": axis,
        "controller": {"search": "pid", "lower": PID_LOWER, "upper": PID_UPPER},
        "task": {"dwell_s": 0.015, "validation_dwell_s": 0.03},
        "baselines": [],
        "budget": {"max_experiments": n, "max_experiments_per_tau": n},
        **extra,
    }
