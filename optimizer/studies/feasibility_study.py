"""Ground-truth study of the FRF feasibility check on the simulated population.

For each machine: measure the FRF through the HAL sim backend exactly as a tuning job does
(noise, quantisation, friction on), judge random PID + low-pass candidates with the Nyquist test,
and compare with the closed-loop eigenvalues of the true linearised model. No unstable loop may
be judged stable; the false-reject rate is the price of that guarantee.
"""

from __future__ import annotations

import time

import numpy as np

from hal.backends.sim import SimAxis, to_description
from optimizer.families.pid import PidFamily
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd
from optimizer.identification import identification_request
from optimizer.studies.feasibility_validation import ConfusionMatrix, validate_family
from sim_backend.stage_model import load_stage

MACHINES = ("wb-ref", "wb-001", "wb-002", "wb-003", "wb-004")


def run(n_per_machine: int = 400, machines: tuple[str, ...] = MACHINES, seed: int = 0) -> dict:
    """Confusion matrix over ``machines`` x ``n_per_machine`` random candidates."""
    t0 = time.perf_counter()
    fam = PidFamily()
    # the linearised stage keeps viscous friction: one pure integrator (pole at 0.4 Hz)
    spec = FeasibilitySpec(modulus_margin_db=None, plant_integrators=1)
    total = ConfusionMatrix(0, 0, 0, 0)
    per_machine = {}
    for k, mid in enumerate(machines):
        axis = SimAxis(mid)
        axis.configure()
        axis.activate()
        req = identification_request(f"study-frf-{k}", axis.info().fs_hz, 10.0, 4000.0, 300,
                                     40.0, seed + k)  # fmt: skip
        res = axis.measure_frf(req)
        axis.shutdown()
        if res.status != "ok":
            raise RuntimeError(f"{mid}: FRF {res.status} {res.reason}")
        plant = Frd(res.frequencies_hz, res.response, res.variance)
        stage = load_stage(mid)
        theta = fam.from_unit(np.random.default_rng(seed + 100 + k).random((n_per_machine, 4)))

        def truth(msg, stage=stage):
            return stage.is_closed_loop_stable(to_description(msg))

        cm, _, _ = validate_family(plant, fam, theta, truth, spec)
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
