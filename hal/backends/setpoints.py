"""Trajectory message -> sampled setpoints (r, v, a, j, s) at the axis rate.

Both backends need the sampled reference: the sim stage runs it, a real drive receives it through
``upload_trajectory``. The polynomial / snap-limited profiles are :mod:`sim_backend.trajectory`'s.
"""

from __future__ import annotations

import numpy as np

from hal.messages import TrajectoryMsg
from hal.safety import Rejected
from sim_backend.trajectory import Move, Task, TaskSignals, TrajectoryError, build_task


def to_task(traj: TrajectoryMsg) -> Task:
    moves = tuple(Move(m.distance_m, m.move_time_s, m.dwell_s, m.profile) for m in traj.moves)
    return Task(moves, start_m=traj.start_m, lead_in_s=traj.lead_in_s)


def sample(
    traj: TrajectoryMsg,
    fs_hz: float,
    stroke_m: tuple[float, float],
    max_accel_m_s2: float | None = None,
) -> TaskSignals:
    """One repetition sampled at ``fs_hz``; :class:`Rejected` names ``trajectory.<field>``."""
    try:
        return build_task(to_task(traj), fs_hz, stroke_m, max_accel_m_s2)
    except TrajectoryError as exc:
        raise Rejected(f"trajectory.{exc.field}", exc.reason) from None


def repeat(signals: TaskSignals, repetitions: int) -> TaskSignals:
    """``repetitions`` copies back to back, segments shifted (what ``run_motion`` does inside)."""
    ders = np.tile(signals.derivatives(), (1, repetitions))
    offsets = (np.arange(repetitions) * signals.n)[:, None, None]
    segments = (signals.segments[None, :, :] + offsets).reshape(-1, 3)
    return TaskSignals(signals.fs, *ders, segments=segments)
