"""The worst-case settling time of one experiment as a black box over a family's unit cube.

What a general-purpose optimiser sees of an axis (CMA-ES as a job's tuner, and the peers of the
tuner comparison study): ``value(u)`` for a point ``u`` of ``[0, 1]^d`` (the family's box,
log10-scaled where the family is) is the tuning-window worst-case settling time (s) after one
experiment through :meth:`SettlingTuner.measure`, the request the job's cascade sends (so the
experiment is logged, cached and replayed on resume exactly as the cascade's are). A move still
outside the bound at the end of the window counts as the window (as the metrics give it), an
experiment that tripped or that the axis refused as twice the window. A point the certificate
rejects gets no experiment: ``value`` returns None and counts it as free, at most
``free_per_experiment`` free points per experiment of the budget, so no optimiser loops for ever
on rejected points.
"""

from __future__ import annotations

import math

import numpy as np

from optimizer import unit_box
from optimizer.settling_tuner import Measurement, SettlingTuner, _BudgetExhausted

__all__ = ["SettlingObjective", "ObjectiveSpent"]


class ObjectiveSpent(Exception):
    """The experiment budget, the wall-time budget or the free-candidate allowance is spent;
    ``reason`` says which (``max_experiments``, ``max_wall_s``, ``free_candidates``)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class SettlingObjective:
    """``tuner``'s family box as a black box; the budget is ``tuner.config.max_experiments``.

    ``trace``: ``(settling s, theta)`` of every new experiment in order (a repeated point is a
    cache hit, no experiment, not traced again)."""

    def __init__(self, tuner: SettlingTuner, free_per_experiment: int = 50) -> None:
        self.tuner = tuner
        fam = tuner.family
        self.budget = int(tuner.config.max_experiments)
        self.free_cap = int(free_per_experiment) * self.budget
        self.free = 0
        self.window_s = tuner.window / float(fam.fs)
        self.trace: list[tuple[float, np.ndarray]] = []
        self._lower = np.asarray(fam.lower, float)
        self._upper = np.asarray(fam.upper, float)
        self._log = np.asarray(fam.log_scale, bool)

    @property
    def dim(self) -> int:
        return int(self._lower.size)

    def theta(self, u: np.ndarray) -> np.ndarray:
        """Unit-cube point(s) as the family's parameters."""
        return unit_box.from_unit(np.asarray(u, float), self._lower, self._upper, self._log)

    def feasible(self, u: np.ndarray) -> np.ndarray:
        """Certificate verdicts of the unit-cube points ``u (n, d)`` (free, cached)."""
        return self.tuner.feasible(self.theta(np.atleast_2d(u)))

    def value(self, u: np.ndarray) -> float | None:
        """Settling time (s) of one experiment at ``u``, None when the certificate rejects it;
        raises :class:`ObjectiveSpent` once a budget is spent."""
        if self.tuner.experiments >= self.budget:
            raise ObjectiveSpent("max_experiments")
        theta = self.theta(u)
        if not self.tuner.feasible(theta[None, :])[0]:
            self.free += 1
            if self.free > self.free_cap:
                raise ObjectiveSpent("free_candidates")
            return None
        fresh = self.tuner.key(theta) not in self.tuner.measured
        try:
            m = self.tuner.measure(theta)
        except _BudgetExhausted as exc:
            raise ObjectiveSpent(exc.reason) from None
        seconds = self._seconds(m)
        if fresh:
            self.trace.append((seconds, theta))
        return seconds

    def start(self) -> np.ndarray | None:
        """The tuner's prior designs measured first (:meth:`SettlingTuner.measure_priors`; call
        it before any other experiment) and traced like every experiment: the unit-cube point
        of the one that settled soonest, None without one; raises :class:`ObjectiveSpent` when
        a budget ran out meanwhile (what was measured is traced)."""
        spent = None
        try:
            self.tuner.measure_priors()
        except _BudgetExhausted as exc:
            spent = exc.reason
        ms = [self.tuner.measured[k] for k in self.tuner.order]
        self.trace.extend((self._seconds(m), m.theta) for m in ms)
        if spent is not None:
            raise ObjectiveSpent(spent)
        if not ms:
            return None
        best = min(ms, key=self._seconds)
        return unit_box.to_unit(best.theta, self._lower, self._upper, self._log)

    def _seconds(self, m: Measurement) -> float:
        # an experiment that tripped or that the axis refused has no settling time
        ts = m.settling_time_s
        return float(ts) if math.isfinite(ts) else 2.0 * self.window_s

    def best(self) -> tuple[float, np.ndarray] | None:
        """The traced experiment with the smallest settling time (s), or None."""
        return None if not self.trace else min(self.trace, key=lambda t: t[0])
