"""The task's dwell against the validation's on the in-process simulated wb-004: a controller
that leaves a slow tail below the bound hands it to the next move (the README's issue-18
section, session 12)."""

from __future__ import annotations

import numpy as np
import pytest

from optimizer.studies.dwell_carryover import settling_per_move
from optimizer.studies.tuning_problem import build_problem

# two ESC results of wb-004 seed 1's problem (pid search coordinates): one with a tail, one without
_TAIL = np.array([163.264, 0.353, 0.698, 15.988])
_PLAIN = np.array([155.446, 0.524, 0.506, 5.905])


def test_the_back_move_inherits_a_slow_tail_only_after_the_short_dwell():
    problem = build_problem("wb-004", 1, max_experiments=10)
    tail = settling_per_move(problem, _TAIL, (0.1, 0.2), "tail")
    plain = settling_per_move(problem, _PLAIN, (0.1, 0.2), "plain")
    # the forward move starts from rest: the same samples, the same settling in both windows
    assert tail[0.1][0] == tail[0.2][0] and plain[0.1][0] == plain[0.2][0]
    # after 100 ms of rest the back move settles > 40 % later than after 200 ms (24.2 / 15.4 ms)
    assert tail[0.1][1] > 1.4 * tail[0.2][1]
    assert tail[0.2][1] == pytest.approx(tail[0.2][0], rel=0.01)
    # without a tail the rest makes no difference, and the 100 ms task ranks the two equal
    assert plain[0.1][1] == pytest.approx(plain[0.2][1], rel=0.01)
    assert max(tail[0.1]) == pytest.approx(max(plain[0.1]), rel=0.05)
    assert max(tail[0.2]) < 0.7 * max(plain[0.2])
