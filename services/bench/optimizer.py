"""Optimiser numbers for ``settle bench``: FRF certificate throughput and DIRECT overhead.

``measure()`` returns

* ``feasibility_checks_per_s``: PID + low-pass candidates certified per second by the check jobs
  run on every candidate (:func:`~optimizer.feasibility.checkers.check_family`: Nyquist and the
  6 dB modulus margin for every plant of the set, the controller also on the grid below the
  lowest line), vectorised batch of ``batch`` candidates, plant set built beforehand (a job builds
  it once, :attr:`~optimizer.tuning.method.TuningContext.plants`);
* ``checker_checks_per_s``: the same candidates through the job's checker
  (:func:`~optimizer.feasibility.checkers.lti_checker`: the same verdicts, the candidates whose
  ``|S|`` floor at the lines breaks the margin rejected without the full check) and
  ``floor_rejected_fraction``, the share it rejects so;
* ``plant_set_ms``: building that set (disks and the low-frequency fit with its four LPs), once
  per job;
* ``nominal_checks_per_s``: the check on the measured FRF alone (Nyquist with a 10 %
  allowance, no low-end certificate; on the job path only the describing-function spec of the
  HIGS checker uses it), for the ratio;
* ``direct_overhead_us_per_eval`` from
  :func:`optimizer.studies.direct_comparison.measure_overhead_us_per_eval`.

The plant: an analytic ~400-point log FRF 5 Hz..4 kHz of a 1.5 kg mass with a one-sample delay
and a 1 kHz mode, and a second "identification" with a friction-like bias that falls with the
frequency (what the job's second FRF at half the amplitude shows).
"""

from __future__ import annotations

import time

import numpy as np

from optimizer.families.pid import PidFamily
from optimizer.feasibility.checkers import FLOOR_MARK, check_family, lti_checker
from optimizer.feasibility.robustness import FeasibilitySpec, check_lti
from optimizer.feasibility.uncertainty import plant_set
from optimizer.frf_data import Frd
from optimizer.studies.direct_comparison import measure_overhead_us_per_eval

__all__ = ["measure", "bench_plant", "bench_second_plant"]


def bench_plant(fs: float = 10_000.0, n_freq: int = 400) -> Frd:
    """Analytic plant FRF (m/N): mass line 1.5 kg, a 1 kHz mode (zeta 0.02), one-sample delay."""
    f = np.geomspace(5.0, 4000.0, n_freq)
    s = 2j * np.pi * f
    wm = 2 * np.pi * 1000.0
    p = 1.0 / (1.5 * s**2) * (1.0 + 0.15 * s**2 / (s**2 + 2 * 0.02 * wm * s + wm**2))
    return Frd(f, p * np.exp(-s / fs))


def bench_second_plant(plant: Frd) -> Frd:
    """The same plant "identified at half the amplitude": a bias of 20 % / 10 deg at 5 Hz falling
    like 1/f (friction's signature at the lowest lines)."""
    f = plant.frequencies_hz
    return Frd(f, plant.response * (1.0 + 0.2 * np.exp(1j * np.radians(10.0)) * 5.0 / f))


def _best_s(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def measure(batch: int = 2000, repeats: int = 3, seed: int = 0) -> dict[str, float]:
    """Every number; each the best of ``repeats`` (least disturbed by other load)."""
    fam = PidFamily(10_000.0)
    plant = bench_plant()
    second = bench_second_plant(plant)
    rng = np.random.default_rng(seed)
    theta = fam.from_unit(rng.random((batch, fam.dim)))
    spec = FeasibilitySpec()
    pset = plant_set(plant, second)
    f = plant.frequencies_hz

    def nominal() -> None:
        check_lti(plant, Frd(f, fam.frequency_response(theta, f)), spec, fam.integrators)

    cert_s = _best_s(lambda: check_family(plant, fam, theta, spec, pset), repeats)
    checker = lti_checker(spec, second, plants=pset)
    checker_s = _best_s(lambda: checker(plant, fam, theta), repeats)
    reasons = checker(plant, fam, theta).reasons
    floor = np.mean([any(FLOOR_MARK in r for r in rs) for rs in reasons])
    set_s = _best_s(lambda: plant_set(plant, second), repeats)
    nominal_s = _best_s(nominal, repeats)
    return {
        "feasibility_checks_per_s": float(batch / cert_s),
        "checker_checks_per_s": float(batch / checker_s),
        "floor_rejected_fraction": float(floor),
        "plant_set_ms": float(1e3 * set_s),
        "nominal_checks_per_s": float(batch / nominal_s),
        "direct_overhead_us_per_eval": float(measure_overhead_us_per_eval(repeats=repeats)),
    }


if __name__ == "__main__":
    print(measure())
