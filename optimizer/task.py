"""The reference task every tuning runs on: a point-to-point move forward and back (DESIGN.md §4),
and the seed offset of the validation experiments."""

from __future__ import annotations

from hal.messages import MoveMsg, TrajectoryMsg

__all__ = ["forward_back_moves", "VALIDATION_SEED_OFFSET"]

#: validation experiments draw their own noise, apart from every tuning experiment's seed
VALIDATION_SEED_OFFSET = 10**6


def forward_back_moves(distance_m: float, move_time_s: float, dwell_s: float) -> TrajectoryMsg:
    """Forward by ``distance_m`` (m) and back, each move ``move_time_s`` (s) then ``dwell_s``
    (s) at rest."""
    mv = {"move_time_s": move_time_s, "dwell_s": dwell_s}
    return TrajectoryMsg(
        moves=[MoveMsg(distance_m=distance_m, **mv), MoveMsg(distance_m=-distance_m, **mv)]
    )
