"""Reset-control speed figures (issue 11): GFBI HOSIDF throughput and one GFA run.

``hosidf_candidates_per_s``: GFBI candidates whose harmonic sensitivities (15 harmonics) and
pseudo-sensitivity are predicted per second on a 100-frequency grid (wb-ref's true FRF, best of
``repeats``). ``certificate_candidates_per_s``: random GFBI candidates the reset certificate
decides per second on the 1500-point FRF, on the measured FRF alone (``nominal``) and for every
plant of the set (``plant_set``), in the same run (their ratio is what the set costs).
``gfa_wall_s``: one GFA run (differential evolution + Nelder–Mead, the default
budget) for the parallel GFBI on wb-ref, with its cost and evaluations, under the certificate
jobs use: every plant of the set the FRF could come from (:func:`plant_set` of the true FRF:
the 10 % floor, no second identification).
"""

from __future__ import annotations

import time

import numpy as np

from hal.backends.sim import SimAxis
from optimizer.describing.gfbi_loop import GfbiLoop
from optimizer.families.gfbi import GfbiFamily
from optimizer.feasibility.reset_angle import certify_gfbi
from optimizer.feasibility.reset_plant_set import certify_gfbi_set
from optimizer.feasibility.uncertainty import plant_set
from optimizer.frf_data import Frd
from optimizer.gfa import GfaProblem, reference_linear, run_gfa
from optimizer.identification import estimate_mass

__all__ = ["measure"]


def measure(batch: int = 500, repeats: int = 3, seed: int = 0, gfa: bool = True) -> dict:
    axis = SimAxis("wb-ref")
    axis.configure()
    f = np.geomspace(0.5, 4900.0, 1500)
    plant = Frd(f, axis.stage.true_frf(f))
    fam = GfbiFamily(axis.stage.fs, "parallel")
    loop = GfbiLoop(fam, plant, np.geomspace(2.0, 4900.0, 100))
    theta = fam.from_unit(np.random.default_rng(seed).random((batch, fam.dim)))
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        loop.pseudo_sensitivity(theta)
        best = min(best, time.perf_counter() - t0)
    out: dict = {"hosidf_candidates_per_s": round(batch / best, 1)}
    pset = plant_set(plant)
    rates = {}
    for name, certify in (("nominal", lambda t: certify_gfbi(fam, t, plant, low=pset.low)),
                          ("plant_set", lambda t: certify_gfbi_set(fam, t, pset))):  # fmt: skip
        t0 = time.perf_counter()
        certify(theta)
        rates[name] = round(batch / (time.perf_counter() - t0), 1)
    out["certificate_candidates_per_s"] = rates
    if gfa:
        ref = reference_linear(estimate_mass(plant, (50.0, 200.0)), 150.0, 0.1)
        t0 = time.perf_counter()
        res = run_gfa(GfaProblem(fam, plant, ref, plants=pset), seed=seed)
        out["gfa_wall_s"] = round(time.perf_counter() - t0, 1)
        out["gfa_cost"] = round(res.cost, 4)
        out["gfa_evaluations"] = res.evaluations
        out["gfa_stage_wall_s"] = res.wall_s
    return out
