"""Ground-truth study of the FRF feasibility check on the simulated population.

For each machine: measure the FRF through the HAL sim backend exactly as a tuning job does
(noise, quantisation, friction on) and a second one at half the amplitude, judge random PID +
low-pass candidates with the certificate on that plant set (stability only),
and compare with the closed-loop eigenvalues of the true linearised model. No unstable loop may
be judged stable; the false-reject rate is the price of that guarantee.
"""

from __future__ import annotations

import time

import numpy as np

from hal.backends.sim import SimAxis, to_description
from optimizer.families.pid import PidFamily
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.studies.certificate_validation import measure_plant_set
from optimizer.studies.feasibility_validation import ConfusionMatrix, validate_family
from sim_backend.stage_model import load_stage

MACHINES = ("wb-ref", "wb-001", "wb-002", "wb-003", "wb-004")


def run(n_per_machine: int = 400, machines: tuple[str, ...] = MACHINES, seed: int = 0) -> dict:
    """Confusion matrix over ``machines`` x ``n_per_machine`` random candidates."""
    t0 = time.perf_counter()
    fam = PidFamily()
    # the plant integrators are estimated from the FRF (plant_set), not assumed
    spec = FeasibilitySpec(modulus_margin_db=None)
    total = ConfusionMatrix(0, 0, 0, 0)
    per_machine = {}
    for k, mid in enumerate(machines):
        axis = SimAxis(mid)
        axis.configure()
        axis.activate()
        try:
            pset = measure_plant_set(axis, 40.0, seed + k, tag=f"study-{k}")
        finally:
            axis.shutdown()
        stage = load_stage(mid)
        theta = fam.from_unit(np.random.default_rng(seed + 100 + k).random((n_per_machine, 4)))

        def truth(msg, stage=stage):
            return stage.is_closed_loop_stable(to_description(msg))

        cm, _, _ = validate_family(pset.plant, fam, theta, truth, spec, pset)
        per_machine[mid] = cm.__dict__
        total = total + cm
    return {
        "candidates": total.n,
        "true_accept": total.true_accept,
        "false_accept": total.false_accept,
        "false_reject": total.false_reject,
        "true_reject": total.true_reject,
        "false_reject_rate": round(total.false_reject_rate, 4),
        "per_machine": per_machine,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run()))
