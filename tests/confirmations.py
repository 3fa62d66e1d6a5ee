"""What the confirmation (issue 18) adds to a job tuner's experiments, read from a result."""

from __future__ import annotations

from typing import Any

from optimizer.tuning.esc import CONFIRM

#: experiments the search leaves for the confirmation when the budget allows (a fifth at most)
RESERVE = CONFIRM["confirm_top"] * CONFIRM["confirm_repeats"]


def repeats(confirmations: list[dict[str, Any]]) -> int:
    """The confirmation's experiments: every measurement of a confirmed controller after its
    first (``tuner.confirmations`` of a result, each with its ``settling_ms``)."""
    return sum(len(c["settling_ms"]) - 1 for c in confirmations)
