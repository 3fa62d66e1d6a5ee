"""Optimiser numbers for ``settle bench``: FRF feasibility throughput and DIRECT overhead.

``measure()`` returns ``{"feasibility_checks_per_s": x, "direct_overhead_us_per_eval": y}``:
x = PID + low-pass candidates checked per second (Nyquist + modulus margin, vectorised batch of
``batch`` candidates) on an analytic ~400-point log FRF 5 Hz..4 kHz of a 1.5 kg mass with a
one-sample delay and a 1 kHz mode; y from
:func:`optimizer.studies.direct_comparison.measure_overhead_us_per_eval`.
"""

from __future__ import annotations

import time

import numpy as np

from optimizer.families.pid import PidFamily
from optimizer.feasibility.robustness import FeasibilitySpec, check_lti
from optimizer.frf_data import Frd
from optimizer.studies.direct_comparison import measure_overhead_us_per_eval

__all__ = ["measure", "bench_plant"]


def bench_plant(fs: float = 10_000.0, n_freq: int = 400) -> Frd:
    """Analytic plant FRF (m/N): mass line 1.5 kg, a 1 kHz mode (zeta 0.02), one-sample delay."""
    f = np.geomspace(5.0, 4000.0, n_freq)
    s = 2j * np.pi * f
    wm = 2 * np.pi * 1000.0
    p = 1.0 / (1.5 * s**2) * (1.0 + 0.15 * s**2 / (s**2 + 2 * 0.02 * wm * s + wm**2))
    return Frd(f, p * np.exp(-s / fs))


def measure(batch: int = 2000, repeats: int = 3, seed: int = 0) -> dict[str, float]:
    """Both numbers; each the best of ``repeats`` (least disturbed by other load)."""
    fam = PidFamily(10_000.0)
    plant = bench_plant()
    rng = np.random.default_rng(seed)
    theta = fam.from_unit(rng.random((batch, fam.dim)))
    spec = FeasibilitySpec()
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        c = fam.frequency_response(theta, plant.frequencies_hz)
        check_lti(plant, Frd(plant.frequencies_hz, c), spec, fam.integrators)
        best = min(best, time.perf_counter() - t0)
    return {
        "feasibility_checks_per_s": float(batch / best),
        "direct_overhead_us_per_eval": float(measure_overhead_us_per_eval(repeats=repeats)),
    }


if __name__ == "__main__":
    print(measure())
