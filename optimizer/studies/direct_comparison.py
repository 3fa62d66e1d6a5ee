"""Benchmark of ``ModifiedDirect`` against ``scipy.optimize.direct(locally_biased=True)``.

``compare_with_scipy`` gives, per standard test function, the number of evaluations each
optimiser needed to reach a relative error ``rel_tol`` of the known minimum; used by
``settle bench`` and the README. ``measure_overhead_us_per_eval`` gives the bookkeeping cost of
our optimiser per evaluation in microseconds.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy.optimize import direct as scipy_direct

from optimizer.direct import ModifiedDirect
from optimizer.studies.test_functions import STANDARD_FUNCTIONS, TestFunction

__all__ = ["compare_with_scipy", "format_table", "measure_overhead_us_per_eval"]


class _FirstHit:
    """Counts calls and remembers the call number at which ``value <= threshold`` first held."""

    def __init__(self, func: Callable[[np.ndarray], float], threshold: float) -> None:
        self._func = func
        self._threshold = threshold
        self.calls = 0
        self.first_hit: int | None = None

    def __call__(self, x: np.ndarray) -> float:
        self.calls += 1
        y = float(self._func(np.asarray(x, dtype=float)))
        if self.first_hit is None and y <= self._threshold:
            self.first_hit = self.calls
        return y


def _run_ours(
    tf: TestFunction, threshold: float, max_evals: int, eps: float
) -> tuple[_FirstHit, float]:
    counted = _FirstHit(tf.func, threshold)
    opt = ModifiedDirect(
        tf.lower, tf.upper, eps=eps, max_evals=max_evals, max_iters=max_evals, target=threshold
    )
    while not opt.done:
        batch = opt.ask()
        if batch.shape[0] == 0:
            break
        opt.tell([counted(x) for x in batch])
    best = opt.best
    return counted, (np.inf if best is None else best[1])


def _run_scipy(
    tf: TestFunction, threshold: float, rel_tol: float, max_evals: int, eps: float
) -> tuple[_FirstHit, float]:
    counted = _FirstHit(tf.func, threshold)
    res = scipy_direct(
        counted,
        list(zip(tf.lower, tf.upper, strict=True)),
        eps=eps,
        maxfun=max_evals,
        maxiter=max_evals,
        locally_biased=True,
        f_min=tf.f_min,
        f_min_rtol=rel_tol,
    )
    return counted, float(res.fun)


def compare_with_scipy(
    functions: Sequence[TestFunction] = STANDARD_FUNCTIONS,
    *,
    rel_tol: float = 1e-4,
    max_evals: int = 20_000,
    eps: float = 1e-4,
) -> list[dict[str, Any]]:
    """Run both optimisers on each function until ``|f - f_min| <= rel_tol |f_min|``.

    Returns one dict per function: ``function``, ``dim``, ``f_min``, ``ours_evals`` and
    ``scipy_evals`` (evaluation number of the first point within tolerance, ``None`` if never),
    ``ours_total_evals`` / ``scipy_total_evals`` (evaluations spent until each stopped; both stop
    after the batch/iteration that reached the tolerance) and ``ours_rel_error`` /
    ``scipy_rel_error`` of the final best value.
    """
    if not (np.isfinite(rel_tol) and rel_tol > 0.0):
        raise ValueError(f"rel_tol: must be finite and > 0, got {rel_tol}")
    rows: list[dict[str, Any]] = []
    for tf in functions:
        threshold = tf.f_min + rel_tol * abs(tf.f_min)
        ours, ours_best = _run_ours(tf, threshold, max_evals, eps)
        theirs, scipy_best = _run_scipy(tf, threshold, rel_tol, max_evals, eps)
        rows.append(
            {
                "function": tf.name,
                "dim": tf.dim,
                "f_min": tf.f_min,
                "ours_evals": ours.first_hit,
                "scipy_evals": theirs.first_hit,
                "ours_total_evals": ours.calls,
                "scipy_total_evals": theirs.calls,
                "ours_rel_error": abs(ours_best - tf.f_min) / abs(tf.f_min),
                "scipy_rel_error": abs(scipy_best - tf.f_min) / abs(tf.f_min),
            }
        )
    return rows


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown table of ``compare_with_scipy`` rows."""
    lines = [
        "| function | d | ours evals | scipy evals | ours rel. error | scipy rel. error |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['function']} | {r['dim']} | {r['ours_evals']} | {r['scipy_evals']} | "
            f"{r['ours_rel_error']:.2e} | {r['scipy_rel_error']:.2e} |"
        )
    return "\n".join(lines)


def _cheap_multimodal(x: np.ndarray) -> float:
    # Pure Python on purpose: its cost (~1 us) is negligible next to the bookkeeping measured.
    total = 0.0
    for v in x.tolist():
        total += (v - 0.3) ** 2 - 0.1 * np.cos(18.0 * v)
    return total


def measure_overhead_us_per_eval(n_evals: int = 5000, dim: int = 4, repeats: int = 3) -> float:
    """Optimiser overhead per evaluation in microseconds (ask + tell, objective time excluded).

    Runs ``n_evals`` evaluations of a cheap multimodal function on ``[0, 1]^dim`` without early
    stop; the objective is timed separately on the same points and subtracted. Returns the
    minimum over ``repeats`` runs (least disturbed by other load on the machine).
    """
    if n_evals < 3:
        raise ValueError(f"n_evals: must be >= 3, got {n_evals}")
    if dim < 1:
        raise ValueError(f"dim: must be >= 1, got {dim}")
    best = np.inf
    for _ in range(max(1, repeats)):
        opt = ModifiedDirect(np.zeros(dim), np.ones(dim), max_evals=n_evals, max_iters=n_evals)
        batches: list[np.ndarray] = []
        t0 = time.perf_counter()
        while not opt.done:
            batch = opt.ask()
            if batch.shape[0] == 0:
                break
            batches.append(batch)
            opt.tell([_cheap_multimodal(x) for x in batch])
        total = time.perf_counter() - t0
        t1 = time.perf_counter()
        for batch in batches:
            [_cheap_multimodal(x) for x in batch]
        f_time = time.perf_counter() - t1
        best = min(best, (total - f_time) / max(1, opt.n_evals) * 1e6)
    return float(best)
