"""One controller for a fleet of machines (seed 000's motivation: machine-to-machine variation).

* :func:`all_feasible` — a certificate over every machine's FRF at once: a candidate passes only
  if each machine's own certificate (on its own plant set) accepts it.
* :func:`fba_common` — FRF only: FBA's objective (the largest controller gain ``|C(j 2 pi
  f_low)|`` at the lowest measured frequency, N/m) under that joint certificate: the worst case
  over the fleet's FRFs. The same Sobol-then-shrink search as
  :func:`optimizer.baselines.fba.fba_tune`, vectorised over candidates and, per machine, over
  frequencies.
* :class:`WorstOfClient` — machine in the loop: runs each experiment on several machines and
  returns one result whose traces are theirs end to end (segments shifted), so the cascaded
  tuner's ``J(tau)`` and settling time are the worst over those machines.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from hal.messages import AxisInfo, ExperimentRequest, ExperimentResult, FrfRequest, FrfResult
from optimizer.baselines.fba import fba_search
from optimizer.feasibility.checkers import Checker, Verdicts
from optimizer.frf_data import Frd

__all__ = ["all_feasible", "fba_common", "WorstOfClient", "merge_results"]


def all_feasible(certificates: Sequence[tuple[Frd, Checker]]) -> Checker:
    """A checker passing ``thetas`` feasible on every ``(plant, certificate)`` pair; the
    ``plant`` it is called with is ignored (every machine's own is used). Reasons name the
    machine by its index in ``certificates``."""

    def check(_plant: Frd, family: Any, thetas: np.ndarray) -> Verdicts:
        thetas = np.atleast_2d(np.asarray(thetas, float))
        ok = np.ones(thetas.shape[0], dtype=bool)
        reasons: list[list[str]] = [[] for _ in range(thetas.shape[0])]
        for k, (plant, cert) in enumerate(certificates):
            idx = np.flatnonzero(ok)  # a candidate already out needs no more checks
            if idx.size == 0:
                break
            v = cert(plant, family, thetas[idx])
            for j, i in enumerate(idx):
                if not v.feasible[j]:
                    ok[i] = False
                    reasons[i].extend(f"machine {k}: {r}" for r in v.reasons[j])
        return Verdicts(ok, reasons)

    return check


def fba_common(
    family: Any,
    plant: Frd,
    certificate: Checker,
    n_random: int = 4096,
    rounds: int = 6,
    n_local: int = 512,
    seed: int = 0,
    batch: int = 512,
) -> np.ndarray:
    """The FBA controller of ``family`` under ``certificate`` (e.g. :func:`all_feasible`);
    ``plant`` only gives ``f_low`` (Hz, its lowest line). Raises ValueError if no candidate in
    the box passes."""
    f_low = plant.frequencies_hz[:1]

    def score(th: np.ndarray) -> np.ndarray:
        out = np.empty(th.shape[0])
        for i in range(0, th.shape[0], batch):
            part = th[i : i + batch]
            ok = certificate(plant, family, part).feasible
            gain = np.abs(family.frequency_response(part, f_low)[:, 0])
            out[i : i + batch] = np.where(ok, gain, -np.inf)
        return out

    message = "family: no controller in the box passes every machine's certificate"
    return fba_search(family, score, message, n_random, rounds, n_local, seed)[0]


def merge_results(experiment_id: str, results: Sequence[ExperimentResult]) -> ExperimentResult:
    """One result holding every machine's traces end to end (segments shifted to match): the
    settling metrics over it are the worst over the machines. Not ``ok`` if any is not (the
    first such one's status and reason, prefixed by its index)."""
    for k, r in enumerate(results):
        if r.status != "ok":
            return r.model_copy(
                update={"experiment_id": experiment_id, "reason": f"machine {k}: {r.reason}"}
            )
    offsets = np.cumsum([0] + [r.e.size for r in results[:-1]])
    seg = np.concatenate([r.segments + off for r, off in zip(results, offsets, strict=True)])

    def cat(name: str) -> np.ndarray:
        parts = [getattr(r, name) for r in results]
        return np.concatenate(parts) if all(p.size for p in parts) else np.zeros(0)

    return ExperimentResult(
        experiment_id=experiment_id, status="ok", fs_hz=results[0].fs_hz, r=cat("r"),
        y=cat("y"), e=cat("e"), u=cat("u"), u_ff=cat("u_ff"), segments=seg,
        duration_s=float(sum(r.duration_s for r in results)),
    )  # fmt: skip


class WorstOfClient:
    """An :class:`~optimizer.experiment_client.ExperimentClient` over several machines: each
    request runs on every one of ``run_on`` (concurrently; ``run_on(k, request)`` gives machine
    ``k``'s result, with its own experiment id ``<id>-m<k>``) and the answer is
    :func:`merge_results` of theirs. ``info()`` is the first machine's."""

    def __init__(
        self,
        info: Callable[[], AxisInfo],
        run_on: Callable[[int, ExperimentRequest], ExperimentResult],
        n_machines: int,
    ) -> None:
        self._info = info
        self._run_on = run_on
        self.n = int(n_machines)
        self._pool = ThreadPoolExecutor(max_workers=self.n, thread_name_prefix="worst-of")

    def info(self) -> AxisInfo:
        return self._info()

    def run_experiment(self, req: ExperimentRequest) -> ExperimentResult:
        futures = [
            self._pool.submit(
                self._run_on,
                k,
                req.model_copy(update={"experiment_id": f"{req.experiment_id}-m{k}"}),
            )
            for k in range(self.n)
        ]
        return merge_results(req.experiment_id, [f.result() for f in futures])

    def measure_frf(self, req: FrfRequest) -> FrfResult:
        raise ValueError("measure_frf: the fleet's FRFs come from its machines' jobs")

    def close(self) -> None:
        self._pool.shutdown(wait=True)
