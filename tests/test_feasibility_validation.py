"""FRF verdict on the simulated stage population vs the stage's closed-loop eigenvalues.

The FRF is measured the way the HAL does it (multisine injection, hal.frf.estimate_frf) with the
linear, noise-free simulation: this validates the Nyquist test, not the identification quality.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal as sig

from hal.backends.sim import to_description
from hal.frf import design_multisine, estimate_frf
from optimizer.families.pid import PidFamily
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd
from optimizer.studies.feasibility_validation import (
    ConfusionMatrix,
    confusion_matrix,
    validate_family,
)
from sim_backend.controller import ControllerDescription
from sim_backend.experiment import run_injection
from sim_backend.stage_model import load_stage

MACHINES = ("wb-ref", "wb-001", "wb-002", "wb-003", "wb-004")


def measured_frf(machine_id: str) -> tuple[Frd, object]:
    stage = load_stage(machine_id)
    wc = 2 * np.pi * 100.0  # identification controller: a plain lead at 100 Hz
    kp = stage.moving_mass_kg * wc**2 / 3
    num = kp * np.array([3 / wc, 1.0])
    den = np.polymul([1 / (3 * wc), 1.0], [1 / (2 * np.pi * 600.0), 1.0])
    desc = ControllerDescription(fs=stage.fs, c_pre=sig.tf2sos(*sig.bilinear(num, den, stage.fs)))
    # 1 Hz bins (1 s period) so the grid passes the spacing rule; log spacing <= 0.7 %
    ms = design_multisine(stage.fs, 10_000, 1.0, 4990.0, n_lines=1200, phases="low_crest", rms=2.0)
    w = ms.signal(3)
    res = run_injection(stage, desc, w, noise=False, nonlinear=False)
    assert res.ok, res.reason
    est = estimate_frf(ms, res.u, res.y, w=w, transient_periods=1)
    return Frd(est.frequencies_hz, est.response), stage


def test_population_no_false_accept() -> None:
    fam = PidFamily()
    # the linearised stage keeps viscous friction: one pure integrator (pole at 0.4 Hz)
    spec = FeasibilitySpec(modulus_margin_db=None, plant_integrators=1)
    total = ConfusionMatrix(0, 0, 0, 0)
    for k, mid in enumerate(MACHINES):
        plant, stage = measured_frf(mid)
        theta = fam.from_unit(np.random.default_rng(100 + k).random((80, 4)))

        def truth(msg, stage=stage):
            return stage.is_closed_loop_stable(to_description(msg))

        cm, _, _ = validate_family(plant, fam, theta, truth, spec)
        total = total + cm
    print(f"{total}, false-reject rate {total.false_reject_rate:.1%}")
    assert total.n == 400
    assert total.false_accept == 0
    assert total.true_accept > 100
    assert total.false_reject_rate < 0.2


def test_confusion_matrix_counts() -> None:
    cm = confusion_matrix(np.array([1, 1, 0, 0, 0], bool), np.array([1, 0, 1, 0, 1], bool))
    assert (cm.true_accept, cm.false_accept, cm.false_reject, cm.true_reject) == (1, 1, 2, 1)
    assert cm.false_reject_rate == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="judged_stable"):
        confusion_matrix(np.ones(2, bool), np.ones(3, bool))
