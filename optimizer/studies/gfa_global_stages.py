"""Which global stage of the GFA earns its time (issue 11): DE vs DIRECT vs dual annealing.

Each stage gets the same evaluation budget (``(maxiter + 1) popsize dim``) and the same
Nelder–Mead polish, on the same GFA problem (wb-ref's true FRF, the rule-of-thumb reference).

    .venv/bin/python -m optimizer.studies.gfa_global_stages --sequence serial
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from optimizer.families.gfbi import GfbiFamily
from optimizer.frf_data import Frd
from optimizer.gfa import GLOBAL_STAGES, GfaProblem, reference_linear, run_gfa


def main(argv: list[str] | None = None) -> None:
    from hal.backends.sim import SimAxis  # the entry point wires a simulated axis

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sequence", choices=["serial", "parallel"], default="serial")
    ap.add_argument("--machine", default="wb-ref")
    ap.add_argument("--maxiter", type=int, default=10)
    ap.add_argument("--popsize", type=int, default=8)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    args = ap.parse_args(argv)
    axis = SimAxis(args.machine)
    axis.configure()
    f = np.geomspace(0.5, 4900.0, 1500)
    plant = Frd(f, axis.stage.true_frf(f))
    ref = reference_linear(axis.stage.moving_mass_kg, 150.0, 0.1)
    for stage in GLOBAL_STAGES:
        for seed in args.seeds:
            prob = GfaProblem(GfbiFamily(axis.stage.fs, args.sequence), plant, ref)
            t0 = time.perf_counter()
            res = run_gfa(prob, args.maxiter, args.popsize, 40, seed, stage)
            row = {
                "stage": stage, "seed": seed, "global_cost": round(res.global_cost, 4),
                "cost": round(res.cost, 4), "evaluations": res.evaluations,
                "wall_s": round(time.perf_counter() - t0, 1), "stage_wall_s": res.wall_s,
            }  # fmt: skip
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
