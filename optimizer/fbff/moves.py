"""The 12-move validation task of seed 004 (§4): 6 distances forward and back, and its figures.

Moves use the snap-limited ``jerk_snap`` profile (so the jerk and snap gains of the
feedforward act); each move's time is the shortest that keeps the peak acceleration (``8 d /
t_m^2`` for this profile) at ``max_accel_m_s2``, at least ``min_move_time_s``, rounded up to
whole samples. The error is judged per move over its motion and dwell.
"""

from __future__ import annotations

import math

import numpy as np

from hal.messages import MoveMsg, TrajectoryMsg
from optimizer import metrics

__all__ = ["DEFAULT_DISTANCES_M", "twelve_moves", "rms_per_move", "settling_per_move"]

#: short to long, within the stroke of every population machine (+-40 mm)
DEFAULT_DISTANCES_M: tuple[float, ...] = (0.1e-3, 0.25e-3, 0.5e-3, 1e-3, 2e-3, 4e-3)

#: peak acceleration of the snap profile per unit distance and 1/t_m^2
_SNAP_PEAK_ACCEL = 8.0


def twelve_moves(
    distances_m: tuple[float, ...] = DEFAULT_DISTANCES_M,
    max_accel_m_s2: float = 120.0,
    dwell_s: float = 0.015,
    min_move_time_s: float = 0.004,
    fs: float = 10_000.0,
) -> TrajectoryMsg:
    """Each distance forward then back (``2 len(distances_m)`` moves), ``jerk_snap`` profile."""
    moves: list[MoveMsg] = []
    for d in distances_m:
        if not (math.isfinite(d) and d > 0):
            raise ValueError(f"distances_m: every distance must be > 0 m, got {d!r}")
        tm = max(min_move_time_s, math.sqrt(_SNAP_PEAK_ACCEL * d / max_accel_m_s2))
        tm = math.ceil(tm * fs - 1e-9) / fs
        for sign in (1.0, -1.0):
            moves.append(
                MoveMsg(distance_m=sign * d, move_time_s=tm, dwell_s=dwell_s, profile="jerk_snap")
            )
    return TrajectoryMsg(moves=moves)


def rms_per_move(e: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """RMS of the error (m) over each move's motion and dwell, ``(n_moves,)``; with
    repetitions the segments of every repetition are pooled per move."""
    e = np.asarray(e, float)
    seg = np.asarray(segments, np.int64)
    return np.array([np.sqrt(np.mean(e[a:c] ** 2)) for a, _, c in seg])


def settling_per_move(e: np.ndarray, fs: float, segments: np.ndarray, e_b: float) -> np.ndarray:
    """Settling time (s) of each move after its motion for the bound ``e_b`` (m); a move still
    outside the bound at the end of its dwell gets its dwell length
    (:func:`optimizer.metrics.settling_times`)."""
    return np.asarray(metrics.settling_times(e, fs, segments, e_b), float)
