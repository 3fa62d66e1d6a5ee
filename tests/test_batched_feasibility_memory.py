"""estimate_search_box and the FBA baseline check their random candidates in batches: the same
answer as one vectorised check of all of them, at a fraction of the memory (the 16384- and
8192-candidate checks of a job held ~660 MB and ~330 MB of (candidates x frequencies) complex
arrays at once)."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from optimizer.baselines.fba import _score
from optimizer.families.pid import WIDE_LOWER, WIDE_UPPER, PidFamily
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.settling_tuner import estimate_search_box
from services.bench.optimizer import bench_plant

N = 2048


def _box(batch: int) -> tuple[tuple[np.ndarray, np.ndarray], int]:
    """The box and the peak traced memory (bytes) of the estimate."""
    plant = bench_plant()

    def factory(lo: np.ndarray, hi: np.ndarray) -> PidFamily:
        return PidFamily(10_000.0, lower=lo, upper=hi)

    tracemalloc.start()
    try:
        box = estimate_search_box(factory, WIDE_LOWER, WIDE_UPPER, plant, n_samples=N, batch=batch)
        return box, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_batched_box_equals_the_one_shot_box_with_far_less_memory():
    (lo_all, hi_all), peak_all = _box(batch=N)
    (lo, hi), peak = _box(batch=256)
    np.testing.assert_array_equal(lo, lo_all)
    np.testing.assert_array_equal(hi, hi_all)
    assert np.all(lo < hi)
    # memory scales with the batch, not with n_samples (8x fewer candidates per call)
    assert peak < peak_all / 3, (peak, peak_all)


def test_batch_must_be_positive():
    with pytest.raises(ValueError, match="batch"):
        estimate_search_box(
            lambda a, b: PidFamily(10_000.0, lower=a, upper=b), WIDE_LOWER, WIDE_UPPER,
            bench_plant(), n_samples=8, batch=0,
        )  # fmt: skip


def test_fba_scores_in_batches_equal_one_batch_with_far_less_memory():
    fam = PidFamily(10_000.0, lower=WIDE_LOWER, upper=WIDE_UPPER)
    rng = np.random.default_rng(1)
    theta = fam.from_unit(rng.random((N, fam.dim)))
    plant, spec = bench_plant(), FeasibilitySpec()
    peaks = []
    scores = []
    for batch in (N, 256):
        tracemalloc.start()
        scores.append(_score(fam, plant, spec, theta, batch=batch))
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    np.testing.assert_array_equal(scores[1], scores[0])
    assert np.isfinite(scores[0]).any() and np.isinf(scores[0]).any()
    assert peaks[1] < peaks[0] / 3, peaks
