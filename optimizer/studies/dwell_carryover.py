"""How a move's settling time depends on the rest before it: ``python -m
optimizer.studies.dwell_carryover`` (a study, not product code).

The job's task is a forward move, ``dwell_s`` of rest, the move back and ``dwell_s`` again; the
tuner measures it with the task's dwell (100 ms) and a job validates its controllers with
``validation_dwell_s`` (200 ms; since this study also on the task's dwell). A controller that
leaves a slow tail below the bound after the first move hands it to the second: the back move
then settles later at the task's dwell than after a longer rest. This runs one controller on the
task at several dwells (the same noise seed) and prints each move's settling time, so the two
windows can be told apart.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from optimizer import metrics
from optimizer.studies.tuning_problem import TuningProblem, build_problem, task_experiment

__all__ = ["settling_per_move"]


def settling_per_move(
    problem: TuningProblem, theta: np.ndarray, dwells_s: tuple[float, ...], name: str,
    seed: int = 123,
) -> dict[float, list[float]]:  # fmt: skip
    """Settling time (ms) of each move of the task with ``theta`` at each dwell (s) of
    ``dwells_s``, measured in that dwell's window (a move not settled by its end: the window's
    length; ``inf``: not run);
    ``name`` makes the experiment ids (an axis answers a repeated id from its cache)."""
    e_b = problem.defaults.e_b_m
    out: dict[float, list[float]] = {}
    for dwell in dwells_s:
        res = task_experiment(problem, theta, f"{name}-dwell-{dwell:g}", dwell, seed)
        if res.status != "ok":
            out[dwell] = [float("inf")] * 2
            continue
        out[dwell] = [
            1e3 * float(t) for t in metrics.settling_times(res.e, res.fs_hz, res.segments, e_b)
        ]
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m optimizer.studies.dwell_carryover")
    ap.add_argument("--machine", default="wb-004")
    ap.add_argument("--seed", type=int, default=1, help="the problem's seed (FRF, box)")
    ap.add_argument("--theta", nargs="+", type=float, action="append", required=True,
                    help="a controller in the pid search coordinates (repeatable)")  # fmt: skip
    ap.add_argument("--dwells", nargs="+", type=float, default=[0.1, 0.2, 0.4])
    args = ap.parse_args(argv)
    problem = build_problem(args.machine, args.seed, max_experiments=10)
    for i, theta in enumerate(args.theta):
        per = settling_per_move(problem, np.array(theta), tuple(args.dwells), f"c{i}")
        row: dict[str, Any] = {"machine": args.machine, "theta": theta}
        row["settling_ms_per_move"] = {f"{k:g}": [round(x, 2) for x in v] for k, v in per.items()}
        print(json.dumps(row))


if __name__ == "__main__":
    main()
