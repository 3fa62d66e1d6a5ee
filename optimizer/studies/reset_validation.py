"""Validation of the reset stability-angle certificate by long nonlinear simulations (issue 11).

Claim to check: no certified GFBI candidate diverges or limit-cycles on the nonlinear plant
(friction, cable, ripple, force saturation). Price to report: the simulation-stable candidates
it does not certify (its conservatism), split into 'uncertified' (angle test failed) and
'rejected' (the base linear loop is unstable).

Same protocol as the HIGS certificate (:mod:`optimizer.studies.higs_validation`, whose trace
criterion :func:`decays` and counters are reused): uniform random candidates in the family's
box until ``--certified`` are certified, each judged by one move plus a long dwell.

Bench (simulated axes through the HAL, true FRF of each stage, no noise)::

    .venv/bin/python -m optimizer.studies.reset_validation --certified 500 \
        --machines wb-001 wb-002 --sequence parallel

``--plant-set``: the certificate jobs use, for every plant of the set the FRF could come from
(:func:`~optimizer.feasibility.reset_plant_set.certify_gfbi_set` on ``plant_set`` of the true
FRF: the 10 % floor without a second identification).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np

from hal.messages import ControllerMsg
from optimizer.families.gfbi import GfbiFamily
from optimizer.feasibility.reset_angle import (
    ResetAngleOptions,
    ResetCertificate,
    certify_gfbi,
    low_end,
)
from optimizer.feasibility.reset_plant_set import certify_gfbi_set
from optimizer.feasibility.uncertainty import PlantSet, plant_set
from optimizer.frf_data import Frd
from optimizer.studies.higs_validation import CertificateValidation, decays

__all__ = ["sample_until_certified", "validate_certificate", "decays"]


def sample_until_certified(
    family: GfbiFamily,
    plant: Frd,
    n_certified: int,
    seed: int = 0,
    batch: int = 500,
    max_batches: int = 60,
    options: ResetAngleOptions | None = None,
    plants: PlantSet | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Uniform random candidates in the family's box, in batches, until ``n_certified`` are
    certified (``plants``: by the certificate for every plant of that set); returns all sampled
    ``theta (n, d)`` and their status labels."""
    rng = np.random.default_rng(seed)
    low = low_end(plant) if plants is None else plants.low
    thetas: list[np.ndarray] = []
    status: list[np.ndarray] = []
    got = 0
    for _ in range(max_batches):
        th = family.from_unit(rng.random((batch, family.dim)))
        cert: ResetCertificate = (
            certify_gfbi(family, th, plant, options, low) if plants is None
            else certify_gfbi_set(family, th, plants, options)
        )  # fmt: skip
        st = cert.status
        cum = got + np.cumsum(st == "certified")
        if cum[-1] >= n_certified:
            k = int(np.argmax(cum >= n_certified)) + 1
            thetas.append(th[:k])
            status.append(st[:k])
            return np.concatenate(thetas), np.concatenate(status)
        thetas.append(th)
        status.append(st)
        got = int(cum[-1])
    raise RuntimeError(f"n_certified: only {got} certified in {max_batches} x {batch} samples")


def validate_certificate(
    family: GfbiFamily,
    theta: np.ndarray,
    status: np.ndarray,
    truth: Callable[[ControllerMsg], bool],
    label: str = "",
) -> CertificateValidation:
    """Judge every candidate ``theta (n, d)`` (certificate ``status``) with ``truth``."""
    t = family.validate_theta(theta)
    sim = np.array([bool(truth(family.to_description(row))) for row in t])
    return CertificateValidation(label=label, status=np.asarray(status), sim_stable=sim)


def main(argv: list[str] | None = None) -> None:
    """Bench: the validation on simulated axes over the HAL (true FRF of each stage)."""
    from hal.backends.sim import SimAxis  # the entry point wires a simulated axis
    from hal.messages import ExperimentRequest, MoveMsg, SafetyLimits, TrajectoryMsg

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--certified", type=int, default=500, help="certified candidates per machine")
    ap.add_argument("--machines", nargs="+", default=["wb-001", "wb-002"])
    ap.add_argument("--sequence", choices=["serial", "parallel"], default="parallel")
    ap.add_argument("--dwell", type=float, default=10.0, help="dwell after the move (s)")
    ap.add_argument("--max-force", type=float, default=1e5, help="trip limit on |u| (N)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plant-set", action="store_true",
                    help="certify for every plant of the set (what jobs do)")  # fmt: skip
    args = ap.parse_args(argv)
    traj = TrajectoryMsg(moves=[MoveMsg(distance_m=1e-3, move_time_s=0.010, dwell_s=args.dwell)])
    f = np.geomspace(0.5, 4900.0, 1500)
    limits = SafetyLimits(max_abs_u_n=args.max_force, max_abs_e_m=1e-2)
    for machine in args.machines:
        axis = SimAxis(machine)
        axis.configure()
        axis.activate()
        fam = GfbiFamily(axis.info().fs_hz, args.sequence)
        plant = Frd(f, axis.stage.true_frf(f))
        counter = iter(range(10**9))

        def truth(ctrl: ControllerMsg, _axis=axis, _machine=machine, _c=counter) -> bool:
            req = ExperimentRequest(
                experiment_id=f"val-{_machine}-{next(_c)}", controller=ctrl, trajectory=traj,
                channels=["e"], noise=False, limits=limits,
            )  # fmt: skip
            res = _axis.run_experiment(req)
            if res.status != "ok":
                return False
            _, end_motion, end_dwell = res.segments[0]
            return decays(res.e, int(end_motion), int(end_dwell), floor_m=1e-9)

        t0 = time.perf_counter()
        pset = plant_set(plant) if args.plant_set else None
        theta, status = sample_until_certified(fam, plant, args.certified, seed=args.seed,
                                               plants=pset)  # fmt: skip
        val = validate_certificate(fam, theta, status, truth, label=machine)
        row = {"sequence": args.sequence, "plant_set": args.plant_set, **val.summary()}
        row["seconds"] = round(time.perf_counter() - t0, 1)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
