"""A job whose FRF grid is too coarse to certify any loop fails at its setup with an error that
names ``frf.lines`` and the step, for the families that estimate their box from the FRF
(:func:`estimate_search_box`: pid, higs) as for gfbi (``tests/test_gfbi_tuning.py``), not
with the box estimate's own complaint."""

from __future__ import annotations

import numpy as np
import pytest

from hal.backends.sim import SimAxis
from hal.frf import _log_bins
from optimizer.baselines.loop_shaping import SHAPE_LOWER, SHAPE_UPPER, LoopShapePidFamily
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd
from optimizer.settling_tuner import estimate_search_box
from optimizer.tuning import registry
from optimizer.tuning.method import TuningContext


def _context(lines: int) -> TuningContext:
    axis = SimAxis("wb-ref")
    axis.configure()
    f = _log_bins(10, 4000, lines).astype(float)
    plant = Frd(f, axis.stage.true_frf(f))
    return TuningContext(10_000.0, plant, 1.5, np.array([0, 0, 1.5, 0, 0.0]),
                         FeasibilitySpec(), 0)  # fmt: skip


def test_a_120_line_frf_fails_the_pid_setup_naming_frf_lines() -> None:
    # 120 log lines over 10-4000 Hz (what frf.lines = 120 measures): steps above 40 Hz exceed 5 %
    spec = registry.parse_controller({"family": "pid"})
    want = r"^frf\.lines: 116 lines over 10-4000 Hz .* is 6\.7 % of f, .* allows max\(5 % of f"
    with pytest.raises(ValueError, match=want):
        registry.tuning_for(spec).setup(_context(120))


def test_an_empty_box_on_a_fine_grid_names_the_box_and_the_count() -> None:
    # the peer: on the default grid a box with no feasible point is the box's fault
    ctx = _context(300)
    lo, hi = np.array(SHAPE_LOWER, float), np.array(SHAPE_UPPER, float)
    lo[0], hi[0] = 1_500.0, 2_000.0  # every crossover far above what the plant allows
    lo[3], hi[3] = 1.0, 2.0  # low-pass within fs/2
    with pytest.raises(ValueError, match=r"^wide_lower/wide_upper: 0 of 256 samples .* pass"):
        estimate_search_box(
            lambda a, b: LoopShapePidFamily(ctx.fs, ctx.mass_kg, lower=a, upper=b), lo, hi,
            ctx.plant, n_samples=256,
        )  # fmt: skip
