"""Seed 004 on the simulated population: the 12-move comparison (issue 12).

Per machine: the FRF measured through the HAL sim backend as a job measures it, then
:class:`optimizer.fbff.pipeline.FbffPipeline` — (a) linear feedback + rigid-body feedforward and
(b) CgLp reset feedback + rigid-body with 2nd-order filter feedforward, both f1-maximised, and
their sequential counterparts — and the 12 moves of each on the axis. Prints one JSON row per
machine and writes seed Figs. 3-7 as PNGs (``--plots DIR``)::

    .venv/bin/python -m optimizer.studies.fbff_validation --machines wb-ref wb-001 wb-002 \
        wb-003 wb-004 --plots runs/fbff
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from optimizer.fbff.figures import write_figures
from optimizer.fbff.pipeline import FbffConfig, FbffPipeline
from optimizer.frf_data import Frd
from optimizer.identification import estimate_mass, identification_request

__all__ = ["run_machine", "goal_summary"]


def goal_summary(reduction: list[float]) -> dict[str, Any]:
    """The issue's goals on one machine's RMS reductions (percent per move)."""
    r = np.asarray(reduction, float)
    return {
        "moves_lower": int(np.sum(r > 0)),
        "best_reduction_pct": round(float(np.max(r)), 2),
        "median_reduction_pct": round(float(np.median(r)), 2),
        "goal_wb_ref": bool(np.sum(r > 0) >= 10 and np.max(r) >= 30 and np.median(r) >= 15),
    }


def run_machine(machine: str, cfg: FbffConfig, plots: Path | None = None) -> dict[str, Any]:
    """The comparison on one simulated machine (in-process axis behind the HAL guard)."""
    from hal.backends.sim import SimAxis
    from optimizer.experiment_client import AxisClient

    t0 = time.perf_counter()
    axis = SimAxis(machine)
    axis.configure()
    axis.activate()
    try:
        client = AxisClient(axis)
        fs = client.info().fs_hz
        req = identification_request(f"{machine}-frf", fs, 10.0, 4000.0, 300, 40.0, cfg.seed)
        res = client.measure_frf(req)
        if res.status != "ok":
            raise RuntimeError(f"FRF {res.status}: {res.reason}")
        plant = Frd(res.frequencies_hz, res.response, res.variance)
        mass = estimate_mass(plant, (40.0, 200.0))

        def say(msg: str) -> None:
            print(f"{machine}: {msg}", file=sys.stderr)

        pipe = FbffPipeline(client, plant, fs, mass, cfg, f"study-{machine}", progress=say)
        out = pipe.report()
        objects = pipe.objects()
    finally:
        axis.shutdown()
    if plots is not None:
        out["plots"] = [str(p) for p in write_figures(plots / machine, plant, fs, objects)]
    if out["rms_reduction_per_move"] is not None:
        out["goals"] = goal_summary(out["rms_reduction_per_move"])
    out["machine"] = machine
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--machines", nargs="+", default=["wb-ref"])
    ap.add_argument("--plots", type=Path, default=None, help="directory for the PNG figures")
    ap.add_argument("--sensitivity", choices=["hosidf", "sidf"], default="hosidf")
    ap.add_argument("--maxiter", type=int, default=FbffConfig.maxiter)
    ap.add_argument("--popsize", type=int, default=FbffConfig.popsize)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--refine", type=int, default=0, help="feedforward refinement experiments")
    ap.add_argument("--dwell", type=float, default=FbffConfig.dwell_s, help="dwell per move (s)")
    ap.add_argument("--max-accel", type=float, default=FbffConfig.max_accel_m_s2,
                    help="peak acceleration of the longest moves (m/s^2)")  # fmt: skip
    args = ap.parse_args(argv)
    cfg = FbffConfig(sensitivity=args.sensitivity, maxiter=args.maxiter, popsize=args.popsize,
                     seed=args.seed, refine_experiments=args.refine, dwell_s=args.dwell,
                     max_accel_m_s2=args.max_accel)  # fmt: skip
    for m in args.machines:
        print(json.dumps(run_machine(m, cfg, args.plots)), flush=True)


if __name__ == "__main__":
    main()
