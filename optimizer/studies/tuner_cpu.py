"""Where an ESC run's CPU goes: ``python -m optimizer.studies.tuner_cpu`` (a study, not product
code).

For each machine, one ``run_method(build_problem(machine, 0), "esc", budget, 0)`` of
:mod:`optimizer.studies.tuner_comparison` (the job's tuner on an in-process simulated axis; the
baselines' designs computed before the clock starts) with ``time.process_time`` around the
tuner's parts: the certificate's screen and full check, the GP's hyperparameter fits, posterior
updates and predictions, and the experiments. Prints one JSON line per machine: CPU (ms) per
experiment of the whole run and of each part, and ``digest``, a hash of every experiment's
parameters in order (equal digests: the same experiments). The machine's speed drifts between
runs (x1.5 within minutes on the shared 2-core machine), so compare parts as shares, or
against ``gp_fit``, whose code a certificate change leaves alone.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from optimizer import gaussian_process
from optimizer import settling_tuner as st
from optimizer.feasibility.checkers import ScreenedChecker
from optimizer.studies.tuner_comparison import build_problem, run_method
from optimizer.studies.tuning_problem import TuningProblem

__all__ = ["digest", "measure"]


@contextmanager
def _timed(parts: Counter, targets: list[tuple[Any, str, str]]) -> Iterator[None]:
    """``parts[label]`` += the CPU (s) of every call of ``owner.name`` while inside."""
    saved = [(owner, name, getattr(owner, name)) for owner, name, _ in targets]

    def wrap(f: Callable, label: str) -> Callable:
        def timed(*a: Any, **k: Any) -> Any:
            t = time.process_time()
            try:
                return f(*a, **k)
            finally:
                parts[label] += time.process_time() - t

        return timed

    try:
        for (owner, name, label), (_, _, f) in zip(targets, saved, strict=True):
            setattr(owner, name, wrap(f, label))
        yield
    finally:
        for owner, name, f in saved:
            setattr(owner, name, f)


def digest(trace: list[tuple[float, np.ndarray]]) -> str:
    """A hash of the traced experiments' parameters, in order (equal: the same experiments)."""
    return hashlib.sha1(b"".join(np.asarray(th, float).tobytes() for _, th in trace)).hexdigest()[
        :12
    ]


def measure(problem: TuningProblem, budget: int = 300) -> dict[str, Any]:
    """The CPU account of one ESC run of ``problem`` with ``budget`` experiments (its baselines'
    designs computed before the clock starts)."""
    problem.baseline_designs()
    parts: Counter = Counter()
    targets = [
        (ScreenedChecker, "screen", "screen"),
        (ScreenedChecker, "screened", "full_check"),
        (gaussian_process, "fit_gp", "gp_fit"),
        (st, "_refit_posterior", "gp_posterior"),
        (gaussian_process.GaussianProcess, "predict", "gp_predict"),
        (type(problem.client), "run_experiment", "experiment"),
    ]
    with _timed(parts, targets):
        t0 = time.process_time()
        trace, _ = run_method(problem, "esc", budget, 0)
        total = time.process_time() - t0
    n = max(len(trace), 1)
    return {
        "machine": problem.machine, "experiments": len(trace),
        "best_settling_ms": round(1e3 * min(t for t, _ in trace), 4) if trace else None,
        "cpu_ms_per_experiment": round(1e3 * total / n, 2),
        **{f"{k}_ms": round(1e3 * v / n, 2) for k, v in sorted(parts.items())},
        "digest": digest(trace),
    }  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m optimizer.studies.tuner_cpu")
    ap.add_argument("--machines", nargs="+", default=["wb-ref", "wb-003"])
    ap.add_argument("--budget", type=int, default=300)
    args = ap.parse_args(argv)
    for m in args.machines:
        print(json.dumps(measure(build_problem(m, 0), args.budget)), flush=True)


if __name__ == "__main__":
    main()
